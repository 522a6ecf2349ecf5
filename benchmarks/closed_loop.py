"""Closed-loop records of the cooling benchmark (issue 15): the open-loop model from data taken with the loops closed.

Run: python3 benchmarks/closed_loop.py [--seeds 10]

Each record (erakit.benchmark.simulate_closed_loop_test, defaults): 4,000 samples of 2 s, superheat
held by the valve and power by the speed (PI on the measured outputs, acting on the sample they
measure), set-point steps, a random binary dither on the controller outputs, white load noise entering
with the inputs (coloured by the plant on the outputs) and white sensor noise. Score: the step fit of
the identified open-loop model against the true plant over 1000 s (benchmark.md), min over the four
channels. Rows:

- erakit, default options (erakit.identify(record)): the loop is detected and the plant fitted with
  its noise model by prediction error (its order scanned by prediction error);
- erakit with white measurement noise assumed (noise_model="none": output error);
- the references, each fitted from the true plant with the true structure (D = 0): the
  prediction-error fit started from the truth and its true Kalman gain (the issue's yardstick), and
  the output-error fit started from the truth;
- the prediction-error fit with the true structure (order 6, D = 0) started from ERA's realization of
  order 6 instead of the truth: what the likelihood gives without knowing the answer. The last line
  compares its -2 log-likelihood with the truth-started fit's, seed by seed: where it is lower, the
  truth-started fit is a local optimum its start chose, not the maximum-likelihood estimate.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.linalg as la

import erakit as ek
from erakit.benchmark import cooling_plant, simulate_closed_loop_test
from erakit.data import Records
from erakit.refine import FitProblem

LOAD, SENSOR = (0.3, 0.75), (0.01 * 2.0, 0.01 * 300.0)   # the simulator's defaults, as noise std


def true_gain(plant):
    """The steady-state Kalman (innovations) gain of the record's true noise."""
    Q = plant.B @ np.diag(np.square(LOAD)) @ plant.B.T
    R = np.diag(np.square(SENSOR))
    P = la.solve_discrete_are(plant.A.T, plant.C.T, Q, R)
    return plant.A @ P @ plant.C.T @ np.linalg.inv(plant.C @ P @ plant.C.T + R)


def minus_two_log_likelihood(ref) -> float:
    """-2 log L of a fit with Gaussian errors of one variance per output, up to a constant."""
    return float(ref.n_residuals / ref.residual_rms.size * np.sum(np.log(ref.residual_rms ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    plant = cooling_plant(dt=2.0)
    K = true_gain(plant)
    rows = {"erakit (default)": [], "erakit, noise_model='none'": [],
            "prediction error from the truth": [], "output error from the truth": [],
            "prediction error, true order, from ERA": []}
    times = {k: [] for k in rows}
    lower = []              # -2 log L of the ERA-started fit minus the truth-started fit's, per seed
    for seed in range(args.seeds):
        e = simulate_closed_loop_test(seed=seed)
        for label, kw in (("erakit (default)", {}), ("erakit, noise_model='none'", {"noise_model": "none"})):
            t0 = time.perf_counter()
            m = ek.identify(e, **kw).model
            times[label].append(time.perf_counter() - t0)
            rows[label].append(ek.step_fit(m, plant).min())
        problem = FitProblem(Records.analyze([e]), "raw", feedthrough=np.zeros((2, 2), bool), initial_states=True)
        t0 = time.perf_counter()
        from_truth = problem.fit_innovations(plant, gain=K, budget=400)
        rows["prediction error from the truth"].append(ek.step_fit(from_truth.model, plant).min())
        times["prediction error from the truth"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        from_era = problem.fit_innovations(ek.identify(e, order=plant.n_states, refine=False).model, budget=400)
        rows["prediction error, true order, from ERA"].append(ek.step_fit(from_era.model, plant).min())
        times["prediction error, true order, from ERA"].append(time.perf_counter() - t0)
        lower.append(minus_two_log_likelihood(from_era) - minus_two_log_likelihood(from_truth))
        t0 = time.perf_counter()
        rows["output error from the truth"].append(ek.step_fit(problem.fit(plant).model, plant).min())
        times["output error from the truth"].append(time.perf_counter() - t0)
    print(f"closed-loop records of the cooling benchmark, {args.seeds} seeds: step fit against the truth, "
          "min over channels")
    for label, f in rows.items():
        print(f"{label:38s} median {np.median(f):7.1f} %  range {min(f):8.1f}..{max(f):6.1f}  "
              f"median time {np.median(times[label]):5.1f} s   per seed: {' '.join(f'{v:.0f}' for v in f)}")
    print("-2 log-likelihood of the ERA-started true-order fit minus the truth-started one's, per seed: "
          + " ".join(f"{v:+.1f}" for v in lower) + f" (lower on {sum(v < 0 for v in lower)} of {len(lower)} seeds)")
    for label in ("erakit (default)", "erakit, noise_model='none'"):
        gap = np.median(rows["prediction error from the truth"]) - np.median(rows[label])
        print(f"{label}: median {gap:.1f} points below the prediction-error fit from the truth (target: at most 3)")


if __name__ == "__main__":
    main()
