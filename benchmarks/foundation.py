"""Foundation benchmark: the figures issue 2 asks for, measured in one run.

Run: python3 benchmarks/foundation.py [--seeds 10]

Prints the clean-step identification (order, pole error, fit, d2c time constants),
Table 1, the Hankel singular values, the paper-noise score over seeds (erakit
with default settings, against python-control's ERA on the same data when it is
installed), and the hammer-test modal accuracy of the 3x3 structure.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import (COOLING_TIME_CONSTANTS_S, STRUCTURE_DAMPING, STRUCTURE_FREQUENCIES_HZ,
                              cooling_plant, simulate_hammer_tests, simulate_step_tests)
from erakit.benchmark.paper import table1


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    plant = cooling_plant(dt=1.0)

    t0 = time.perf_counter()
    ident = ek.identify(simulate_step_tests())
    dt_clean = time.perf_counter() - t0
    m = ident.model
    tp, ip = np.sort(plant.poles().real), np.sort(m.poles().real)
    taus = m.d2c().modes().time_constants_s
    print("== clean realistic step tests (offsets, step at 50 s, 1500 samples) ==")
    print(f"order {ident.era.order.order} ({ident.era.order.rule}); max pole rel. error "
          f"{np.max(np.abs(ip - tp) / tp):.2e}; min step fit {ek.step_fit(m, plant).min():.6f} %; "
          f"d2c tau max rel. error {np.max(np.abs(taus - COOLING_TIME_CONSTANTS_S) / COOLING_TIME_CONSTANTS_S):.2e}; "
          f"{dt_clean * 1000:.0f} ms")

    print("== Table 1 (paper: 8.6478e4 / 5.4764e8, 2.9896e5 / 1.9499e9) ==")
    for k, (c, o) in table1().items():
        print(f"{k:28s} {c:.4e} / {o:.4e}")

    h = plant.markov_parameters(2002)
    print("== HSV, 1000 x 1000 blocks (paper: 46.22 34.57 6.429 0.8461 0.01601 0.004925) ==")
    print(" ".join(f"{v:.4g}" for v in ek.hankel_svd(h, 1000, 1000, 7).s))

    print(f"== paper noise 10 %, {args.seeds} seeds, default settings ==")
    try:
        import control
    except ImportError:
        control = None
    ours, ours_era, pc = [], [], []
    for seed in range(args.seeds):
        tests = simulate_step_tests(noise="paper", level=0.10, seed=seed, n_samples=2051, amplitudes=(1.0, 1.0))
        t0 = time.perf_counter()
        idn = ek.identify(tests)
        el = time.perf_counter() - t0
        f = ek.step_fit(idn.model, plant).min()
        fe = ek.step_fit(ek.identify(tests, refine=False).model, plant).min()
        ours.append(f)
        ours_era.append(fe)
        line = (f"seed {seed}: erakit order {idn.model.n_states} (Hankel {idn.era.rows}) min fit {f:6.2f} %"
                f" [{el:.1f} s]; ERA alone {fe:7.2f} %")
        if control is not None:
            Y = idn.markov.h[:2001].transpose(1, 2, 0)  # python-control layout (outputs, inputs, time)
            sys_pc, _ = control.eigensys_realization(Y, 6, m=1000, n=1000, dt=1.0)
            mpc = ek.StateSpaceModel.from_control(sys_pc, dt=1.0)
            try:
                fpc = ek.step_fit(mpc, plant).min()
            except ek.ErakitError:
                fpc = float("nan")
            pc.append(fpc)
            line += f"; python-control ERA (order 6, 1000 rows) {fpc:8.1f} %"
        print(line)
    print(f"median min fit: erakit {np.median(ours):.2f} % (range {min(ours):.1f}..{max(ours):.1f}); "
          f"ERA alone {np.median(ours_era):.2f} %" + (f"; python-control {np.nanmedian(pc):.1f} %" if pc else ""))

    print("== 3x3 structure, clean hammer tests, dt = 0.02 s ==")
    idn = ek.identify(simulate_hammer_tests())
    modes = sorted(idn.model.modes(), key=lambda x: x.frequency_hz or 0)
    f = np.array([x.frequency_hz for x in modes])
    z = np.array([x.damping_ratio for x in modes])
    print(f"order {idn.model.n_states}; max rel. error frequency "
          f"{np.max(np.abs(f - STRUCTURE_FREQUENCIES_HZ) / STRUCTURE_FREQUENCIES_HZ):.2e}, damping "
          f"{np.max(np.abs(z - STRUCTURE_DAMPING) / STRUCTURE_DAMPING):.2e}")


if __name__ == "__main__":
    main()
