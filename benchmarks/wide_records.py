"""Wide general records (issue 15): 5 inputs, 6 outputs, 9,600 samples, coloured noise and a drift.

Run: python3 benchmarks/wide_records.py [--seeds 3]

The size of the largest further DaISy records the issue names, in a shape the repo's other benchmarks
never try. Each seed draws a 6-state plant (three real modes of 2..50 s, one lightly damped pair, one
fast real mode; dt 1 s, random input and output vectors), drives it with random binary inputs held for
5 samples, and adds AR(1) noise (pole 0.9) at 5 % of each output's spread, an offset of 3 and a linear
drift of 0.2 over the record. erakit (``identify`` with default options) identifies on the first 2/3;
the yardstick is the output-error fit started from the true plant on the same data, with the initial
state and the drift estimated (what the data allow a white-noise likelihood to reach).

Scores: the unit-step fit against the true plant over 200 s (min over the 30 channels: the weakest
channel decides, and a channel whose gain is small against the noise is uncertain for any method; the
median channel is shown beside it), the validation fit on the last 1/3 (min over outputs, initial state by least squares),
and seconds. The issue's bar for real records is 30 s; the printed gap is to the yardstick's step fit.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.signal import lfilter

import erakit as ek
from erakit.data import Records
from erakit.refine import FitProblem
from erakit.validation import compare

N, Q, P = 9600, 5, 6


def record(seed: int):
    """(training record, validation record, true plant) of one seed."""
    rng = np.random.default_rng(seed)
    A = np.zeros((6, 6))
    A[:3, :3] = np.diag(np.exp(-1.0 / np.sort(rng.uniform(2.0, 50.0, 3))))
    r, w = rng.uniform(0.9, 0.97), rng.uniform(0.2, 0.6)
    A[3:5, 3:5] = r * np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
    A[5, 5] = rng.uniform(0.3, 0.6)
    plant = ek.StateSpaceModel(A, rng.normal(size=(6, Q)) * 0.3, rng.normal(size=(P, 6)), np.zeros((P, Q)), dt=1.0)
    u = np.repeat(rng.choice([-1.0, 1.0], size=(N // 5 + 1, Q)), 5, axis=0)[:N]
    y = plant.simulate(u) + 3.0
    y = y + lfilter([1.0], [1, -0.9], rng.normal(size=(N, P)), axis=0) * 0.05 * y.std(axis=0) \
        + np.linspace(0, 0.2, N)[:, None]
    train, val = ek.Experiment(np.arange(N) * 1.0, u, y).split(2 / 3)
    return train, val, plant


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    rows = {"erakit (default)": [], "output error from the truth": []}
    typical = {k: [] for k in rows}
    vals = {k: [] for k in rows}
    secs = {k: [] for k in rows}
    for seed in range(args.seeds):
        train, val, plant = record(seed)
        t0 = time.perf_counter()
        ident = ek.identify(train)
        secs["erakit (default)"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref = FitProblem(Records.analyze([train]), "raw", initial_states=True, trend=True).fit(plant, budget=100)
        secs["output error from the truth"].append(time.perf_counter() - t0)
        for label, m in (("erakit (default)", ident.model), ("output error from the truth", ref.model)):
            fits = ek.step_fit(m, plant, duration_s=200.0)
            rows[label].append(float(fits.min()))
            typical[label].append(float(np.median(fits)))
            vals[label].append(float(compare(m, val).fit.min()))
        print(f"seed {seed}: erakit order {ident.model.n_states}, step fit {rows['erakit (default)'][-1]:.1f} % "
              f"(truth-started {rows['output error from the truth'][-1]:.1f} %), {secs['erakit (default)'][-1]:.1f} s",
              flush=True)
    print(f"wide general records ({Q} in x {P} out, {N} samples, coloured noise and a drift), {args.seeds} seeds")
    for label in rows:
        print(f"{label:30s} step fit median {np.median(rows[label]):6.1f} %  range {min(rows[label]):7.1f}.."
              f"{max(rows[label]):6.1f}   median channel {np.median(typical[label]):5.1f} %   validation median {np.median(vals[label]):5.1f} %   "
              f"median time {np.median(secs[label]):5.1f} s")
    gap = np.median(rows["output error from the truth"]) - np.median(rows["erakit (default)"])
    print(f"erakit: median {gap:.1f} points below the fit started from the truth; slowest {max(secs['erakit (default)']):.1f} s "
          "(bar: 30 s)")


if __name__ == "__main__":
    main()
