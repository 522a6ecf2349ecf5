"""Real-data benchmark (issue 7): measurement noise, dead times, interval coverage, paper setting.

Run: python3 benchmarks/noise_issue.py [--seeds 10] [--coverage-seeds 100]

Every identification is `erakit.identify(tests)` with no options, as
`erakit identify FILES --inputs valve,speed --outputs superheat,power -o model.json` does,
except the coverage row marked "order 6 given", which passes order=6 (a shared-mode model
of six states) as a user who knows the plant's order might.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import COOLING_INPUTS, COOLING_OUTPUTS, cooling_plant, simulate_step_tests
from erakit.benchmark.plant import cooling_entries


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


def _true_time_constants():
    """{"input -> output": sorted time constants (s)} of the benchmark plant, from its entries."""
    out = {}
    for (a, j), (_, den) in cooling_entries().items():
        out[f"{COOLING_INPUTS[j]} -> {COOLING_OUTPUTS[a]}"] = np.sort(-1.0 / np.roots(den).real)
    return out


def coverage(seeds):
    """Coverage of the 95 % intervals of the four DC gains and the six time constants.

    A time constant counts as covered when its channel's identified time constants (as many
    as the plant has there, matched in sorted order) have intervals containing the truth; a
    channel identified with another number of poles, or a model without per-channel modes
    and other than six real ones, counts all its time constants as not covered.
    """
    truth = _true_time_constants()
    taus = np.sort(np.concatenate(list(truth.values())))
    gain = cooling_plant().dc_gain()
    for label, kw in (("automatic order", {}), ("order 6 given", {"order": 6})):
        hit_g = n_g = hit_t = n_t = 0
        structured = 0
        for seed in range(seeds):
            tests = simulate_step_tests(noise="measurement", level=0.02, seed=seed)
            unc = ek.identify(tests, **kw).model.uncertainty
            g, gh = np.array(unc["dc_gain"]), np.array(unc["dc_gain_ci95"])
            hit_g += int(np.sum(np.abs(g - gain) <= gh))
            n_g += 4
            t, th = np.array(unc["time_constants_s"]), np.array(unc["time_constants_ci95_s"])
            chans = unc.get("time_constant_channels", [None] * t.size)
            n_t += taus.size
            if any(chans):
                structured += 1
                for name, true in truth.items():
                    sel = [i for i, c in enumerate(chans) if c == name]
                    if len(sel) == true.size:
                        o = np.argsort(t[sel])
                        hit_t += int(np.sum(np.abs(t[sel][o] - true) <= th[sel][o]))
            elif t.size == taus.size:
                o = np.argsort(t)
                hit_t += int(np.sum(np.abs(t[o] - taus) <= th[o]))
        print(f"coverage of 95 % intervals, L = 0.02, {seeds} seeds, {label}: DC gains {100 * hit_g / n_g:.1f} % "
              f"of {n_g}; time constants {100 * hit_t / n_t:.1f} % of {n_t} (per-channel models on "
              f"{structured}/{seeds} seeds)")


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
