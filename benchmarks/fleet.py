"""Fleet benchmark (issue 4): generated machines identified on a local Dask cluster, end to end.

Run: python3 benchmarks/fleet.py [--units 1000] [--workers 2] [--check 10] [--no-refine]

Generates the fleet (``erakit benchmark fleet``), runs ``erakit fleet`` on it (wall time from
the command's start, cluster start-up included), checks that every broken unit failed with its
reason, recomputes ``--check`` good units with a single ``erakit.identify`` (same options) to
compare fits, scores each good unit against its true plant, and reruns to show it resumes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import erakit as ek
from erakit.benchmark.fleet import make_fleet
from erakit.fleet import identify_unit, read_manifest, run_fleet
from erakit.models import model_from_dict


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--units", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--check", type=int, default=10)
    ap.add_argument("--no-refine", action="store_true")
    args = ap.parse_args()
    options = {"refine": not args.no_refine}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        t0 = time.perf_counter()
        man = make_fleet(d / "in", units=args.units)
        t_gen = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = run_fleet(man, d / "out", workers=args.workers, options=options)
        t_run = time.perf_counter() - t0
        truth = json.loads((d / "in" / "truth.json").read_text())
        broken = {u: t["broken"] for u, t in truth.items() if t["expected"] == "failed"}
        gapped = {u for u, t in truth.items() if t["expected"] == "warning"}
        caught = sum(1 for r in res.rows if r["unit"] in broken and r["status"] != "ok")
        false_fail = [r for r in res.rows if r["unit"] not in broken and r["status"] != "ok"]
        warned = sum(1 for r in res.rows if r["unit"] in gapped and r["status"] == "ok" and r["warnings"])
        print(f"units {args.units} (broken {len(broken)}), workers {args.workers}, options {options}")
        print(f"generate: {t_gen:.1f} s; fleet end to end: {t_run:.1f} s "
              f"({t_run / args.units * args.workers:.2f} s per unit per worker)")
        print(f"broken units failed with a reason: {caught}/{len(broken)}; good units that failed: {len(false_fail)}")
        print(f"units with a logging gap identified (bridged or from segments), with a warning: {warned}/{len(gapped)}")
        for r in res.rows:
            if r["unit"] in broken:
                print(f"  {r['unit']} ({broken[r['unit']]}): {r['error'][:110]}")
        for r in false_fail[:5]:
            print(f"  UNEXPECTED {r['unit']}: {r['error'][:110]}")
        units = {u.unit: u for u in read_manifest(man)}
        good = [r for r in res.rows if r["status"] == "ok"]
        diffs = []
        for r in good[:args.check]:
            single = identify_unit(units[r["unit"]], options)["row"]
            diffs.append(abs(single["fit_min_percent"] - r["fit_min_percent"]))
        print(f"fit vs a single identify on {len(diffs)} units: largest difference {max(diffs, default=0):.2e} points")
        scores = []
        for r in good:
            m = model_from_dict(json.loads((d / "out" / r["model_file"]).read_text()))
            plant = model_from_dict(truth[r["unit"]]["plant"])
            scores.append(ek.step_fit(m, plant).min())
        print(f"score of the good units against their true plants (min unit-step fit): median "
              f"{np.median(scores):.2f} %, 10th percentile {np.percentile(scores, 10):.2f} %")
        t0 = time.perf_counter()
        again = run_fleet(man, d / "out", workers=args.workers, options=options, progress=False)
        print(f"rerun: {again.n_done_now} units run, {again.n_skipped} skipped, {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
