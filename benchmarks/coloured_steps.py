"""Step tests under a slow disturbance: the cooling benchmark's step tests with coloured output noise.

Run: python3 benchmarks/coloured_steps.py [--seeds 10]

Each case adds stationary autoregressive noise to both outputs of the benchmark's two step tests (1,500
samples each, the disturbance already running when a record starts), std 2 % of the largest DC gain times
the larger step (1.12 K on superheat, 6.8 W on power). Rows per case, median and range over the seeds of the
min-over-channels step fit against the true plant (300 s):

- erakit, default options (``identify(tests)``): the noise autoregression fitted where BIC prefers it;
- erakit with white noise assumed (``noise_model="none"``): the white-noise fit, as before;
- references from the true plant (6 states, its channel structure): the output-error fit, and the fit with
  the noise autoregression its own residuals show (the exact likelihood, re-estimated once);
- the 95 % DC-gain intervals' coverage of the true gains (4 channels per seed), both erakit rows.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from scipy.signal import lfilter

import erakit as ek
from erakit.benchmark import cooling_plant, simulate_step_tests
from erakit.data import Records
from erakit.refine import FitProblem, noise_autoregression, record_residuals

CASES = {"AR(1) 0.9": [1.0, -0.9], "AR(1) 0.97": [1.0, -0.97], "AR(2) 1.6, -0.7": [1.0, -1.6, 0.7],
         "white (control)": [1.0]}


def records(plant, ar, seed):
    rng = np.random.default_rng(1000 + seed)
    scale = 0.02 * np.abs(plant.dc_gain()).max(axis=1) * 5.0
    out = []
    for e in simulate_step_tests(noise="none"):
        v = lfilter([1.0], ar, rng.normal(size=(e.y.shape[0] + 1000, e.y.shape[1])), axis=0)[1000:]
        out.append(ek.Experiment(e.time, e.u, e.y + v / v.std(axis=0) * scale, inputs=e.inputs, outputs=e.outputs,
                                 source=e.source))
    return out


def covered(model, plant) -> tuple[int, int]:
    unc = model.uncertainty
    if "dc_gain" not in unc or "dc_gain_ci95" not in unc:
        return 0, 4
    g, h = np.asarray(unc["dc_gain"]), np.asarray(unc["dc_gain_ci95"])
    return int(np.sum(np.abs(g - plant.dc_gain()) <= h)), g.size


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    plant = cooling_plant(dt=1.0)
    fit = lambda m: float(ek.step_fit(m, plant, duration_s=300.0).min())  # noqa: E731
    for name, ar in CASES.items():
        rows = {"erakit (default)": [], "erakit, noise_model='none'": [], "output error from the truth": [],
                "autoregression from the truth": []}
        cov = {"erakit (default)": [0, 0], "erakit, noise_model='none'": [0, 0]}
        taken, times = 0, []
        for seed in range(args.seeds):
            tests = records(plant, ar, seed)
            t0 = time.perf_counter()
            ident = ek.identify(tests)
            times.append(time.perf_counter() - t0)
            white = ek.identify(tests, noise_model="none")
            taken += "noise_autoregression" in ident.model.provenance
            for key, m in (("erakit (default)", ident.model), ("erakit, noise_model='none'", white.model)):
                rows[key].append(fit(m))
                c, n = covered(m, plant)
                cov[key][0] += c
                cov[key][1] += n
            problem = FitProblem(Records.analyze(tests), "raw")
            oe = problem.fit(plant)
            rows["output error from the truth"].append(fit(oe.model))
            filters = noise_autoregression(record_residuals(problem, oe))[0]
            bj = replace(problem, whitening=filters).fit(oe.model)
            filters = noise_autoregression(record_residuals(replace(problem, whitening=filters), bj))[0]
            bj = replace(problem, whitening=filters).fit(bj.model)
            rows["autoregression from the truth"].append(fit(bj.model))
        print(f"{name}: noise model taken on {taken}/{args.seeds} seeds, median {np.median(times):.1f} s per "
              "identification")
        for key, v in rows.items():
            extra = f"  DC-gain coverage {100 * cov[key][0] / max(cov[key][1], 1):5.1f} % of {cov[key][1]}" \
                if key in cov else ""
            print(f"  {key:34s} median min fit {np.median(v):7.2f} %  range {min(v):7.1f}..{max(v):5.1f}{extra}")


if __name__ == "__main__":
    main()
