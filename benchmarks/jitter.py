"""Noisy and jittering inputs (issue 15, a record shape the other benchmarks never try): step tests whose
logged inputs are not clean steps.

Run: python3 benchmarks/jitter.py [--seeds 5]

A plant's logger often stores what an actuator did, not what it was told: a valve position read back by
a sensor (noisy, the valve itself steady), or an actuator that jitters about its level (a dither, a
hunting positioner, a speed drive's ripple) and drives the plant with it. Each row takes the benchmark's
step tests (one per input, the step at 50 s, 1500 samples of 1 s, 2 % output noise, ``cooling_plant``
with its operating point) and logs their inputs with white noise of the given share of the step on both
inputs:

- ``sensor``: the plant sees the clean steps, the log has the noise;
- ``jitter``: the plant is driven by the jittering inputs, as logged.

Columns: how the tests were read (step tests, general records that rest until the step, general records
that start mid-excitation), the unit-step fit of ``erakit.identify(records)`` (default options) against
the true plant (min over channels; median and range over the seeds), the same for the output-error fit
started from the true plant on the same records from rest, with the inputs erakit takes (what the data
allow: every record rests until its step; a step test's held inputs are its levels, whose variations
the outputs do not answer), and the median seconds.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

import erakit as ek
from erakit.benchmark import cooling_plant
from erakit.data import Records, TestInfo
from erakit.refine import FitProblem

PLANT = cooling_plant(dt=1.0, operating_point=True)
AMPLITUDES = np.array([2.0, 5.0])
ROWS = [("sensor", 0.01), ("sensor", 0.05), ("jitter", 0.01), ("jitter", 0.05), ("jitter", 0.10), ("jitter", 0.20)]


def step_tests(kind: str, share: float, seed: int) -> list[ek.Experiment]:
    """The two step tests with their inputs logged with white noise of ``share`` of each step."""
    rng = np.random.default_rng(seed)
    scale = np.max(np.abs(PLANT.dc_gain() * AMPLITUDES[None, :]), axis=1)
    records = []
    for j in range(2):
        u = np.tile(PLANT.u0, (1500, 1))
        u[50:, j] += AMPLITUDES[j]
        logged = u + share * AMPLITUDES * rng.standard_normal(u.shape)
        y = PLANT.simulate(logged if kind == "jitter" else u) + 0.02 * scale * rng.standard_normal((1500, 2))
        records.append(ek.Experiment(np.arange(1500.0), logged, y, inputs=PLANT.inputs, outputs=PLANT.outputs,
                                     source=f"step_{PLANT.inputs[j]}"))
    return records


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    print(f"step tests with noisy or jittering logged inputs, {args.seeds} seeds: unit-step fit against the truth, "
          "min over channels")
    print(f"{'inputs':18s} {'read as (step / general at rest / mid)':>40s} {'erakit median (range)':>26s} "
          f"{'truth-started OE':>17s} {'s':>5s}")
    for kind, share in ROWS:
        fits, refs, secs, read = [], [], [], np.zeros(3, int)
        for seed in range(args.seeds):
            records = step_tests(kind, share, seed)
            analyzed = Records.analyze(records)
            for t in analyzed.tests:
                read[0 if t.kind != "general" else 1 if t.at_rest else 2] += 1
            t0 = time.perf_counter()
            model = ek.identify(records).model
            secs.append(time.perf_counter() - t0)
            fits.append(ek.step_fit(model, PLANT).min())
            # the records rest until their steps: the truth-started fit from rest, at its operating point
            rested = analyzed.with_tests([t if t.at_rest else _rest(e, t) for e, t in analyzed])
            problem = FitProblem(rested, "raw", feedthrough=np.zeros((2, 2), bool))
            refs.append(ek.step_fit(problem.fit(PLANT).model, PLANT).min())
        print(f"{kind + f' {share:.0%}':18s} {' / '.join(str(v) for v in read):>40s} "
              f"{np.median(fits):8.2f} ({min(fits):7.2f}..{max(fits):6.2f}) {np.median(refs):17.2f} "
              f"{np.median(secs):5.1f}", flush=True)


def _rest(e: ek.Experiment, t: TestInfo) -> TestInfo:
    """A record's test taken as resting until its step at 50 s (what the yardstick assumes)."""
    return replace(t, start=50, at_rest=True, u0=e.u[:50].mean(axis=0), y0=e.y[:50].mean(axis=0))


if __name__ == "__main__":
    main()
