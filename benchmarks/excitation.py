"""Any-excitation benchmark (issue 3): staggered steps, random binary, hammer tests, OKID.

Run: python3 benchmarks/excitation.py [--seeds 10]

Every identification is `erakit.identify(records)` with no options (what
`erakit identify FILES --inputs ... --outputs ... -o model.json` runs), scored as in
benchmark.md: the minimum over the channels of the unit-step fit against the noise-free
plant over 1000 s, median over seeds. Hammer tests are scored on modal accuracy and on the
fit of the impulse response against the noise-free structure over the record.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import (STRUCTURE_DAMPING, STRUCTURE_FREQUENCIES_HZ, cooling_plant, simulate_hammer_tests,
                              simulate_random_binary_test, simulate_staggered_test, simulate_step_tests,
                              structure_model)
from erakit.markov import okid


def row(name, values, target, extra=""):
    v = np.array(values)
    print(f"{name:44s} median {np.median(v):7.2f}  range {v.min():7.2f}..{v.max():6.2f}  target {target}{extra}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    seeds = range(args.seeds)
    p1, p2 = cooling_plant(dt=1.0), cooling_plant(dt=2.0)

    fits, orders, times = [], [], []
    for s in seeds:
        t0 = time.perf_counter()
        m = ek.identify([simulate_staggered_test(level=0.02, seed=s)]).model
        times.append(time.perf_counter() - t0)
        fits.append(ek.step_fit(m, p1).min())
        orders.append(m.n_states)
    row("staggered steps, L = 2 %, min fit %", fits, ">= 97", f"  orders {sorted(set(orders))}  "
        f"median time {np.median(times):.1f} s")

    fits, dts, orders = [], set(), []
    for s in seeds:
        m = ek.identify([simulate_random_binary_test(level=0.05, seed=s)]).model
        fits.append(ek.step_fit(m, p2).min())
        dts.add(m.dt)
        orders.append(m.n_states)
    row("random binary, Ts = 2 s, L = 5 %, min fit %", fits, ">= 90", f"  model dt {sorted(dts)}  "
        f"orders {sorted(set(orders))}")

    truth = structure_model()
    F, Z = np.array(STRUCTURE_FREQUENCIES_HZ), np.array(STRUCTURE_DAMPING)
    ef, ez, ifit, orders = [], [], [], []
    for s in seeds:
        tests = simulate_hammer_tests(noise_level=0.02, seed=s)
        m = ek.identify(tests).model
        orders.append(m.n_states)
        pairs = sorted((x for x in m.modes() if x.kind == "complex"), key=lambda x: x.frequency_hz)
        f = np.array([x.frequency_hz for x in pairs])
        z = np.array([x.damping_ratio for x in pairs])
        if f.size == F.size:
            ef.append(100 * np.max(np.abs(f - F) / F))
            ez.append(100 * np.max(np.abs(z - Z) / Z))
        n = tests[0].n_samples
        ifit.append(ek.fit_percent(truth.markov_parameters(n).reshape(n, -1), m.markov_parameters(n).reshape(n, -1)).min())
    print(f"{'hammer 3x3, 2 % noise: orders found':44s} {orders}  (target 8)")
    row("hammer: max frequency error %", ef, "<= 0.5")
    row("hammer: max damping error %", ez, "<= 10")
    row("hammer: min impulse-response fit %", ifit, ">= 95")

    e = simulate_random_binary_test(level=0.0, seed=0, dt=1.0)
    est = okid([e], [ek.analyze_experiment(e)]).markov
    err = np.abs(est.h[:600] - p1.markov_parameters(600)).max()
    print(f"{'OKID, clean random binary: max Markov error':44s} {err:.2e}  (target 1e-8)")

    f_step, f_okid = [], []
    for s in seeds:
        tests = simulate_step_tests(noise="measurement", level=0.02, seed=s)
        f_step.append(ek.step_fit(ek.identify(tests).model, p1).min())
        f_okid.append(ek.step_fit(ek.identify(tests, method="okid").model, p1).min())
    row("step tests L = 2 %, step path, min fit %", f_step, "(anchor)")
    row("same records through OKID, min fit %", f_okid, ">= the step path")


if __name__ == "__main__":
    main()
