"""Throughput (issue 18): seconds and peak memory of identification on the issue's cases, against a
baseline release in the same run.

Each case runs in a fresh single-threaded process (``OMP_NUM_THREADS=1``) and reports its wall time and
the growth of its peak resident memory; with ``--baseline SRC`` (the ``src`` folder of another checkout,
e.g. ``git worktree add /tmp/base <commit>`` then ``--baseline /tmp/base/src``) every case also runs on
that code, alternating, and the ratio is printed; each code runs ``--repeat`` times (3) and its median run
is printed. Cases and targets:

* ``steps``: the benchmark's L = 2 % step tests, 10 seeds, seconds per identification (target 0.1 s);
* ``long``: two step tests of 200,001 samples, dt 1 s, 1 % noise (target 15 s, 1 GiB);
* ``general``: a 4x4 record of 6,400 samples from an 8-state plant (4 real modes, 2 lightly damped
  pairs), random binary inputs, coloured noise (target 10 s);
* ``nonlinear`` (not run by default): the first 2/3 (6,400 samples) of a 4x4 record of 9,600 samples, the
  size of the largest further DaISy records, from a 14-state plant (real modes and pairs drawn at random,
  weak ones among them) behind a static nonlinearity, filtered random inputs held for 6 samples, an
  AR(0.95) disturbance and offsets: a record whose BIC keeps falling with the order (the climb goes to
  13), the whitened search redone and a channel search on 16 channels. Target: issue 15's 30 s per real
  record. Its fit column is the validation fit on the last 1/3 (min over outputs), not a step fit.

    python benchmarks/throughput.py [--cases steps,general] [--baseline /tmp/base/src] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
import numpy as np
import erakit
from erakit.benchmark import cooling_plant, simulate_step_tests

def general():
    from scipy.signal import lfilter
    rng = np.random.default_rng(0)
    A = np.zeros((8, 8)); A[:4, :4] = np.diag([0.97, 0.93, 0.85, 0.6])
    for k, (r, w) in enumerate([(0.95, 0.2), (0.9, 0.5)]):
        i = 4 + 2 * k
        A[i:i + 2, i:i + 2] = r * np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
    m = erakit.StateSpaceModel(A, rng.normal(size=(8, 4)) * 0.3, rng.normal(size=(4, 8)), np.zeros((4, 4)), dt=1.0)
    rng = np.random.default_rng(100)
    N = 6400
    u = np.repeat(rng.choice([-1.0, 1.0], size=(N // 8 + 1, 4)), 8, axis=0)[:N]
    y = m.simulate(u)
    y = y + lfilter([1.0], [1, -0.8], rng.normal(size=(N, 4)), axis=0) * 0.1 * y.std(axis=0)
    return [erakit.Experiment(np.arange(N) * 1.0, u, y)], m

def nonlinear():
    from scipy.signal import lfilter
    from erakit.validation import compare
    rng = np.random.default_rng(0)
    n, N, p, q = 14, 9600, 4, 4
    A = np.zeros((n, n)); i = 0
    while i < n:
        if i + 1 < n and rng.random() < 0.4:
            r, w = rng.uniform(0.85, 0.98), rng.uniform(0.05, 1.0)
            A[i:i + 2, i:i + 2] = r * np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]]); i += 2
        else:
            A[i, i] = np.exp(-1 / rng.uniform(1.0, 80.0)); i += 1
    m = erakit.StateSpaceModel(A, rng.normal(size=(n, q)) * 0.3, rng.normal(size=(p, n)) * rng.uniform(0.05, 1, n),
                               np.zeros((p, q)), dt=3.0)
    u = lfilter([1.0], [1, -0.5], np.repeat(rng.normal(size=(N // 6 + 1, q)), 6, axis=0)[:N], axis=0)
    y = m.simulate(u)
    y = y + 0.15 * y ** 2 / y.std(axis=0) + 10.0
    y = y + lfilter([1.0], [1, -0.95], rng.normal(size=(N, p)), axis=0) * 0.03 * y.std(axis=0)
    train, val = erakit.Experiment(np.arange(N) * 3.0, u + 50.0, y).split(2 / 3)
    return [train], lambda model: float(compare(model, val).fit.min())

case = sys.argv[1]
score = None
if case == "nonlinear":
    exps, score = nonlinear()
    data = [exps]
elif case == "steps":
    data = [simulate_step_tests(noise="measurement", level=0.02, seed=s) for s in range(10)]
    truth = cooling_plant(dt=1.0)
elif case == "long":
    data = [simulate_step_tests(noise="measurement", level=0.01, seed=0, n_samples=200001, step_time_s=1000.0)]
    truth = cooling_plant(dt=1.0)
else:
    exps, truth = general()
    data = [exps]
erakit.identify(simulate_step_tests(n_samples=300))   # imports and first-call costs are not the case's
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
models = [erakit.identify(d).model for d in data]
dt = (time.perf_counter() - t0) / len(data)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base
fit = float(np.median([score(m) if score else erakit.step_fit(m, truth, duration_s=300.0).min() for m in models]))
print(json.dumps({"seconds": dt, "peak_mib": peak / 1024, "fit": fit, "order": [m.n_states for m in models]}))
"""

TARGETS = {"steps": "0.1 s per identification", "long": "15 s, 1 GiB", "general": "10 s",
           "nonlinear": "30 s (validation fit)"}


def run(case: str, src: str | None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if src:
        env["PYTHONPATH"] = src
    out = subprocess.run([sys.executable, "-c", CHILD, case], capture_output=True, text=True, env=env, timeout=3000)
    if out.returncode:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _median(runs: list[dict]) -> dict:
    """The run of median seconds (the first error, if any run failed)."""
    bad = [r for r in runs if "error" in r]
    if bad:
        return bad[0]
    return sorted(runs, key=lambda r: r["seconds"])[len(runs) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="steps,long,general")
    ap.add_argument("--baseline", help="the src folder of a baseline checkout to run beside this one")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each case per code, alternating (median printed)")
    args = ap.parse_args()
    print(f"{'case':10s} {'this: s':>9s} {'MiB':>7s} {'fit %':>7s}" + (f" {'base: s':>9s} {'MiB':>7s} {'fit %':>7s}"
                                                                      f" {'ratio':>6s}" if args.baseline else "")
          + "  target")
    for case in args.cases.split(","):
        # this code and the baseline alternate, ``--repeat`` times each: the median of each is printed, so a
        # burst of load on the shared machine lands on both or on neither
        news, olds = [], []
        for _ in range(args.repeat):
            news.append(run(case, None))
            if args.baseline:
                olds.append(run(case, args.baseline))
        new, old = _median(news), (_median(olds) if args.baseline else None)
        if "error" in new:
            print(f"{case:10s} failed: {new['error']}")
            continue
        line = f"{case:10s} {new['seconds']:9.3f} {new['peak_mib']:7.0f} {new['fit']:7.2f}"
        if old is not None:
            line += (f" {old['seconds']:9.3f} {old['peak_mib']:7.0f} {old['fit']:7.2f} {new['seconds'] / old['seconds']:6.2f}"
                     if "error" not in old else f"  baseline failed: {old['error']}")
        print(line + f"  {TARGETS[case]}  (orders {sorted(set(new['order']))})", flush=True)


if __name__ == "__main__":
    main()
