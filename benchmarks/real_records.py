"""Real measured records (issue 15): erakit against subspace, ARX and python-control's ERA on DaISy.

Run: python3 benchmarks/real_records.py [--records NAME ...] [--perturb K]
     (the anchors need the bench extra: pip install ".[bench]", i.e. nfoursid and python-control)

Protocol (../shared/data/daisy/README.md): general records are identified on their first
floor(2 N / 3) samples and scored on the rest, simulated on the validation inputs from an
initial state estimated by least squares on the validation data (MATLAB compare's convention,
erakit.validation.compare for every method); distill2 is identified on the first 167 samples of
each of its three step tests and scored by its unit-step responses from rest against all 251
samples (each record minus its first value), per channel. The score is the fit
100 (1 - ||y - yhat|| / ||y - mean y||); min and mean over outputs (channels for distill2).

erakit runs with default options (erakit.identify(records)). The anchors identify on data a
careful user prepares: detrended (general records: a constant or a linear trend per channel
removed, whichever validates better; step records: the first sample removed and rest samples put
in front) and scaled to unit standard deviation per channel; their models are mapped back to the
data's units. N4SID (nfoursid) is shown with the order its singular-value
gap gives and with the best order 1..12 by validation fit; least-squares ARX with the best order
1..10 by validation fit; python-control's ERA on control.markov with the best order by validation
fit. "best" columns choose with the validation data: they are an upper bound of what the method
gives a user, not a method of their own.

``--perturb K`` also identifies K copies of each record whose outputs are multiplied by
1 + 1e-9 N(0, 1): data no sensor could tell apart. The spread of erakit's figures over them says how
much of a figure is the record and how much the search's luck.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import erakit as ek
from erakit.validation import compare, fit_percent

DAISY = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "daisy"
SPLIT = 2 / 3
DISTILL_TRAIN = 167


# ------------------------------------------------------------------ data and scoring
def load(meta):
    """(training records, scoring function) of one data set."""
    if meta["name"] == "distill2":
        recs = [ek.load_csv(DAISY / f, inputs=meta["inputs"], outputs=meta["outputs"]) for f in meta["files"][1:]]

        def score(model):
            s = model.step_response(recs[0].n_samples)
            fits = np.array([fit_percent(r.y - r.y[0], s[:, :, int(np.argmax(r.u[0]))]) for r in recs]).T
            return fits.ravel()                                # channels (output, input)
        return [r.part(0, DISTILL_TRAIN) for r in recs], score, "step"
    e = ek.load_csv(DAISY / meta["files"][0], inputs=meta["inputs"], outputs=meta["outputs"])
    train, val = e.split(SPLIT)
    return [train], (lambda model: compare(model, val).fit), "general"


# ------------------------------------------------------------------ anchors' data preparation
class Prepared:
    """Training records detrended and scaled per channel; maps a scaled model back to the data's units.

    ``detrend``: "constant" (the mean) or "linear" (a straight line per channel) for general
    records; step records lose their first sample (the level before the step) and get ``pad``
    rest samples in front, so that every method sees the transient from rest.
    """

    def __init__(self, records, kind, detrend="linear", pad=50):
        self.kind = kind
        q, p = records[0].u.shape[1], records[0].y.shape[1]
        if kind == "step":
            us = [np.vstack([np.zeros((pad, q)), r.u]) for r in records]
            ys = [np.vstack([np.zeros((pad, p)), r.y - r.y[0]]) for r in records]
            self.u0, self.y0 = np.zeros(q), np.zeros(p)
        else:
            us, ys = [r.u for r in records], []
            for r in records:
                t = np.arange(r.n_samples) - (r.n_samples - 1) / 2
                slope = (t @ (r.y - r.y.mean(axis=0))) / (t @ t) if detrend == "linear" else np.zeros(p)
                ys.append(r.y - np.outer(t, slope))
            self.u0 = np.mean(np.vstack(us), axis=0)
            self.y0 = np.mean(np.vstack(ys), axis=0)
        self.su = np.maximum(np.std(np.vstack(us) - self.u0, axis=0), 1e-300)
        self.sy = np.maximum(np.std(np.vstack(ys) - self.y0, axis=0), 1e-300)
        self.us = [(u - self.u0) / self.su for u in us]
        self.ys = [(y - self.y0) / self.sy for y in ys]
        self.dt, self.inputs, self.outputs = records[0].dt, records[0].inputs, records[0].outputs

    def model(self, A, B, C, D):
        """The scaled model (A, B, C, D) in the data's units, about the training operating point."""
        return ek.StateSpaceModel(A, B * (1 / self.su)[None, :], self.sy[:, None] * C,
                                  self.sy[:, None] * D / self.su[None, :], dt=self.dt, inputs=self.inputs,
                                  outputs=self.outputs, u0=self.u0, y0=self.y0)

    def joined(self):
        """One record of all training records (for methods that take one)."""
        return np.vstack(self.us), np.vstack(self.ys)


