"""Reduction and control benchmark (issue 6): the capacity-step scenario on the true plant.

Run: python3 benchmarks/control_issue.py [--seeds 10] [--order auto|6]

For each seed: step tests at L = 2 % with 7 s / 3 s sensor dead times (benchmark.md), a model
identified from them as `erakit identify` does (automatic order; `--order 6` forces the full
order), its 4-state DC-matched balanced reduction (when it has more than 4 states), PI / LQI /
MPC designed on that, and the loop closed on the true 6-state plant with its dead times
(scenario noise seed = seed). Prints the reduction bounds on the first identified model, one
line per seed and design, the scenario table (median and worst over seeds) and the targets.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import erakit as ek
from erakit.benchmark import cooling_plant, simulate_step_tests

DESIGNS = ("pi", "lqi", "mpc")


def reduction_table(model: ek.StateSpaceModel) -> None:
    print(f"\nReduction of the identified {model.n_states}-state model (sigma_(r+1) <= ||G - Gr||_inf <= bound):")
    print(f"  {'r':>2s} {'method':>11s} {'sigma_(r+1)':>12s} {'||G-Gr||inf':>12s} {'bound':>11s}  holds  DC err")
    for r in range(1, model.n_states):
        for method in ("balanced", "dc-matched", "modal"):
            try:
                red = ek.reduce(model, r, method=method)
            except ek.ModelError as exc:
                print(f"  {r:2d} {method:>11s}  ({exc})")
                continue
            e = red.hinf_error.value
            ok = red.lower_bound * (1 - 1e-7) <= e <= red.error_bound * (1 + 1e-7)
            dc = np.abs(red.model.dc_gain() - model.dc_gain()).max() / np.abs(model.dc_gain()).max()
            print(f"  {r:2d} {method:>11s} {red.lower_bound:12.4g} {e:12.4g} {red.error_bound:11.4g}  "
                  f"{'yes' if ok else 'NO':>5s}  {dc:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--order", default="auto")
    args = ap.parse_args()
    order = args.order if args.order == "auto" else int(args.order)
    plant = cooling_plant(dt=1.0, output_delay_s=(7.0, 3.0))
    table = {d: [] for d in DESIGNS}
    failed = {d: [] for d in DESIGNS}
    for seed in range(args.seeds):
        tests = simulate_step_tests(noise="measurement", level=0.02, seed=seed, output_delay_s=(7.0, 3.0))
        model = ek.identify(tests, order=order).model
        if seed == 0 or model.n_states > 4 and not any(table.values()):
            reduction_table(model)
        scen = ek.capacity_step(plant, seed=seed)
        for d in DESIGNS:
            try:
                st = ek.control_study(model, design=d, reduce_to=min(4, model.n_states), plant=plant,
                                      scenario=scen, baseline=False)
            except ek.ErakitError as exc:
                failed[d].append((seed, str(exc)))
                print(f"seed {seed} {d}: design failed: {exc}", flush=True)
                continue
            r = st.result
            table[d].append((seed, r))
            m = r.metrics
            print(f"seed {seed} {d}: identified order {model.n_states}, dead times {model.output_delay_s.tolist()} s; "
                  f"superheat IAE {m['superheat']['iae']:.1f}, worst |e| {m['superheat']['max_abs_error']:.3f} K, "
                  f"power settles {m['power']['settling_time_s']} s, stable {r.stability['stable']}", flush=True)
    print(f"\nCapacity step on the true plant, {args.seeds} seeds; design model: identify (order {args.order}), "
          "then a dc-matched reduction to 4 states where it has more")
    print("  median [worst] over seeds")
    metrics = [
        ("superheat IAE [K s]", lambda r: r.metrics["superheat"]["iae"], max),
        ("superheat worst |error| [K]", lambda r: r.metrics["superheat"]["max_abs_error"], max),
        ("superheat minimum [K]", lambda r: r.metrics["superheat"]["min"], min),
        ("power IAE [W s]", lambda r: r.metrics["power"]["iae"], max),
        ("power settling +-3 W [s]", lambda r: r.metrics["power"]["settling_time_s"] or np.inf, max),
        ("power overshoot [%]", lambda r: r.metrics["power"]["overshoot_percent"], max),
        ("valve total variation [%]", lambda r: r.metrics["valve"]["total_variation"], max),
        ("speed total variation [%]", lambda r: r.metrics["speed"]["total_variation"], max),
        ("commands clipped (both inputs)", lambda r: r.metrics["valve"]["commands_clipped"]
         + r.metrics["speed"]["commands_clipped"], max),
        ("applied limit violations", lambda r: r.metrics["valve"]["limit_violations"]
         + r.metrics["speed"]["limit_violations"], max),
        ("spectral radius (linear loop)", lambda r: r.stability["spectral_radius"], max),
        ("input disk margin alpha", lambda r: r.stability.get("disk_margin", np.nan), min),
        ("additive margin 1/||KS||", lambda r: r.stability.get("additive_margin", np.nan), min),
        ("||plant - design||_inf", lambda r: r.stability.get("plant_minus_design_hinf", np.nan), max),
    ]
    print(f"  {'metric':34s}" + "".join(f"{d:>20s}" for d in DESIGNS))
    for name, fn, worst in metrics:
        cells = []
        for d in DESIGNS:
            v = np.array([fn(r) for _, r in table[d]], float)
            cells.append(f"{np.median(v):10.4g} [{worst(v):7.4g}]" if v.size else "-")
        print(f"  {name:34s}" + "".join(f"{c:>20s}" for c in cells))
    if table["mpc"]:
        qp = np.array([r.metrics["qp_solve_ms_median"] for _, r in table["mpc"]])
        qpw = np.array([r.metrics["qp_solve_ms_max"] for _, r in table["mpc"]])
        print(f"  MPC QP solve per step: median {np.median(qp):.2f} ms, worst {qpw.max():.2f} ms "
              f"(sample time 1000 ms); failures {sum(r.metrics['qp_failures'] for _, r in table['mpc'])}")
    pi_iae = {s: r.metrics["superheat"]["iae"] for s, r in table["pi"]}
    for d in ("lqi", "mpc"):
        ok, ratio = [], []
        for s, r in table[d]:
            m = r.metrics
            st = m["power"]["settling_time_s"]
            ok.append(r.stability["stable"] and st is not None and st <= 300
                      and m["superheat"]["max_abs_error"] <= 1.0 and m["superheat"]["min"] >= 3.0
                      and m["valve"]["limit_violations"] + m["speed"]["limit_violations"] == 0)
            if s in pi_iae:
                ratio.append(m["superheat"]["iae"] / pi_iae[s])
        print(f"  {d}: all targets met on {sum(ok)}/{args.seeds} seeds ({len(failed[d])} designs refused); "
              f"superheat IAE / PI: median {np.median(ratio):.3f}, worst {max(ratio):.3f} (target <= 0.5)")
    for d in DESIGNS:
        for s, why in failed[d]:
            print(f"  refused: seed {s} {d}: {why}")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"\n({time.perf_counter() - t0:.0f} s)")
