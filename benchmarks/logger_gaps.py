"""Logger gaps and faults: records that lost rows or cells, or whose logger wrote a dropout or held a reading,
read and identified as a user would, against the truth.

Run: python3 benchmarks/logger_gaps.py [--seeds 5] [--baseline /tmp/base/src]

Each case writes the records as logger CSV files, reads them with ``erakit.load_recording`` and
identifies the segments with default options (what ``erakit identify FILES ...`` runs); the score is
benchmark.md's: the minimum over channels of the unit-step fit against the noise-free cooling plant
(600 s), median and range over seeds, beside the same records without their gaps. ``--baseline SRC``
also runs every case on the ``src`` folder of another checkout (e.g. ``git worktree add /tmp/base
<commit>``), in a subprocess, for the before/after table.

Cases (the L = 2 % step tests at dt = 1 s, the step at 50 s; a random binary record at dt = 2 s):

* ``early``: the valve test loses 60 rows in its transient (samples 80-139);
* ``both``: each test loses 40 rows (120-159), and the speed test's power sensor 30 cells (300-329);
* ``sporadic``: the random binary record loses 60 single power cells at random (inputs logged);
* ``long``: the speed test loses 400 rows (300-699), more than a fifth of the record: split, the
  held part after it dropped (a control: bridging stays within its limit);
* ``dropout``: the valve test's power reads 0 for 10 samples in its transient (120-129: a logger's
  communication loss written as 0), and the speed test's for 3 (300-302);
* ``held``: the logger holds the valve test's last power reading for 40 samples (120-159) and the speed
  test's superheat reading for 25 (200-224).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, warnings
from pathlib import Path
import numpy as np
import erakit as ek
from erakit.benchmark import cooling_plant, simulate_random_binary_test, simulate_step_tests
from erakit.data import load_recordings

warnings.simplefilter("ignore")

def write(e, path, drop=(), blank=(), blank_col=3, zero=(), hold=()):
    rows = []
    values = np.column_stack([e.time, e.u, e.y])
    for k0, k1, col in hold:         # the logger repeats a reading
        values[k0:k1, 1 + col] = values[k0 - 1, 1 + col]
    for k0, k1, col in zero:         # a dropout written as 0
        values[k0:k1, 1 + col] = 0.0
    for k, r in enumerate(values):
        if k in drop:
            continue
        cells = [f"{v:.10g}" for v in r]
        if k in blank:
            cells[1 + blank_col] = ""
        rows.append(",".join(cells))
    Path(path).write_text(",".join(["time", *e.inputs, *e.outputs]) + "\n" + "\n".join(rows) + "\n")

case, seed, folder = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
if case == "sporadic":
    truth = cooling_plant(dt=2.0)
    exps = [simulate_random_binary_test(level=0.02, seed=seed, n_samples=3000)]
    rng = np.random.default_rng(100 + seed)
    how = [dict(blank=set(rng.choice(3000, 60, replace=False).tolist()))]
else:
    truth = cooling_plant(dt=1.0)
    exps = simulate_step_tests(noise="measurement", level=0.02, seed=seed)
    how = {"early": [dict(drop=set(range(80, 140))), {}],
           "both": [dict(drop=set(range(120, 160))), dict(drop=set(range(120, 160)), blank=set(range(300, 330)))],
           "long": [{}, dict(drop=set(range(300, 700)))],
           "dropout": [dict(zero=[(120, 130, 3)]), dict(zero=[(300, 303, 3)])],
           "held": [dict(hold=[(120, 160, 3)]), dict(hold=[(200, 225, 2)])]}[case]
paths = []
for k, (e, h) in enumerate(zip(exps, how)):
    paths.append(folder / f"{case}_{seed}_{k}.csv")
    write(e, paths[-1], **h)
io = dict(inputs=list(exps[0].inputs), outputs=list(exps[0].outputs))
whole = float(ek.step_fit(ek.identify(exps).model, truth, duration_s=600.0).min())
try:
    rec = load_recordings(paths, **io)
    got = float(ek.step_fit(ek.identify(list(rec.segments)).model, truth, duration_s=600.0).min())
    segs = len(rec.segments)
except ek.ErakitError as exc:
    got, segs = float("nan"), 0
print(json.dumps({"whole": whole, "gaps": got, "segments": segs}))
"""

CASES = ("early", "both", "sporadic", "long", "dropout", "held")


def run(case: str, seed: int, src: str | None, folder: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if src:
        env["PYTHONPATH"] = src
    out = subprocess.run([sys.executable, "-c", CHILD, case, str(seed), folder], capture_output=True, text=True,
                         env=env, timeout=3000, check=False)
    if out.returncode:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--baseline", help="the src folder of a baseline checkout to run beside this one")
    args = ap.parse_args()

    def cell(v):
        v = np.array(v, float)
        return f"{np.median(v):8.1f} ({np.nanmin(v):7.1f}..{np.nanmax(v):6.1f})" if np.isfinite(v).any() else "   refused"

    print(f"{'case':9s} {'whole records':>26s} {'with gaps':>26s} {'segments':>9s}"
          + (f" {'baseline with gaps':>26s} {'segments':>9s}" if args.baseline else ""))
    with tempfile.TemporaryDirectory() as folder:
        for case in args.cases.split(","):
            new = [run(case, s, None, folder) for s in range(args.seeds)]
            old = [run(case, s, args.baseline, folder) for s in range(args.seeds)] if args.baseline else None
            bad = [r["error"] for r in new + (old or []) if "error" in r]
            if bad:
                print(f"{case:9s} failed: {bad[0]}")
                continue
            line = (f"{case:9s} {cell([r['whole'] for r in new]):>26s} {cell([r['gaps'] for r in new]):>26s} "
                    f"{np.median([r['segments'] for r in new]):9.0f}")
            if old is not None:
                line += f" {cell([r['gaps'] for r in old]):>26s} {np.median([r['segments'] for r in old]):9.0f}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