def arx(prep: Prepared, n: int):
    """Least-squares MIMO ARX of order n (y_k from n past outputs and inputs), as a state-space model."""
    rows, targets = [], []
    for u, y in zip(prep.us, prep.ys):
        N = y.shape[0]
        reg = [y[n - i: N - i] for i in range(1, n + 1)] + [u[n - i: N - i] for i in range(1, n + 1)]
        rows.append(np.hstack(reg))
        targets.append(y[n:])
    theta = np.linalg.lstsq(np.vstack(rows), np.vstack(targets), rcond=None)[0].T     # (p, n (p + q))
    p, q = prep.ys[0].shape[1], prep.us[0].shape[1]
    # state [y_(k-1) .. y_(k-n), u_(k-1) .. u_(k-n)]: y_k = theta x_k, then shift
    ny, nx = n * p, n * (p + q)
    A = np.zeros((nx, nx))
    A[:p] = theta
    A[p:ny, :ny - p] = np.eye(ny - p)
    A[ny + q:, ny: nx - q] = np.eye(n * q - q)
    B = np.zeros((nx, q))
    B[ny: ny + q] = np.eye(q)
    return prep.model(A, B, theta, np.zeros((p, q)))


def n4sid_models(prep: Prepared, orders):
    """nfoursid's PO-MOESP models of the given orders, and the order its singular-value gap suggests."""
    import pandas as pd
    from nfoursid.nfoursid import NFourSID

    u, y = prep.joined()
    cols_u = [f"u{j}" for j in range(u.shape[1])]
    cols_y = [f"y{a}" for a in range(y.shape[1])]
    df = pd.DataFrame(np.hstack([u, y]), columns=cols_u + cols_y)
    sid = NFourSID(df, output_columns=cols_y, input_columns=cols_u, num_block_rows=max(15, max(orders)))
    sid.subspace_identification()
    sv = np.asarray(sid.R32_decomposition.eigenvalues)
    sv = sv[sv > 0]
    gap = int(np.argmax(np.log(sv[:-1] / sv[1:]))) + 1 if sv.size > 1 else 1
    out = {}
    for n in sorted(set(orders) | {gap}):
        ss, _ = sid.system_identification(rank=n)
        out[n] = prep.model(ss.a, ss.b, ss.c, ss.d)
    return out, gap


