"""A generated fleet of cooling machines: step-test records, a manifest and the truth.

Each unit is the benchmark plant with every gain, time constant and zero scaled by its own
factor in ``1 +- spread`` (default 30 %), sensor dead times of 0-8 s (superheat) and 0-4 s
(power), its own operating point, and measurement noise ``level`` (benchmark.md). About one
unit in 25 is broken on purpose, in one of three ways a building operator meets:

* ``frozen-sensor``: the superheat reading sticks at one value from 40 % to 75 % of a test (it fails);
* ``nan-gap``: a logging gap leaves 30 empty cells in a test (the valve is held through it: the gap is
  bridged, the record identified whole with those samples left out, with a warning);
* ``no-step``: the valve test never stepped (the input stays at rest; it fails).

``truth.json`` says per unit what is broken and what a correct run does with it (``expected``:
``"ok"``, ``"warning"`` or ``"failed"``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import scipy.signal as sig

from .._validation import check_int, check_positive, write_atomic
from ..models import StateSpaceModel
from .plant import COOLING_INPUTS, COOLING_OUTPUTS, simulate_step_tests, stack_channels

__all__ = ["BROKEN_KINDS", "EXPECTED", "cooling_variant", "make_fleet"]

BROKEN_KINDS = ("frozen-sensor", "nan-gap", "no-step")
#: What a correct fleet run does with each kind of unit.
EXPECTED = {None: "ok", "frozen-sensor": "failed", "nan-gap": "warning", "no-step": "failed"}


def cooling_variant(rng: np.random.Generator, *, spread: float = 0.3) -> StateSpaceModel:
    """The benchmark plant with each gain, time constant and zero scaled by ``U(1 - spread, 1 + spread)``."""
    f = lambda: float(rng.uniform(1 - spread, 1 + spread))  # noqa: E731
    k11, k12, k21, k22 = -5.6 * f(), 2.5 * f(), 34.0 * f(), 22.0 * f()
    t11, t12, t21a, t21b, t22a, t22b = 45 * f(), 60 * f(), 26 * f(), 68 * f(), 80 * f(), 90 * f()
    z21, z22 = 36 * f(), 630 * f()
    entries = {
        (0, 0): ([k11], [t11, 1.0]),
        (0, 1): ([k12], [t12, 1.0]),
        (1, 0): (k21 * np.array([-z21, 1.0]), np.polymul([t21a, 1.0], [t21b, 1.0])),
        (1, 1): (k22 * np.array([z22, 1.0]), np.polymul([t22a, 1.0], [t22b, 1.0])),
    }
    A, B, C, D = stack_channels({k: sig.tf2ss(*v) for k, v in entries.items()}, 2, 2)
    u0 = (float(rng.uniform(30, 50)), float(rng.uniform(45, 65)))
    y0 = (float(rng.uniform(6, 10)), float(rng.uniform(1200, 1800)))
    return StateSpaceModel(A, B, C, D, dt=0.0, inputs=COOLING_INPUTS, outputs=COOLING_OUTPUTS, u0=u0, y0=y0,
                           provenance={"method": "benchmark fleet variant"})


def _write(exp, path: Path, nan_rows: slice | None = None) -> None:
    header = ["time", *exp.inputs, *exp.outputs]
    rows = np.column_stack([exp.time, exp.u, exp.y])
    lines = [",".join(header)]
    for k, r in enumerate(rows):
        cells = [f"{v:.10g}" for v in r]
        if nan_rows is not None and nan_rows.start <= k < nan_rows.stop:
            cells[-2] = ""  # the superheat logger lost these samples
        lines.append(",".join(cells))
    write_atomic(path, "\n".join(lines) + "\n")


def make_fleet(out_dir: str | os.PathLike[str], *, units: int, seed: int = 0, level: float = 0.02,
               spread: float = 0.3, broken_every: int = 25, n_samples: int = 1500) -> Path:
    """Write ``units`` machines' step tests, ``manifest.csv`` and ``truth.json`` under ``out_dir``.

    Returns the manifest path. The manifest has one row per unit: ``unit``, ``files``
    (``;``-separated, relative to the manifest), ``inputs`` and ``outputs`` (``,``-separated).

    Examples
    --------
    >>> import tempfile, csv
    >>> from erakit.benchmark.fleet import make_fleet
    >>> with tempfile.TemporaryDirectory() as d:
    ...     man = make_fleet(d, units=3, n_samples=300)
    ...     with open(man) as fh:
    ...         rows = list(csv.DictReader(fh))
    >>> [r["unit"] for r in rows], rows[0]["inputs"]
    (['unit0000', 'unit0001', 'unit0002'], 'valve,speed')
    """
    units = check_int(units, "units", minimum=1)
    level = check_positive(level, "level", allow_zero=True)
    out = Path(out_dir)
    (out / "data").mkdir(parents=True, exist_ok=True)
    truth, manifest = {}, []
    for i in range(units):
        rng = np.random.default_rng([seed, i])
        plant = cooling_variant(rng, spread=spread)
        delays = (float(rng.integers(0, 9)), float(rng.integers(0, 5)))
        kind = BROKEN_KINDS[(i // broken_every) % len(BROKEN_KINDS)] if broken_every and i % broken_every == \
            broken_every - 1 else None
        tests = simulate_step_tests(noise="measurement" if level else "none", level=level or None,
                                    seed=int(rng.integers(2 ** 31)), output_delay_s=delays, plant=plant,
                                    n_samples=n_samples)
        if kind == "no-step":
            # the valve test never stepped: inputs at rest, outputs only noise about the operating point
            e = tests[0]
            std = level * np.max(np.abs(plant.dc_gain() * np.array([2.0, 5.0])), axis=1)
            y = plant.y0 + std * rng.standard_normal(e.y.shape)
            tests[0] = type(e)(e.time, np.tile(plant.u0, (e.n_samples, 1)), y, inputs=e.inputs, outputs=e.outputs,
                               source=e.source)
        if kind == "frozen-sensor":
            e = tests[1]
            y = e.y.copy()
            k1, k2 = int(0.4 * n_samples), int(0.75 * n_samples)
            y[k1:k2, 0] = y[k1, 0]
            tests[1] = type(e)(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source=e.source)
        name = f"unit{i:04d}"
        files = []
        for j, e in enumerate(tests):
            path = out / "data" / f"{name}_{e.inputs[j]}.csv"
            gap = slice(n_samples // 2, n_samples // 2 + 30) if kind == "nan-gap" and j == 0 else None
            _write(e, path, gap)
            files.append(path.relative_to(out).as_posix())
        ct = plant.c2d(1.0).replace(output_delay_s=delays)
        truth[name] = {"broken": kind, "expected": EXPECTED[kind], "dc_gain": plant.dc_gain().tolist(), "output_delay_s": list(delays),
                       "time_constants_s": sorted(plant.modes().time_constants_s.tolist()),
                       "u0": plant.u0.tolist(), "y0": plant.y0.tolist(), "plant": ct.to_dict()}
        manifest.append({"unit": name, "files": ";".join(files), "inputs": ",".join(COOLING_INPUTS),
                         "outputs": ",".join(COOLING_OUTPUTS)})
    man = out / "manifest.csv"
    lines = ["unit,files,inputs,outputs"] + [
        ",".join([m["unit"], m["files"], f'"{m["inputs"]}"', f'"{m["outputs"]}"']) for m in manifest]
    write_atomic(man, "\n".join(lines) + "\n")
    write_atomic(out / "truth.json", json.dumps(truth))
    return man
