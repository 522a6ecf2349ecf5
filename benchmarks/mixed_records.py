"""Records of different protocols together (issue 15, a record shape the other benchmarks never try): step
tests from rest beside an operating record that starts anywhere.

Run: python3 benchmarks/mixed_records.py [--seeds 5]

An engineer who has the machine's step tests and a stretch of its operating log identifies from both.
Each seed: the benchmark's step tests (``simulate_step_tests``, 2 % noise, dt 1 s) and a random binary
record of the same plant (``simulate_random_binary_test``, dt 1 s, 2 % noise), cut at sample 1000 (mid
sequence, the plant mid-transient) to 1500 samples. Rows: ``erakit.identify`` (default options) on the step
tests alone, on the step tests with the record's first 1500 samples, with the record cut mid-sequence, and
on that record alone. Columns: the unit-step fit against the true plant (min over channels; median and
range over the seeds), the orders, which records' initial states were estimated on the first seed
(``Refinement.states_estimated``), and the median seconds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import (
    cooling_plant,
    simulate_random_binary_test,
    simulate_step_tests,
)

PLANT = cooling_plant(dt=1.0)


def sets(seed: int) -> dict[str, list[ek.Experiment]]:
    steps = simulate_step_tests(noise="measurement", level=0.02, seed=seed)
    rbs = simulate_random_binary_test(seed=seed, n_samples=3000, dt=1.0, level=0.02)
    mid = rbs.part(1000, 2500)
    return {"step tests": steps, "step tests + record from its start": steps + [rbs.part(0, 1500)],
            "step tests + record cut mid-sequence": steps + [mid], "record cut mid-sequence alone": [mid]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    rows: dict[str, list] = {}
    for seed in range(args.seeds):
        for label, records in sets(seed).items():
            t0 = time.perf_counter()
            ident = ek.identify(records)
            row = rows.setdefault(label, [[], [], [], None])
            row[0].append(ek.step_fit(ident.model, PLANT).min())
            row[1].append(ident.model.n_states)
            row[2].append(time.perf_counter() - t0)
            if row[3] is None and ident.refinement is not None:
                states = getattr(ident.refinement, "states_estimated", None)   # absent before per-record states
                row[3] = "".join("x" if s else "." for s in states) if states is not None else \
                    ("all" if ident.refinement.initial_states else "none")
    print(f"step tests beside an operating record, {args.seeds} seeds: unit-step fit against the truth, min over "
          "channels (states estimated: x per record, . held at rest)")
    for label, (fits, orders, secs, states) in rows.items():
        print(f"{label:38s} median {np.median(fits):6.2f}  range {min(fits):7.2f}..{max(fits):6.2f}  orders "
              f"{orders}  states {states}  median {np.median(secs):4.1f} s", flush=True)


if __name__ == "__main__":
    main()
