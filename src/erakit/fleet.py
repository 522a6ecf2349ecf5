"""Identify a fleet of machines in parallel on Dask distributed: resumable, one summary table.

A manifest (CSV) lists one unit per row: ``unit``, ``files`` (``;``-separated, relative to
the manifest or absolute), ``inputs`` and ``outputs`` (``,``-separated column names),
optionally ``time`` (the time column). Each unit runs :func:`erakit.identify` on a Dask
worker, exactly as ``erakit identify`` would with the same options; a unit that fails
(bad data, no excitation, ...) is recorded with its reason and never stops the others.

Output folder::

    models/<unit>.json     the model of each good unit (erakit-model/1)
    units/<unit>.json      the summary row of each finished unit (what makes a rerun resumable)
    summary.parquet        one row per unit (status, order, fit, time constants, DC gains,
    summary.csv            dead times, error message, warnings and their text, seconds)

Input files must be readable by the workers (the local cluster, or shared storage for an
existing cluster given by its scheduler address).
"""

from __future__ import annotations

import csv
import io
import json
import os
import socket
import sys
import time
import traceback
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._validation import write_all, write_atomic
from .exceptions import DataError, ErakitError, ParameterError
from .identify import IdentifyOptions

__all__ = ["FleetResult", "FleetUnit", "read_manifest", "run_fleet", "identify_unit"]


@dataclass(frozen=True)
class FleetUnit:
    """One machine of the manifest."""

    unit: str
    files: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    time: str = "time"


def read_manifest(path: str | os.PathLike[str]) -> list[FleetUnit]:
    """Parse a fleet manifest; relative file names are taken from the manifest's folder.

    Raises
    ------
    DataError
        For a missing manifest, missing columns, empty or duplicate unit ids, or a row
        without files, inputs or outputs. (Missing data files fail their unit only.)
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.DictReader(fh))
            header = rows[0].keys() if rows else []
    except FileNotFoundError:
        raise DataError(f"manifest {path} does not exist") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"cannot read manifest {path}: {exc}") from None
    need = ("unit", "files", "inputs", "outputs")
    missing = [c for c in need if c not in header]
    if not rows or missing:
        raise DataError(f"manifest {path} needs a header with columns {', '.join(need)} (optional: time) and one "
                        f"row per unit" + (f"; missing: {', '.join(missing)}" if rows else "; it has no rows"))
    units, seen = [], set()
    for k, r in enumerate(rows, start=2):
        uid = (r["unit"] or "").strip()
        if not uid or any(c in uid for c in "/\\") or uid in (".", ".."):
            raise DataError(f"manifest {path}, line {k}: unit id {uid!r} must be a non-empty name without slashes")
        if uid in seen:
            raise DataError(f"manifest {path}, line {k}: unit id {uid!r} appears twice")
        seen.add(uid)
        files = [f.strip() for f in (r["files"] or "").split(";") if f.strip()]
        inputs = [c.strip() for c in (r["inputs"] or "").split(",") if c.strip()]
        outputs = [c.strip() for c in (r["outputs"] or "").split(",") if c.strip()]
        if not files or not inputs or not outputs:
            raise DataError(f"manifest {path}, line {k} (unit {uid}): files, inputs and outputs must not be empty")
        files = [str(Path(f) if Path(f).is_absolute() else (path.parent / f).resolve()) for f in files]
        units.append(FleetUnit(uid, tuple(files), tuple(inputs), tuple(outputs),
                               (r.get("time") or "time").strip() or "time"))
    return units


def identify_unit(unit: FleetUnit, options: IdentifyOptions | Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Identify one unit with ``options``; never raises. Returns ``{"row": summary row, "model": model dict or None}``."""
    from .data import load_recordings
    from .identify import identify

    t0 = time.perf_counter()
    row: dict[str, Any] = {"unit": unit.unit, "status": "failed", "order": None, "fit_min_percent": None,
                           "time_constants_s": [], "error": "", "seconds": 0.0}
    try:
        # a logging gap is bridged or splits a test into segments; either is counted as a warning
        rec = load_recordings(unit.files, inputs=unit.inputs, outputs=unit.outputs, time=unit.time)
        said = list(rec.warnings)
        ident = identify(list(rec.segments), options)
        m = ident.model
        g = m.dc_gain()
        row.update(status="ok", order=m.n_states, fit_min_percent=float(np.min(ident.fits)),
                   time_constants_s=[float(v) for v in m.modes().time_constants_s],
                   warnings=len(said) + len(ident.warnings),
                   warning_messages=" | ".join([*said, *ident.warnings]))
        for i, yo in enumerate(m.outputs):
            row[f"dead_time_{yo}_s"] = float(m.output_delay_s[i])
            for j, ui in enumerate(m.inputs):
                row[f"dc_{yo}_{ui}"] = float(g[i, j])
        model = m.to_dict()
    except ErakitError as exc:
        row["error"] = str(exc)
        model = None
    except Exception as exc:  # a bug must not stop the fleet: record it for the report
        row["error"] = f"internal error {type(exc).__name__}: {exc} ({traceback.format_exc(limit=1).strip()})"
        model = None
    row["seconds"] = time.perf_counter() - t0
    return {"row": row, "model": model}


