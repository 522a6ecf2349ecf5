"""Real-data benchmark (issue 7): measurement noise, dead times, interval coverage, paper setting.

Run: python3 benchmarks/noise_issue.py [--seeds 10] [--coverage-seeds 100]

Every identification is `erakit.identify(tests)` with no options, as
`erakit identify FILES --inputs valve,speed --outputs superheat,power -o model.json` does,
except the coverage rows marked "order 6 given", which pass order=6 as a user who knows
the plant's order would (with the automatic order the two weakest modes are usually below
the noise and there are fewer than six time constants to cover).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import COOLING_TIME_CONSTANTS_S, cooling_plant, simulate_step_tests


def score(levels, seeds, delays=(0.0, 0.0)):
    plant = cooling_plant(dt=1.0, output_delay_s=delays)
    for level in levels:
        fits, ok_delay, times = [], 0, []
        for seed in range(seeds):
            tests = simulate_step_tests(noise="measurement", level=level, seed=seed, output_delay_s=delays)
            t0 = time.perf_counter()
            m = ek.identify(tests).model
            times.append(time.perf_counter() - t0)
            fits.append(ek.step_fit(m, plant).min())
            ok_delay += m.output_delay.tolist() == [int(d) for d in delays]
        tag = f"L = {level:.2f}" + (f", dead times {delays[0]:g}/{delays[1]:g} s" if any(delays) else "")
        print(f"{tag:32s} median min fit {np.median(fits):6.2f} %  range {min(fits):6.1f}..{max(fits):5.1f}  "
              f"dead times exact {ok_delay}/{seeds}  median time {np.median(times):.1f} s")


def coverage(seeds):
    taus = np.array(COOLING_TIME_CONSTANTS_S)
    gain = cooling_plant().dc_gain()
    for label, kw in (("automatic order", {}), ("order 6 given", {"order": 6})):
        hit_g = n_g = hit_t = n_t = 0
        for seed in range(seeds):
            tests = simulate_step_tests(noise="measurement", level=0.02, seed=seed)
            unc = ek.identify(tests, **kw).model.uncertainty
            g, gh = np.array(unc["dc_gain"]), np.array(unc["dc_gain_ci95"])
            hit_g += int(np.sum(np.abs(g - gain) <= gh))
            n_g += 4
            t, th = np.array(unc["time_constants_s"]), np.array(unc["time_constants_ci95_s"])
            if t.size == 6:
                t_sorted = np.argsort(t)
                hit_t += int(np.sum(np.abs(t[t_sorted] - taus) <= th[t_sorted]))
                n_t += 6
        tc = f"{100 * hit_t / n_t:.1f} % of {n_t}" if n_t else "n/a (no 6-mode model)"
        print(f"coverage of 95 % intervals, L = 0.02, {seeds} seeds, {label}: DC gains {100 * hit_g / n_g:.1f} % "
              f"of {n_g}; time constants {tc}")


def paper(seeds):
    plant = cooling_plant(dt=1.0)
    fits = [ek.step_fit(ek.identify(simulate_step_tests(noise="paper", level=0.1, seed=s, n_samples=2051,
                                                       amplitudes=(1.0, 1.0))).model, plant).min()
            for s in range(seeds)]
    print(f"paper noise 10 %: median min fit {np.median(fits):.2f} % (range {min(fits):.1f}..{max(fits):.1f})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--coverage-seeds", type=int, default=100)
    args = ap.parse_args()
    score([0.02, 0.10], args.seeds)
    score([0.02], args.seeds, delays=(7.0, 3.0))
    paper(args.seeds)
    if args.coverage_seeds:
        coverage(args.coverage_seeds)


if __name__ == "__main__":
    main()
