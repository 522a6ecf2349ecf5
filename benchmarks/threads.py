"""BLAS threads (issue 18): erakit with the machine's default threads against OMP_NUM_THREADS=1, same run.

Run: python3 benchmarks/threads.py [--repeat 3]

identify() holds BLAS to one thread (threadpoolctl) while it works: its matrices are small, or
FFT-structured where they are large, and BLAS threads only contend there. Each case is timed in two
fresh processes, one with the environment as it is and one with OMP_NUM_THREADS=1 (and the other
BLAS variables) set, best of --repeat runs after a warm-up; the ratio default / single-threaded
should be about 1, never clearly above.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CASES = {
    "step tests, L = 2 %": "simulate_step_tests(noise='measurement', level=0.02, seed=0)",
    "hammer tests 3x3, 2 %": "simulate_hammer_tests(noise_level=0.02, seed=0)",
    "random binary, L = 5 %": "simulate_random_binary_test(seed=0)",
    "closed loop, 4000 samples": "simulate_closed_loop_test(seed=0)",
    "step tests, 60,000 samples": "simulate_step_tests(noise='measurement', level=0.01, seed=0, n_samples=60001)",
}

CHILD = """
import json, sys, time
import erakit as ek
from erakit.benchmark import *
rec = {expr}
ek.identify(rec)
best = min((lambda t0: (ek.identify(rec), time.perf_counter() - t0)[1])(time.perf_counter()) for _ in range({repeat}))
print(json.dumps(best))
"""

SINGLE = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


def timed(expr: str, repeat: int, single: bool) -> float:
    env = {k: v for k, v in os.environ.items() if k not in SINGLE}
    if single:
        env.update(SINGLE)
    out = subprocess.run([sys.executable, "-c", CHILD.format(expr=expr, repeat=repeat)], env=env, check=True,
                         capture_output=True, text=True).stdout
    return float(json.loads(out.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"{'case':30s} {'default threads':>16s} {'OMP_NUM_THREADS=1':>18s} {'ratio':>7s}")
    worst = 0.0
    for name, expr in CASES.items():
        t_def, t_one = timed(expr, args.repeat, False), timed(expr, args.repeat, True)
        worst = max(worst, t_def / t_one)
        print(f"{name:30s} {t_def:15.2f}s {t_one:17.2f}s {t_def / t_one:7.2f}")
    print(f"largest ratio default / single-threaded: {worst:.2f} (cores: {os.cpu_count()})")


if __name__ == "__main__":
    main()