@dataclass(frozen=True, eq=False)
class FleetResult:
    """What a fleet run did."""

    rows: list[dict[str, Any]]
    n_done_now: int
    n_skipped: int
    seconds: float
    summary_csv: Path
    summary_parquet: Path | None
    workers_lost: int = 0

    @property
    def n_ok(self) -> int:
        return sum(r["status"] == "ok" for r in self.rows)

    @property
    def n_failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.rows)

    def describe(self) -> str:
        lines = [f"{len(self.rows)} units: {self.n_ok} identified, {self.n_failed} failed "
                 f"({self.n_done_now} run now, {self.n_skipped} already done) in {self.seconds:.1f} s"
                 + (f"; {self.workers_lost} worker(s) lost during the run (their units were rerun by the others "
                    "or failed with the reason)" if self.workers_lost else "")]
        for r in self.rows:
            if r["status"] != "ok":
                lines.append(f"  {r['unit']}: {r['error']}")
        return "\n".join(lines)


def _progress(done: int, total: int, failed: int, t0: float, stream, *, lost: int = 0) -> None:
    el = time.perf_counter() - t0
    eta = el / done * (total - done) if done else float("nan")
    bar = "#" * int(30 * done / max(total, 1))
    stream.write(f"\rfleet [{bar:<30s}] {done}/{total} units, {failed} failed, {el:.0f} s"
                 + (f", ETA {eta:.0f} s" if done and done < total else "")
                 + (f", {lost} worker(s) lost" if lost > 0 else "") + " ")
    stream.flush()


