"""A weakly excited mode (issue 15): hammer tests where one of the structure's four modes is barely seen.

Run: python3 benchmarks/weak_mode.py [--seeds 20] [--scale 0.38]

The 3x3 structure of erakit.benchmark (four lightly damped modes, 1.7 .. 8.8 Hz) with the third
mode's shape (6.2 Hz, 2 % damping) scaled by ``--scale``, so that its damping has a Cramer-Rao
standard deviation of about 5 % at 2 % noise (printed: the ML fit's own asymptotic standard
deviation, median over seeds). Each seed: one hammer test per input (erakit.benchmark.
simulate_hammer_tests, noise 2 %), identified by erakit with default options, and fitted by maximum
likelihood started from the true structure (the same fit problem, the true order and structure).
Score: the relative error of the weak mode's damping ratio (a seed where a model has no pair within
5 % of 6.2 Hz counts as 100 %), median over seeds; target: erakit's median at most 1.1 times the ML
fit's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import STRUCTURE_DAMPING, STRUCTURE_FREQUENCIES_HZ, STRUCTURE_SHAPES, simulate_hammer_tests, \
    structure_model
from erakit.data import Records
from erakit.refine import FitProblem

WEAK = 2                      # the 6.2 Hz mode


def weak_damping(model: ek.StateSpaceModel) -> float:
    """The damping ratio of the model's pair nearest the weak mode (NaN where none is within 5 %)."""
    pairs = [m for m in model.modes() if m.kind == "complex"]
    if not pairs:
        return float("nan")
    near = min(pairs, key=lambda m: abs(m.frequency_hz - STRUCTURE_FREQUENCIES_HZ[WEAK]))
    if abs(near.frequency_hz - STRUCTURE_FREQUENCIES_HZ[WEAK]) > 0.05 * STRUCTURE_FREQUENCIES_HZ[WEAK]:
        return float("nan")
    return float(near.damping_ratio)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--scale", type=float, default=0.38)
    args = ap.parse_args()
    shapes = STRUCTURE_SHAPES.copy()
    shapes[:, WEAK] *= args.scale
    truth = structure_model(shapes=shapes)
    zeta = STRUCTURE_DAMPING[WEAK]
    err = {"erakit (default)": [], "maximum likelihood from the truth": []}
    orders, cr, secs = [], [], []
    for seed in range(args.seeds):
        tests = simulate_hammer_tests(noise_level=0.02, seed=seed, model=truth)
        t0 = time.perf_counter()
        ident = ek.identify(tests)
        secs.append(time.perf_counter() - t0)
        orders.append(ident.model.n_states)
        domain = ident.refinement.domain if ident.refinement is not None else "raw"
        ml = FitProblem(Records.analyze(tests), domain).fit(truth, covariance=True)
        u = ml.uncertainty()
        z_ml, z_all = weak_damping(ml.model), np.array(u["damping_ratios"])
        cr.append(np.array(u["damping_ratios_ci95"])[np.argmin(np.abs(z_all - z_ml))] / 1.96 / zeta)
        for label, z in (("erakit (default)", weak_damping(ident.model)), ("maximum likelihood from the truth", z_ml)):
            err[label].append(1.0 if np.isnan(z) else abs(z - zeta) / zeta)
    print(f"hammer tests of the structure, mode 3 ({STRUCTURE_FREQUENCIES_HZ[WEAK]} Hz, {100 * zeta:.0f} % damping) "
          f"scaled by {args.scale}, 2 % noise, {args.seeds} seeds: Cramer-Rao std of its damping {100 * np.median(cr):.1f} %")
    for label, e in err.items():
        e = 100 * np.array(e)
        print(f"{label:36s} damping error median {np.median(e):6.2f} %  range {e.min():6.2f}..{e.max():7.2f} %  "
              f"mode missed on {int(np.sum(e >= 100))} seeds")
    print(f"erakit orders {sorted(set(orders))}, median time {np.median(secs):.1f} s")
    ratio = np.median(err["erakit (default)"]) / np.median(err["maximum likelihood from the truth"])
    print(f"erakit / maximum likelihood: {ratio:.2f} (target: at most 1.1)")


if __name__ == "__main__":
    main()