def control_era_models(prep: Prepared, orders):
    """python-control's ERA (eigensys_realization) on control.markov's Markov parameters."""
    import control

    u, y = prep.joined()
    m = int(min(200, u.shape[0] // 4))
    H = np.asarray(control.markov(y.T, u.T, m)).reshape(y.shape[1], u.shape[1], m)   # H[:, :, 0] = D
    rows = (m - 1) // 2
    out = {}
    for n in orders:
        if n > rows * min(H.shape[0], H.shape[1]):
            continue
        sys_, _ = control.eigensys_realization(H, n, m=rows, n=rows, dt=True)    # (system, Hankel values)
        out[n] = prep.model(sys_.A, sys_.B, sys_.C, sys_.D)
    return out


def best(models, score):
    """(min over outputs, mean, order) of the order with the best min-over-outputs score."""
    rows = []
    for n, mod in models.items():
        try:
            f = np.asarray(score(mod), dtype=float)
        except (ek.ErakitError, np.linalg.LinAlgError, ValueError):
            continue
        f = np.where(np.isfinite(f), f, -1e9)
        rows.append((float(f.min()), float(f.mean()), n))
    return max(rows) if rows else (float("-inf"), float("-inf"), None)


def run(meta):
    train, score, kind = load(meta)
    out = {}
    t0 = time.perf_counter()
    ident = ek.identify(train)
    secs = time.perf_counter() - t0
    f = score(ident.model)
    out["erakit"] = (float(f.min()), float(f.mean()), ident.model.n_states, secs)
    # each anchor gets the better of a constant and a linear detrend (by validation fit, as its
    # best order); step records have one preparation. Seconds: one preparation, all orders.
    preps = [Prepared(train, kind, d) for d in (("linear", "constant") if kind == "general" else ("step",))]
    rows = {m: [] for m in ("N4SID gap", "N4SID best", "ARX best", "control ERA best")}
    for prep in preps:
        t0 = time.perf_counter()
        models, gap = n4sid_models(prep, range(1, 13))
        secs = time.perf_counter() - t0
        g = score(models[gap])
        rows["N4SID gap"].append((float(g.min()), float(g.mean()), gap, secs))
        rows["N4SID best"].append((*best({n: models[n] for n in range(1, 13)}, score), secs))
        t0 = time.perf_counter()
        arx_models = {n: arx(prep, n) for n in range(1, 11)}
        rows["ARX best"].append((*best(arx_models, score), time.perf_counter() - t0))
        t0 = time.perf_counter()
        era_models = control_era_models(prep, range(1, 13))
        rows["control ERA best"].append((*best(era_models, score), time.perf_counter() - t0))
    out.update({m: max(r, key=lambda v: v[0]) for m, r in rows.items()})
    return out


def perturbed(train, k: int, size: float = 1e-9):
    """The training records with their outputs scaled by 1 + ``size`` x N(0, 1) (seed ``k``): a change
    far below any sensor's resolution, which a robust identification does not notice."""
    rng = np.random.default_rng(k)
    return [ek.Experiment(e.time, e.u, e.y * (1 + size * rng.standard_normal(e.y.shape)), inputs=e.inputs,
                          outputs=e.outputs, source=e.source) for e in train]


def robustness(meta, copies: int) -> list[tuple[int, float, float]]:
    """erakit (default) on ``copies`` perturbed copies of the record (:func:`perturbed`): per copy its
    order, min-over-outputs validation fit and BIC."""
    train, score, _ = load(meta)
    out = []
    for k in range(1, copies + 1):
        ident = ek.identify(perturbed(train, k))
        out.append((ident.model.n_states, float(np.min(score(ident.model))), ident.refinement.bic()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--records", nargs="*", help="data set names (default: all in datasets.json)")
    ap.add_argument("--perturb", type=int, default=0, metavar="K",
                    help="also identify K copies of each record with its outputs perturbed by 1e-9 (relative): "
                         "how far erakit's figure moves on data no sensor could tell apart")
    args = ap.parse_args()
    if not (DAISY / "datasets.json").exists():
        print(f"real_records: {DAISY} is absent (the DaISy records live in ../shared, not in the repo); skipped")
        return
    try:
        import control  # noqa: F401
        import nfoursid  # noqa: F401
    except ImportError as exc:
        sys.exit(f"real_records: the anchors need the bench extra ({exc.name} missing): pip install '.[bench]'")
    metas = [m for m in json.loads((DAISY / "datasets.json").read_text())
             if not args.records or m["name"] in args.records]
    methods = ["erakit", "N4SID gap", "N4SID best", "ARX best", "control ERA best"]
    print(f"{'record (in x out, samples)':34s}" + "".join(f"{m:>26s}" for m in methods))
    print(f"{'':34s}" + "".join(f"{'min / mean %  (n, s)':>26s}" for _ in methods))
    wins = 0
    for meta in metas:
        res = run(meta)
        label = f"{meta['name']} ({len(meta['inputs'])}x{len(meta['outputs'])}, {meta['samples']})"
        cells = []
        for m in methods:
            mn, mean, n, secs = res[m]
            cells.append(f"{mn:8.1f} / {mean:6.1f} ({n}, {secs:4.1f})")
        anchor = max(res[m][0] for m in methods[1:])
        ok = res["erakit"][0] >= anchor and res["erakit"][3] <= 30
        wins += ok
        print(f"{label:34s}" + "".join(f"{c:>26s}" for c in cells) + ("   erakit >= best anchor" if ok else
                                                                        f"   erakit below {anchor:.1f}"))
    print(f"erakit at least the best anchor (min over outputs) in at most 30 s on {wins} of {len(metas)} records")
    if args.perturb:
        print(f"\nerakit on {args.perturb} copies of each record, outputs perturbed by 1e-9 (relative): min-over-outputs "
              "fit and BIC per copy")
        for meta in metas:
            rows = robustness(meta, args.perturb)
            fits = [f for _, f, _ in rows]
            print(f"{meta['name']:16s} fit median {np.median(fits):8.1f}  range {min(fits):8.1f} .. {max(fits):6.1f}   "
                  + "  ".join(f"({n}, {f:.1f}, {b:.0f})" for n, f, b in rows))


if __name__ == "__main__":
    main()
