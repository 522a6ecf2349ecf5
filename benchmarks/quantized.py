"""Quantized records (issue 15, a record shape the other benchmarks never try): outputs read in steps.

Run: python3 benchmarks/quantized.py [--seeds 3]

Plant loggers round what they store (a superheat in 0.1 K, a power in 10 W; a CSV written with two
decimals), and where the sensor's noise is below that resolution a slow response reads in single
steps and a settled output holds one value: the sample-to-sample changes then have no spread at all,
and every noise level measured from them is zero. Each row rounds the cooling benchmark's records
(``simulate_step_tests`` with an operating point of 8 K and 3000 W; ``simulate_staggered_test``;
``simulate_random_binary_test``) to ``levels`` steps over each output's range and identifies them with
``erakit.identify`` (default options). Columns: how many of the seeds were refused (the error's
start is printed once), the unit-step fit against the true plant (min over channels, median over the
seeds), the same for the output-error fit started from the true plant on the same rounded records (what
the data allow), the orders, and the median seconds. Last, the benchmark's hammer tests of the 3x3
structure (0.2 % noise) rounded the same way, scored on its four modes: the orders, the largest error of
the modes nearest the true ones (frequency and damping, %), how many extra pairs the model has, seconds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import (
    STRUCTURE_DAMPING,
    STRUCTURE_FREQUENCIES_HZ,
    cooling_plant,
    simulate_hammer_tests,
    simulate_random_binary_test,
    simulate_staggered_test,
    simulate_step_tests,
)
from erakit.data import Records
from erakit.refine import FitProblem

OPERATING_POINT = ([40.0, 50.0], [8.0, 3000.0])


def rounded(records: list[ek.Experiment], levels: int | None) -> list[ek.Experiment]:
    """The records with each output rounded to ``levels`` steps over its range across them (one sensor, one
    resolution); as they are with ``levels`` None."""
    if levels is None:
        return records
    step = np.max([np.ptp(e.y, axis=0) for e in records], axis=0) / levels
    return [ek.Experiment(e.time, e.u, np.round(e.y / step) * step, inputs=e.inputs, outputs=e.outputs,
                          source=e.source) for e in records]


CASES = {
    "step tests": (lambda seed, level: simulate_step_tests(noise="measurement", level=level, seed=seed,
                                                           operating_point=OPERATING_POINT), 1.0),
    "staggered steps": (lambda seed, level: [simulate_staggered_test(level=level, seed=seed)], 1.0),
    "random binary": (lambda seed, level: [simulate_random_binary_test(level=level, seed=seed)], 2.0),
}
ROWS = [("step tests", 0.005, None), ("step tests", 0.005, 1000), ("step tests", 0.005, 100),
        ("step tests", 0.005, 30), ("step tests", 0.02, 100), ("step tests", 0.02, 30),
        ("staggered steps", 0.005, 200), ("staggered steps", 0.005, 50),
        ("random binary", 0.005, 200), ("random binary", 0.005, 50)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    print(f"{'records':16s} {'noise':>6s} {'levels':>7s} {'refused':>8s} {'step fit %':>11s} {'from truth %':>13s}"
          f"  {'orders':14s} {'seconds':>8s}")
    for case, noise, levels in ROWS:
        make, dt = CASES[case]
        truth = cooling_plant(dt=dt)
        fits, yard, orders, secs, refused, why = [], [], [], [], 0, ""
        for seed in range(args.seeds):
            recs = rounded(make(seed, noise), levels)
            t0 = time.perf_counter()
            try:
                model = ek.identify(recs).model
            except ek.ErakitError as exc:
                refused += 1
                why = why or str(exc)[:110]
                continue
            secs.append(time.perf_counter() - t0)
            fits.append(float(ek.step_fit(model, truth).min()))
            orders.append(model.n_states)
            ref = FitProblem(Records.analyze(recs), "raw").fit(truth, budget=100)
            yard.append(float(ek.step_fit(ref.model, truth).min()))
        med = (lambda v: f"{np.median(v):.2f}" if v else "-")
        print(f"{case:16s} {noise:6.3f} {levels or '-'!s:>7s} {refused:>4d} of {args.seeds} {med(fits):>11s} "
              f"{med(yard):>13s}  {sorted(set(orders))!s:14s} {med(secs):>8s}")
        if why:
            print(f"    refused: {why}...")
    hammer(args.seeds)


def hammer(seeds: int) -> None:
    """The hammer rows: modal errors of the structure's four modes on rounded hammer tests."""
    F, Z = np.array(STRUCTURE_FREQUENCIES_HZ), np.array(STRUCTURE_DAMPING)
    print(f"\n{'hammer tests':16s} {'levels':>7s} {'refused':>8s} {'orders':>10s} {'freq err %':>11s} "
          f"{'damp err %':>11s} {'extra pairs':>12s} {'seconds':>8s}")
    for levels in (None, 200, 50):
        orders, ef, ez, extra, secs, refused = [], [], [], [], [], 0
        for seed in range(seeds):
            recs = rounded(simulate_hammer_tests(noise_level=0.002, seed=seed), levels)
            t0 = time.perf_counter()
            try:
                model = ek.identify(recs).model
            except ek.ErakitError:
                refused += 1
                continue
            secs.append(time.perf_counter() - t0)
            orders.append(model.n_states)
            pairs = [m for m in model.modes() if m.kind == "complex"]
            f = np.array([m.frequency_hz for m in pairs])
            z = np.array([m.damping_ratio for m in pairs])
            near = [int(np.argmin(np.abs(f - fk))) for fk in F]
            ef.append(float(np.max(np.abs(f[near] - F) / F)) * 100)
            ez.append(float(np.max(np.abs(z[near] - Z) / Z)) * 100)
            extra.append(len(pairs) - len(set(near)))
        med = (lambda v, fmt=".3f": format(float(np.median(v)), fmt) if v else "-")
        print(f"{'':16s} {levels or '-'!s:>7s} {refused:>4d} of {seeds} {sorted(set(orders))!s:>10s} "
              f"{med(ef):>11s} {med(ez, '.2f'):>11s} {sorted(set(extra))!s:>12s} {med(secs, '.2f'):>8s}")


if __name__ == "__main__":
    main()
