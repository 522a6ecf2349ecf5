"""Dead times on general records (process plants): OKID dates them, the likelihood settles them.

Run: python3 benchmarks/process_dead_times.py [--seeds 3]

Each case: a 2x2 process plant (four real modes of 8..35 s, dt 1 s, each output driven by its own pair
of modes), output (sensor) and input (actuator) dead times as listed, random binary inputs held 10 samples,
AR(1) noise (pole 0.85) at 5 % of each output's spread, an offset of 5; 3,000 samples, identified on the
first 2/3, validated on the last 1/3 (initial state by least squares, as MATLAB's ``compare``).
Rows per case: erakit with default options, erakit with ``dead_times=False`` (the general-record path
before dead times were estimated there: ERA and the fits spend states on the delays), and the true
plant's own validation fit (the most the held-out noise allows). Scores: order, the channels' total dead
time error in samples, the unit-step fit against the truth over 150 s (min over the four channels), the
validation fit (min over outputs), seconds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.signal import lfilter

import erakit as ek
from erakit.validation import compare

CASES = {"none": ([0, 0], [0, 0]), "sensor 3, 7": ([3, 7], [0, 0]), "sensor 10, 5": ([10, 5], [0, 0]),
         "actuator 6, 2": ([0, 0], [6, 2]), "both": ([2, 0], [3, 0])}


def record(delays, seed: int, n: int = 3000):
    """(training record, validation record, true plant) of one case and seed."""
    rng = np.random.default_rng(seed)
    A = np.diag(np.exp(-1.0 / np.array([20.0, 8.0, 35.0, 12.0])))
    B = np.array([[1, 0], [1, 0], [0, 1], [0, 1]]) * 0.1
    C = np.array([[1.0, -0.4, 0.6, 0.0], [0.3, 0.0, 0.0, 1.0]])
    plant = ek.StateSpaceModel(A, B, C, np.zeros((2, 2)), dt=1.0, output_delay_s=np.array(delays[0], float),
                               input_delay_s=np.array(delays[1], float))
    u = np.repeat(rng.choice([-1.0, 1.0], size=(n // 10 + 1, 2)), 10, axis=0)[:n]
    y = plant.simulate(u)
    y = y + 5.0 + lfilter([1.0], [1, -0.85], rng.standard_normal((n, 2)), axis=0) * 0.05 * y.std(axis=0)
    train, val = ek.Experiment(np.arange(n) * 1.0, u, y).split(2 / 3)
    return train, val, plant.replace(y0=[5.0, 5.0])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    print(f"{'case':14s} {'row':22s} {'orders':>10s} {'delay err':>9s} {'step fit min %':>15s} "
          f"{'validation min %':>17s} {'s':>6s}")
    for name, delays in CASES.items():
        rows: dict[str, list] = {"erakit (default)": [], "erakit, dead_times=False": [], "true plant": []}
        for seed in range(args.seeds):
            train, val, plant = record(delays, seed)
            true_d = np.add.outer(plant.output_delay, plant.input_delay)
            for label, kw in (("erakit (default)", {}), ("erakit, dead_times=False", {"dead_times": False})):
                t0 = time.perf_counter()
                m = ek.identify(train, **kw).model
                secs = time.perf_counter() - t0
                err = int(np.abs(np.add.outer(m.output_delay, m.input_delay) - true_d).sum())
                rows[label].append((m.n_states, err, ek.step_fit(m, plant, duration_s=150.0).min(),
                                    compare(m, val).fit.min(), secs))
            rows["true plant"].append((plant.n_states, 0, 100.0, compare(plant, val).fit.min(), 0.0))
        for label, r in rows.items():
            a = np.array(r, dtype=float)
            print(f"{name:14s} {label:22s} {str(sorted(set(a[:, 0].astype(int).tolist()))):>10s} "
                  f"{int(a[:, 1].max()):9d} {np.median(a[:, 2]):8.1f} ({a[:, 2].min():5.1f}) "
                  f"{np.median(a[:, 3]):10.1f} ({a[:, 3].min():5.1f}) {np.median(a[:, 4]):6.1f}", flush=True)


if __name__ == "__main__":
    main()