def _client(scheduler: str | None, workers: int):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ParameterError("the fleet needs Dask distributed: pip install 'erakit[fleet]'") from None
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as exc:
            raise ParameterError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    import logging

    import dask

    # one core per worker; and glibc's own heap trimming, not Dask's default of trimming above
    # 64 KiB, which returns every freed array to the OS and makes the numerical work of each unit
    # page-fault its way through fresh memory (measured 1.6x slower)
    environ = {"OMP_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1, "MKL_NUM_THREADS": 1}
    # the workers' statistical profiler samples every running task's stack: not wanted here. The cluster's
    # logs are silenced up to ERROR: at shutdown a worker may still heartbeat to the closed scheduler and log
    # that as an ERROR with two tracebacks (seen on a 1000-unit run), where a unit's failure and a lost
    # worker are the fleet's own rows and progress line
    # The scheduler's HTTP server takes a free port (":0"): on its default 8787 a second fleet, or any Dask
    # dashboard already open on the machine, made it warn and move (an error where warnings are errors)
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ,
                          "distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def _write_summary(rows: list[dict[str, Any]], out: Path) -> tuple[Path, Path | None]:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    csv_path = out / "summary.csv"
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(cols)
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            v = ";".join(f"{x:.6g}" for x in v) if isinstance(v, list) else ("" if v is None else v)
            cells.append(f"{v:.6g}" if isinstance(v, float) else str(v))
        writer.writerow(cells)
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist([{c: r.get(c) for c in cols} for r in rows])
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    pq_path = out / "summary.parquet"
    write_all({csv_path: buf.getvalue(), pq_path: sink.getvalue().to_pybytes()})  # unique temp names, both or neither
    return csv_path, pq_path


class _FolderLock:
    """One run per output folder: an exclusive lock on ``.erakit-fleet.lock`` (released by the
    system if the run dies, so a crash never leaves the folder locked)."""

    def __init__(self, out: Path) -> None:
        self.path = out / ".erakit-fleet.lock"
        self.fh = None

    def __enter__(self) -> _FolderLock:
        import fcntl

        self.fh = self.path.open("a+")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.seek(0)
            who = self.fh.read().strip() or "another process"
            self.fh.close()
            raise ParameterError(f"another erakit fleet run ({who}) is writing to {self.path.parent}; wait for it "
                                 "to finish (a rerun then resumes) or give another output folder") from None
        self.fh.seek(0)
        self.fh.truncate()
        self.fh.write(f"pid {os.getpid()} on {socket.gethostname()}")
        self.fh.flush()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.fh.close()  # closing releases the lock


def run_fleet(manifest: str | os.PathLike[str], out_dir: str | os.PathLike[str], *, scheduler: str | None = None,
              workers: int = 2, options: IdentifyOptions | Mapping[str, Any] | None = None, progress: bool = True,
              retry_failed: bool = False, stream=None) -> FleetResult:
    """Identify every unit of ``manifest`` on Dask and write models and the summary under ``out_dir``.

    Parameters
    ----------
    manifest : path-like
    out_dir : path-like
        Created if needed. Units with a row in ``out_dir/units`` are skipped (a rerun
        resumes), failed ones too unless ``retry_failed``.
    scheduler : str, optional
        Address of an existing Dask scheduler; default a local cluster of ``workers``
        single-threaded processes.
    options : IdentifyOptions or mapping, optional
        How every unit is identified, as ``erakit identify`` would (a mapping names the
        fields of :class:`~erakit.identify.IdentifyOptions`, e.g. ``{"refine": False}``).
    """
    options = IdentifyOptions.of(options)   # checked before any unit runs
    units = read_manifest(manifest)
    if workers < 1:
        raise ParameterError(f"--workers must be at least 1; got {workers}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ParameterError(f"output {out} exists and is not a folder")
    (out / "models").mkdir(parents=True, exist_ok=True)
    (out / "units").mkdir(exist_ok=True)
    with _FolderLock(out):
        return _run_locked(units, out, scheduler=scheduler, workers=workers, options=options, progress=progress,
                           retry_failed=retry_failed, stream=sys.stderr if stream is None else stream)


def _run_locked(units: list[FleetUnit], out: Path, *, scheduler: str | None, workers: int, options: IdentifyOptions,
                progress: bool, retry_failed: bool, stream) -> FleetResult:
    rows: dict[str, dict[str, Any]] = {}
    todo = []
    for u in units:
        f = out / "units" / f"{u.unit}.json"
        if f.exists():
            try:
                row = json.loads(f.read_text())
            except (OSError, ValueError):
                row = None
            if row is not None and (row.get("status") == "ok" and (out / "models" / f"{u.unit}.json").exists()
                                    or row.get("status") != "ok" and not retry_failed):
                rows[u.unit] = row
                continue
        todo.append(u)
    t0 = time.perf_counter()
    skipped = len(units) - len(todo)
    lost = 0
    if todo:
        from distributed import as_completed

        client, cluster = _client(scheduler, workers)
        try:
            futures = client.map(identify_unit, todo, options=options, pure=False)
            unit_of = {f.key: u for f, u in zip(futures, todo)}
            done = failed = 0
            started = fewest = _n_workers(client)
            for fut in as_completed(futures):
                try:
                    res = fut.result()
                except Exception as exc:  # the unit's worker died (each time Dask retried it): say so
                    uid = unit_of[fut.key].unit
                    res = {"model": None, "row": {"unit": uid, "status": "failed", "order": None,
                                                  "fit_min_percent": None, "time_constants_s": [], "seconds": 0.0,
                                                  "error": f"the worker identifying this unit was lost "
                                                           f"({type(exc).__name__}): out of memory or killed?"}}
                fewest = min(fewest, _n_workers(client))
                row = res["row"]
                if res["model"] is not None:
                    write_atomic(out / "models" / f"{row['unit']}.json", json.dumps(res["model"], indent=1))
                    row["model_file"] = f"models/{row['unit']}.json"
                write_atomic(out / "units" / f"{row['unit']}.json", json.dumps(row))
                rows[row["unit"]] = row
                done += 1
                failed += row["status"] != "ok"
                if progress:
                    _progress(done, len(todo), failed, t0, stream, lost=started - fewest)
            if progress:
                stream.write("\n")
            lost = started - fewest
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    ordered = [rows[u.unit] for u in units]
    csv_path, pq_path = _write_summary(ordered, out)
    return FleetResult(ordered, len(todo), skipped, time.perf_counter() - t0, csv_path, pq_path, lost)


def _n_workers(client: Any) -> int:
    try:
        return len(client.scheduler_info().get("workers", {}))
    except Exception:  # a scheduler that cannot answer counts as unchanged
        return 0
