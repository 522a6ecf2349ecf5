"""Measurement-noise benchmark (the realistic plant test of benchmark.md).

Run: python3 benchmarks/measurement_noise.py [--seeds 10] [--levels 0.02 0.10]

Offsets, step at 50 s, 1500 samples, steps +2 / +5, Gaussian noise of L x the largest
steady step change on each output; score = min over the four channels of the unit-step
fit against the noise-free plant over 1000 s; median over seeds. The anchor is
python-control's ERA (order 6) on the differenced data, run on the same records.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import cooling_plant, simulate_step_tests


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--levels", type=float, nargs="+", default=[0.02, 0.10])
    args = ap.parse_args()
    plant = cooling_plant(dt=1.0)
    try:
        import control
    except ImportError:
        control = None
    print(f"{'L':>5} {'seed':>4} {'order':>5} {'erakit min fit %':>17} {'time s':>7} {'python-control ERA %':>21}")
    for level in args.levels:
        ours, pcs = [], []
        for seed in range(args.seeds):
            tests = simulate_step_tests(noise="measurement", level=level, seed=seed)
            t0 = time.perf_counter()
            ident = ek.identify(tests)
            el = time.perf_counter() - t0
            f = ek.step_fit(ident.model, plant).min()
            ours.append(f)
            fpc = float("nan")
            if control is not None:
                Y = ident.markov.h[:1401].transpose(1, 2, 0)
                sys_pc, _ = control.eigensys_realization(Y, 6, m=700, n=700, dt=1.0)
                try:
                    fpc = ek.step_fit(ek.StateSpaceModel.from_control(sys_pc, dt=1.0), plant).min()
                except ek.ErakitError:
                    pass
                pcs.append(fpc)
            print(f"{level:5.2f} {seed:4d} {ident.model.n_states:5d} {f:17.2f} {el:7.1f} {fpc:21.1f}")
        print(f"L = {level:.2f}: median min fit erakit {np.median(ours):.2f} % (range {min(ours):.1f}..{max(ours):.1f})"
              + (f"; python-control ERA {np.nanmedian(pcs):.1f} %" if pcs else ""))


if __name__ == "__main__":
    main()
