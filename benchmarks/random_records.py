"""General records of random shapes (issue 15's "records none of us has seen"): erakit against N4SID and ARX.

Run: python3 benchmarks/random_records.py [--seeds 0:95] [--jobs 2]
     (the anchors need the bench extra: pip install ".[bench]", i.e. nfoursid)

Each seed draws a record no other benchmark has: a plant of 2-8 states (real modes of 1.5-60 samples and
pairs of |z| 0.8-0.98), 1-3 inputs, 1-4 outputs, 500-4,000 samples at dt 0.1, 1 or 2 s; the inputs a random
binary signal of a random hold, filtered noise, a multisine of 8-30 random lines per input, or a staircase of
random levels, scaled and offset at random; white or AR(0.5-0.95) noise of 1-10 % of each output's spread and
an offset; at random also output dead times of up to 5 samples, a feedthrough, a quadratic nonlinearity and a
drift. erakit runs with default options on the first 2/3; every model is scored on the last 1/3 as in
real_records.py (erakit.validation.compare: simulated from the initial state least squares gives, the fit
100 (1 - ||y - yhat|| / ||y - mean y||), min over outputs). Anchors: N4SID (nfoursid) and least-squares ARX on
the data detrended and scaled as in real_records.py, each at its best order by validation fit (orders 1..12
and 1..10, the better of a constant and a linear detrend): an upper bound of what those methods give a user.

A record is flagged where erakit is more than 2 points below the better anchor. What the flagged records of
seeds 0..94 showed (fourteenth session, notes): a short staircase record through a nonlinear plant (BIC's order
validates worse than the oracle's), short records with coloured noise where the true structure fitted from
the truth validates no better than erakit, a drift the validation part carries on, and a record whose inputs
all change once at the same sample (refused, rightly).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

import erakit as ek
from erakit.validation import compare

# the anchors, as real_records runs them
sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_records import Prepared, arx, best, n4sid_models


def _plant(rng, n, p, q, dt):
    A = np.zeros((n, n))
    i = 0
    while i < n:
        if i + 1 < n and rng.random() < 0.35:
            r, w = rng.uniform(0.8, 0.98), rng.uniform(0.05, 1.2)
            A[i:i + 2, i:i + 2] = r * np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
            i += 2
        else:
            A[i, i] = np.exp(-1 / rng.uniform(1.5, 60))
            i += 1
    B, C = rng.normal(size=(n, q)) * 0.3, rng.normal(size=(p, n))
    D = np.zeros((p, q)) if rng.random() < 0.8 else rng.normal(size=(p, q)) * 0.3
    return ek.StateSpaceModel(A, B, C, D, dt=dt)


def _inputs(rng, kind, N, q):
    if kind == "rbs":
        h = int(rng.integers(1, 15))
        return np.repeat(rng.choice([-1.0, 1.0], size=(N // h + 1, q)), h, axis=0)[:N]
    if kind == "filtered":
        return lfilter([1], [1, -rng.uniform(0.3, 0.9)], rng.standard_normal((N, q)), axis=0)
    if kind == "multisine":
        t = np.arange(N)
        return np.column_stack([sum(np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3))
                                    for f in rng.uniform(0.002, 0.25, size=int(rng.integers(8, 30))))
                                for _ in range(q)])
    h = int(rng.integers(20, 200))        # a staircase of random levels
    return np.repeat(rng.uniform(-1, 1, size=(N // h + 1, q)), h, axis=0)[:N]


def record(seed: int):
    """(training record, validation record, description) of one seed."""
    rng = np.random.default_rng(seed)
    n, p, q = int(rng.integers(2, 9)), int(rng.integers(1, 5)), int(rng.integers(1, 4))
    N = int(rng.choice([500, 1000, 2000, 4000]))
    kind = str(rng.choice(["rbs", "filtered", "multisine", "stairs"]))
    m = _plant(rng, n, p, q, float(rng.choice([0.1, 1.0, 2.0])))
    delays = rng.random() < 0.3
    if delays:
        m = m.replace(output_delay_s=m.dt * rng.integers(0, 6, size=p))
    u = _inputs(rng, kind, N, q) * rng.uniform(0.5, 5) + rng.uniform(-10, 50, size=q)
    y = m.simulate(u - u.mean(0))
    nonlinear = rng.random() < 0.25
    if nonlinear:
        y = y + 0.1 * y ** 2 / np.maximum(y.std(0), 1e-12)
    level, colour = rng.uniform(0.01, 0.1), (rng.uniform(0.5, 0.95) if rng.random() < 0.5 else 0.0)
    e = rng.standard_normal(y.shape)
    if colour:
        e = lfilter([1], [1, -colour], e, axis=0)
    y = y + level * y.std(0) * e / e.std(0) + rng.uniform(-100, 100, size=p)
    drift = rng.random() < 0.2
    if drift:
        y = y + np.outer(np.linspace(0, 1, N), rng.uniform(-1, 1, size=p) * 0.3 * y.std(0))
    desc = (f"n{n} {q}x{p} N{N} {kind} dt {m.dt:g} noise {level:.2f} AR {colour:.2f}"
            + "".join(f" {w}" for w, on in (("D", np.any(m.D)), ("delays", delays), ("nonlinear", nonlinear),
                                              ("drift", drift)) if on))
    train, val = ek.Experiment(np.arange(N) * m.dt, u, y).split(2 / 3)
    return train, val, desc


def run(seed: int) -> str:
    warnings.filterwarnings("ignore")           # the anchors' numerical warnings on poor orders
    train, val, desc = record(seed)

    def score(model):
        return compare(model, val).fit
    t0 = time.perf_counter()
    try:
        ident = ek.identify(train)
    except ek.ErakitError as exc:
        return f"{seed:3d} {desc}: refused: {exc}"
    secs = time.perf_counter() - t0
    fit = float(score(ident.model).min())
    preps = [Prepared([train], "general", d) for d in ("linear", "constant")]
    n4 = max(best(n4sid_models(prep, range(1, 13))[0], score) for prep in preps)
    ax = max(best({k: arx(prep, k) for k in range(1, 11)}, score) for prep in preps)
    top = max(n4[0], ax[0])
    flag = "" if fit >= top - 2 else f"   below by {top - fit:.1f}"
    return (f"{seed:3d} {desc}: erakit {fit:6.1f} (n={ident.model.n_states}, {secs:4.1f} s)  N4SID best {n4[0]:6.1f} "
            f"(n={n4[2]})  ARX best {ax[0]:6.1f} (n={ax[2]}){flag}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0:95", help="a range start:stop (default 0:95)")
    ap.add_argument("--jobs", type=int, default=1, help="processes (each single-threaded)")
    args = ap.parse_args()
    try:
        import nfoursid  # noqa: F401
    except ImportError as exc:
        sys.exit(f"random_records: the anchors need the bench extra ({exc.name} missing): pip install '.[bench]'")
    try:
        start, stop = (int(v) for v in args.seeds.split(":"))
    except ValueError:
        ap.error(f"--seeds must be a range start:stop of integers, e.g. 0:95; got {args.seeds!r}")
    seeds = range(start, stop)
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        lines = list(pool.map(run, seeds)) if args.jobs > 1 else [run(s) for s in seeds]
    for line in lines:
        print(line)
    refused = sum("refused" in line for line in lines)
    below = sum("below by" in line for line in lines)
    print(f"erakit at least the better anchor's best order less 2 points on {len(lines) - refused - below} of "
          f"{len(lines)} records; below on {below}; refused {refused}")


if __name__ == "__main__":
    main()
