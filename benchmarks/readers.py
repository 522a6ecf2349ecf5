"""Reading large logger files: seconds and peak memory of erakit.load_recording.

Writes a CSV of ROWS rows and 5 columns (time in seconds, 2 inputs, 2 outputs, about 10 significant
digits per cell, like a logger export), then loads it in a fresh Python process (imports and one
load of a tiny file done first: the library's code is a constant) and reports the wall time and the growth of the process's peak resident memory, against
the file's size and against the float64 arrays it becomes (ROWS x 5 x 8 bytes).

    python benchmarks/readers.py                 # 1,000,000 rows (target: <= 3 s, <= 5 x the data)
    python benchmarks/readers.py --rows 10000000 # 10 million rows (target: <= 30 s, <= 3 GB)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CHILD = r"""
import json, pathlib, resource, sys, tempfile, time
import erakit
# the imports and the first use of the parser (its code pages) are a constant, not the reader's cost
tiny = pathlib.Path(tempfile.mkdtemp()) / "tiny.csv"
tiny.write_text("time,valve,speed,superheat,power\n0,1,2,3,4\n1,1,2,3,4\n")
erakit.load_recording(tiny, inputs=["valve", "speed"], outputs=["superheat", "power"])
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
rec = erakit.load_recording(sys.argv[1], inputs=["valve", "speed"], outputs=["superheat", "power"])
dt = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
e = rec.segments[0]
print(json.dumps({"seconds": dt, "peak_growth_kib": peak - base, "samples": e.n_samples,
                  "segments": len(rec.segments), "dt": e.dt, "last_power": float(e.y[-1, 1])}))
"""


def write_csv(path: Path, rows: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    with path.open("w") as fh:
        fh.write("time,valve,speed,superheat,power\n")
        chunk = 500_000
        for k0 in range(0, rows, chunk):
            k = np.arange(k0, min(rows, k0 + chunk))
            data = np.column_stack([0.1 * k, 40 + 2 * (k % 997 > 500), 55 + rng.normal(0, 1, k.size),
                                    8 + rng.normal(0, 0.3, k.size), 1500 + rng.normal(0, 20, k.size)])
            np.savetxt(fh, data, fmt=["%.1f", "%.10g", "%.10g", "%.10g", "%.10g"], delimiter=",")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3, help="loads (fresh processes); the best is reported")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.csv"
        t0 = time.perf_counter()
        write_csv(path, args.rows)
        size = path.stat().st_size
        print(f"wrote {args.rows:,} rows x 5 columns, {size / 2 ** 20:.1f} MiB, in {time.perf_counter() - t0:.1f} s")
        runs = []
        for _ in range(args.repeat):
            out = subprocess.run([sys.executable, "-c", CHILD, str(path)], capture_output=True, text=True, check=True)
            runs.append(json.loads(out.stdout))
        best = min(runs, key=lambda r: r["seconds"])
        arrays = args.rows * 5 * 8
        mem = max(r["peak_growth_kib"] for r in runs) * 1024
        assert best["samples"] == args.rows and best["segments"] == 1 and best["dt"] == 0.1
        print(f"load_recording: {best['seconds']:.2f} s (best of {args.repeat}; all: "
              + ", ".join(f"{r['seconds']:.2f}" for r in runs) + " s)")
        print(f"peak memory growth: {mem / 2 ** 20:.0f} MiB = {mem / size:.2f} x the file, "
              f"{mem / arrays:.2f} x its float64 arrays ({arrays / 2 ** 20:.0f} MiB)")


if __name__ == "__main__":
    main()
