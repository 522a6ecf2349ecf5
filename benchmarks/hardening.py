"""Hostile input, thousands of draws: tracebacks, hangs, partial or lost files, silent nonsense.

Every draw of ``erakit.benchmark.malformed`` goes through the command line as a user would run it
(``erakit identify`` on a malformed CSV, ``erakit reduce`` on a malformed model file), in-process,
each with a 60 s alarm. Counted:

* tracebacks: an exit status other than 0 and 2, or stderr that is not one ``erakit: error:`` line;
* hangs: a draw that ran past 60 s;
* partial or lost files: an output left behind by a failed run, a temporary file left over,
  an input changed (checked for both kinds of draw);
* accepted records whose model fits them poorly (below 50 %) without a warning that says so (that the
  model explains only so much of an output, or that the records show no response of it).

    python benchmarks/hardening.py                  # 2000 CSV and 1000 model-file draws
    python benchmarks/hardening.py --csv 300 --models 300
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from erakit.benchmark import cooling_plant
from erakit.benchmark.malformed import malformed_csv, malformed_model
from erakit.cli import main

LIMIT_S = 60


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang()


def run(argv: list[str]) -> tuple[int | str, str, str, float]:
    out, err = io.StringIO(), io.StringIO()
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(LIMIT_S)
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code: int | str = main(argv)
    except Hang:
        code = "hang"
    except BaseException as exc:  # a traceback the CLI let through
        code = f"raised {type(exc).__name__}: {exc}"[:200]
    finally:
        signal.alarm(0)
    return code, out.getvalue(), err.getvalue(), time.perf_counter() - t0


def breaches(label: str, code: int | str, err: str, src: Path, data: bytes, out: Path) -> list[str]:
    """What one draw did against the contract: a traceback or hang, a file left by a failed run, a
    changed input, a temporary file left over (removed, so that the next draw starts clean)."""
    found = []
    if code not in (0, 2) or (code == 2 and (err.count("\n") != 1 or not err.startswith("erakit: error: "))):
        found.append(f"{label}: traceback or hang: {code} {err[:200]!r}")
    if code == 2 and out.exists():
        found.append(f"{label}: a failed run left {out.name}")
    if src.read_bytes() != data:
        found.append(f"{label}: the input changed")
    for f in os.listdir(src.parent):
        if f.endswith(".tmp"):
            found.append(f"{label}: left {f}")
            os.unlink(src.parent / f)
    return found


def main_() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--csv", type=int, default=2000)
    ap.add_argument("--models", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    bad: list[str] = []
    outcomes: Counter = Counter()
    slowest = (0.0, "")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for k in range(args.csv):
            data, family = malformed_csv(rng)
            src, out = d / "rec.csv", d / "model.json"
            src.write_bytes(data)
            code, stdout, err, sec = run(["identify", str(src), "--inputs", "valve,speed", "--outputs",
                                          "superheat,power", "-o", str(out)])
            slowest = max(slowest, (sec, f"csv {family} #{k}"))
            outcomes[("csv", family, code if code in (0, 2) else "BAD")] += 1
            bad += breaches(f"csv #{k} ({family})", code, err, src, data, out)
            if code == 0:
                # "fit on rec.csv: superheat 89.44 %, power 89.14 %"
                fits = [float(item.split()[-2]) for line in stdout.splitlines() if line.startswith("fit on ")
                        for item in line.rsplit(": ", 1)[1].split(", ")]
                said = "the model explains only" in stdout or "the records show no response of" in stdout
                if min(fits, default=100.0) < 50 and not said:
                    bad.append(f"csv #{k} ({family}): fit {min(fits):.1f} % on its own record, no warning")
                out.unlink()
        base = cooling_plant(dt=1.0, output_delay_s=(2.0, 0.0)).to_dict()
        for k in range(args.models):
            data, family = malformed_model(rng, base)
            src, out = d / "m.json", d / "r.json"
            src.write_bytes(data)
            code, _, err, sec = run(["reduce", str(src), "--order", "2", "-o", str(out)])
            slowest = max(slowest, (sec, f"model {family} #{k}"))
            outcomes[("model", family, code if code in (0, 2) else "BAD")] += 1
            bad += breaches(f"model #{k} ({family})", code, err, src, data, out)
            if out.exists():
                out.unlink()
    by = Counter()
    for (kind, family, code), n in outcomes.items():
        by[(kind, code)] += n
    print(f"draws: {args.csv} CSV records through 'erakit identify', {args.models} model files through 'erakit reduce'")
    print("outcomes: " + ", ".join(f"{kind} exit {code}: {n}" for (kind, code), n in sorted(by.items(), key=str)))
    fam = Counter()
    for (kind, family, code), n in outcomes.items():
        fam[f"{kind}:{family}"] += n
    print("families: " + ", ".join(f"{k} {n}" for k, n in sorted(fam.items())))
    print(f"slowest draw: {slowest[0]:.1f} s ({slowest[1]}); limit {LIMIT_S} s")
    print(f"contract breaches (tracebacks, hangs, partial or lost files, silent poor fits): {len(bad)}")
    for line in bad[:20]:
        print("  " + line)


if __name__ == "__main__":
    main_()
