"""Experiments: measured input/output records, CSV loading, and test recognition.

An :class:`Experiment` holds one uniformly sampled record (time, inputs,
outputs, names). :func:`load_recording` reads what plant loggers write (CSV with
timestamps or seconds, ``;`` and decimal commas, Parquet, a pandas DataFrame; gaps
split it into segments, jitter is resampled), validating everything a real file can
get wrong; :func:`load_csv` reads one record (gaps bridged at most). :func:`analyze_experiment`
recognises what kind of test a record is (a step on one input, a pulse on one
input, or a general record) and measures its operating point: the mean of the
inputs and outputs over the rest period before the first input change.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._numerics import MAD_TO_STD, coarse_resolution, diff_noise_std, measurement_std, robust_std
from ._tables import MAX_VALUE
from ._validation import as_matrix, check_names, write_atomic
from .exceptions import DataError, ExcitationError, ParameterError

__all__ = ["Experiment", "Recording", "Records", "TestInfo", "analyze_experiment", "load_csv", "load_recording",
           "load_recordings", "rest_drift", "rest_moving", "TEST_KINDS"]

#: The kinds of test :func:`analyze_experiment` recognises.
TEST_KINDS = ("step", "impulse", "general")

#: Relative tolerance on the sampling interval for a record to count as uniform.
UNIFORM_RTOL = 1e-4
#: A pulse lasts at most this many samples (or 2 % of the record, if longer).
MAX_PULSE_SAMPLES = 5


@dataclass(frozen=True, eq=False)
class Experiment:
    """One uniformly sampled input/output record.

    Parameters
    ----------
    time : array_like, shape (N,)
        Sample times in seconds, strictly increasing and uniformly spaced.
    u : array_like, shape (N, q)
        Inputs in their own units (absolute values, not deviations).
    y : array_like, shape (N, p)
        Outputs in their own units.
    inputs, outputs : sequence of str, optional
        Signal names.
    source : str
        Where the record came from (a file name), used in messages.
    notes : sequence of str
        How the record was read (resampled, when it starts), shown in summaries.
    missing : array_like of bool, shape (N,), optional
        Samples whose outputs were not measured (a logger's short gap or empty cells, bridged
        by :func:`load_recording`); their ``y`` may be given as anything (NaN included) and is
        replaced by a fill-in, the straight line between the measured samples around, that the
        model's fit, its residuals and its fit percentages leave out. The inputs there must be
        known (logged, or held across the gap). None: every sample measured.

    Examples
    --------
    >>> import numpy as np
    >>> from erakit import Experiment
    >>> t = np.arange(100.0)
    >>> u = (t >= 10).astype(float)
    >>> e = Experiment(t, u, 0.5 * u, inputs=["valve"], outputs=["temp"])
    >>> e.dt, e.n_samples
    (1.0, 100)

    Samples whose outputs were lost (the valve known throughout) are marked, not invented:

    >>> y = 0.5 * u
    >>> y[40:45] = np.nan
    >>> holed = Experiment(t, u, y, missing=np.isnan(y))      # y of one output: one flag per sample
    >>> int(holed.missing.sum()), float(holed.y[42, 0])     # the fill-in, left out of every fit
    (5, 0.5)
    """

    time: NDArray[np.float64]
    u: NDArray[np.float64]
    y: NDArray[np.float64]
    inputs: tuple[str, ...] = field(default=())
    outputs: tuple[str, ...] = field(default=())
    source: str = "data"
    notes: tuple[str, ...] = ()
    missing: NDArray[np.bool_] | None = None

    def __init__(self, time: ArrayLike, u: ArrayLike, y: ArrayLike, *,
                 inputs: Sequence[str] | None = None, outputs: Sequence[str] | None = None,
                 source: str = "data", notes: Sequence[str] = (), missing: ArrayLike | None = None) -> None:
        given = (time, u, y)
        t = np.ravel(np.asarray(time, dtype=float))
        u = as_matrix(u, f"{source}: inputs", shape=(t.size, None))
        try:
            ys = np.asarray(y, dtype=float)
        except (TypeError, ValueError):
            ys = None                       # as_matrix below names the problem
        rows = ys is not None and ys.ndim in (1, 2) and ys.shape[0] == t.size
        if missing is not None:
            m = np.asarray(missing)
            if m.shape != t.shape or m.dtype != bool:
                raise DataError(f"{source}: missing must be one bool per sample ({t.size}); got "
                                f"{m.dtype} of shape {m.shape}")
            if m.sum() > t.size - 2:
                raise DataError(f"{source}: at most {t.size - 2} of its {t.size} samples may be missing; got "
                                f"{int(m.sum())}")
            missing = m.copy() if m.any() else None
            if missing is not None and rows:
                # outputs not measured may be given as anything, NaN included: the fill-in replaces them, so
                # nothing downstream (the Markov parameters' start, noise estimates) depends on them
                y = _fill_missing(t, ys.reshape(t.size, -1), missing)
        elif rows and np.isnan(ys).any():
            k = np.flatnonzero(np.isnan(ys.reshape(t.size, -1)).any(axis=1))
            raise DataError(f"{source}: the outputs are NaN at {k.size} sample(s) (first at sample {k[0]}): pass "
                            "missing=np.isnan(y).any(axis=1) to leave those samples out of the fit (their inputs "
                            "known), or repair them")
        y = as_matrix(y, f"{source}: outputs", shape=(t.size, None))
        if not np.all(np.isfinite(t)):
            raise DataError(f"{source}: the time column contains NaN or infinite values")
        for what, a in (("inputs", u), ("outputs", y)):
            if a.size and np.max(np.abs(a)) > MAX_VALUE:
                k = int(np.argmax(np.max(np.abs(a), axis=1)))
                raise DataError(f"{source}: the {what} hold {a[k][np.argmax(np.abs(a[k]))]:.6g} at sample {k}, beyond "
                                f"what a sensor reads (|x| > {MAX_VALUE:g}); fix or remove that sample")
        if t.size < 2:
            raise DataError(f"{source}: the record has {t.size} sample(s); at least 2 are needed "
                            "to know the sample time (and many more to identify a model)")
        dts = np.diff(t)
        if np.any(dts <= 0):
            k = int(np.argmax(dts <= 0))
            raise DataError(f"{source}: time is not strictly increasing (t={t[k]:g} s is followed by "
                            f"t={t[k + 1]:g} s at row {k + 2}); sort the record or remove repeated rows")
        dt = float(np.median(dts))
        if np.max(np.abs(dts - dt)) > UNIFORM_RTOL * dt:
            k = int(np.argmax(np.abs(dts - dt)))
            raise DataError(f"{source}: time is not uniformly sampled (step {dts[k]:g} s at row {k + 2} "
                            f"against a typical {dt:g} s); resample the record to a fixed sample time")
        # the record's own arrays, frozen below: np.asarray hands back the caller's own (or a view of a
        # DataFrame's), which stay theirs to write
        t, u, y = (a if a.flags.owndata and not any(a is g for g in given) else a.copy() for a in (t, u, y))
        object.__setattr__(self, "time", t)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "inputs", check_names(inputs, u.shape[1], "u"))
        object.__setattr__(self, "outputs", check_names(outputs, y.shape[1], "y"))
        object.__setattr__(self, "source", str(source))
        object.__setattr__(self, "notes", tuple(str(n) for n in notes))
        object.__setattr__(self, "missing", missing)
        for a in (t, u, y) + ((missing,) if missing is not None else ()):
            a.setflags(write=False)

    @property
    def measured(self) -> NDArray[np.bool_]:
        """Which samples' outputs were measured (all but :attr:`missing`), shape (N,)."""
        return np.ones(self.n_samples, bool) if self.missing is None else ~self.missing

    @property
    def y_measured(self) -> NDArray[np.float64]:
        """The outputs with NaN where they were not measured (plots then show the gap as one)."""
        if self.missing is None:
            return self.y
        return np.where(self.missing[:, None], np.nan, self.y)

    @property
    def dt(self) -> float:
        """Sample time in seconds (the mean spacing, rounded to 12 significant digits)."""
        return float(f"{(self.time[-1] - self.time[0]) / (self.time.size - 1):.12g}")

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return self.time.size

    @classmethod
    def from_dataframe(cls, frame: Any, *, inputs: Sequence[str], outputs: Sequence[str],
                       time: str | None = None) -> Experiment:
        """The record held in a pandas DataFrame (pandas itself stays optional for erakit).

        Parameters
        ----------
        frame : pandas.DataFrame
            Numeric input and output columns; the time in a DatetimeIndex (or an index of
            seconds) with ``time=None``, else in column ``time`` (timestamps or seconds).
        inputs, outputs : sequence of str
            Column names.
        time : str, optional
            The time column (default: the index).

        Raises
        ------
        DataError
            As :func:`load_recording`; also for a frame with gaps (NaN rows, missing
            timestamps): :func:`load_recording` returns its segments.

        Examples
        --------
        >>> import numpy as np, pandas as pd
        >>> from erakit import Experiment
        >>> idx = pd.date_range("2026-03-01 12:00", periods=100, freq="5s", tz="Europe/Berlin")
        >>> df = pd.DataFrame({"valve": np.r_[np.zeros(20), np.ones(80)], "temp": np.zeros(100)}, index=idx)
        >>> e = Experiment.from_dataframe(df, inputs=["valve"], outputs=["temp"])
        >>> e.dt, e.notes
        (5.0, ('starts 2026-03-01 11:00:00 UTC',))
        """
        rec = load_recording(frame, inputs=inputs, outputs=outputs, time=time)
        if not rec.whole:
            said = [w for w in rec.warnings if w not in rec.left_out]
            raise DataError(f"{said[0]}; this needs one record without gaps it is split at: "
                            "erakit.load_recording(frame, ...) returns its segments")
        return rec.segments[0]

    def part(self, start: int, stop: int | None = None) -> Experiment:
        """Samples ``start .. stop-1`` as a record of their own (e.g. an identification / validation split)."""
        stop = self.n_samples if stop is None else stop
        return Experiment(self.time[start:stop], self.u[start:stop], self.y[start:stop], inputs=self.inputs,
                          outputs=self.outputs, source=f"{self.source}[{start}:{stop}]", notes=self.notes,
                          missing=None if self.missing is None else self.missing[start:stop])

    def split(self, fraction: float) -> tuple[Experiment, Experiment]:
        """The first ``floor(fraction N)`` samples and the rest (the convention of a validation split)."""
        if not 0 < fraction < 1:
            raise ParameterError(f"the split must be a fraction between 0 and 1; got {fraction!r}")
        k = int(np.floor(fraction * self.n_samples))
        if k < 2 or self.n_samples - k < 2:
            raise DataError(f"{self.source}: a split at {fraction:g} of {self.n_samples} samples leaves a part "
                            "of fewer than 2 samples; use a longer record or another fraction")
        return self.part(0, k), self.part(k)

    def csv_text(self, *, time_column: str = "time") -> str:
        """The record as CSV text (header row, time column first, 12 significant digits)."""
        header = [time_column, *self.inputs, *self.outputs]
        rows = np.column_stack([self.time, self.u, self.y])
        q = 1 + self.u.shape[1]
        # outputs not measured stay empty cells (load_recording bridges them again)
        lines = [",".join(header)] + [",".join(f"{v:.12g}" if k < q or ok else "" for k, v in enumerate(r))
                                      for r, ok in zip(rows, self.measured)]
        return "\n".join(lines) + "\n"

    def to_csv(self, path: str | os.PathLike[str], *, time_column: str = "time") -> Path:
        """Write the record as CSV (header row, time column first), atomically."""
        return write_atomic(path, self.csv_text(time_column=time_column))


def _fill_missing(t: NDArray[np.float64], y: NDArray[np.float64], missing: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``y`` (N, p) with its samples ``missing`` replaced by the straight line between the measured
    samples around (the nearest measured value before the first or after the last), a copy."""
    y = np.array(y, dtype=float)
    ok = ~missing
    if ok.sum() >= 1:
        for a in range(y.shape[1]):
            y[missing, a] = np.interp(t[missing], t[ok], y[ok, a])
    return y


#: Largest sampling interval, in typical intervals, that is still the same sampling: a longer one is a gap.
GAP_FACTOR = 1.5
#: Largest deviation of a sampling interval from the typical one that is resampled (a fraction).
MAX_JITTER = 0.05
#: Shortest segment between gaps that is kept (samples): a shorter one carries its own initial
#: state and offsets and hardly anything else.
MIN_SEGMENT = 20


@dataclass(frozen=True, eq=False)
class Recording:
    """What one file (or frame) held: its segments between the gaps it was split at, each an
    :class:`Experiment`.

    Attributes
    ----------
    segments : tuple of Experiment
        The usable parts between gaps, in time order (one for a record without gaps, or whose gaps
        were all bridged).
    warnings : tuple of str
        The gaps (bridged or split at), and the segments dropped (too short, or no input moving in them).
    source : str
        The file name (or ``"DataFrame"``).
    left_out : tuple of str
        Those of the ``warnings`` that leave the record whole: a gap bridged, a glitch left out (a
        spike, a sensor's dropout, a last row cut off), a row written twice dropped.
    """

    segments: tuple[Experiment, ...]
    warnings: tuple[str, ...]
    source: str
    left_out: tuple[str, ...] = ()

    @property
    def whole(self) -> bool:
        """One segment, and nothing split off, dropped or left unused (outputs left out at most)."""
        return len(self.segments) == 1 and set(self.warnings) <= set(self.left_out)


def load_recording(source: str | os.PathLike[str] | Any, *, inputs: Sequence[str], outputs: Sequence[str],
                   time: str | None = "time", delimiter: str | None = None,
                   decimal: str | None = None) -> Recording:
    """Load a record as plant loggers write it: CSV, Parquet or a pandas DataFrame.

    The time is seconds or ISO 8601 timestamps (``2026-03-01 12:00:05``, with or without
    a zone such as ``+01:00`` or ``Z``), or ``01.03.2026 12:00:05`` or ``2026/03/01 12:00:05``
    (forms that cannot mix up day and month); the sample time is the typical interval. Rows
    with an empty or NaN cell among the named columns, and intervals longer than
    ``GAP_FACTOR`` typical ones (missing rows), are gaps. A gap whose inputs are known through
    it is bridged: the inputs logged in its rows, or held where an input reads the same on both
    sides and never held a level for less than the gap anywhere in the record (a step test's
    held input; not a random binary input that switches faster); the gap is then no longer than
    ``BRIDGE_SHARE`` of the record, which stays one record with the outputs there
    :attr:`~Experiment.missing` (left out of the fit, the state carried through on the inputs).
    Any other gap splits the record into segments, identified as separate experiments of the
    same plant (each with its own offsets and initial state). Sampling jitter up to ``MAX_JITTER`` is resampled onto a
    uniform grid, the inputs taken from the nearest sample (commands, piecewise constant as
    the discrete model takes them: a step stays a step where it was logged) and the outputs
    interpolated linearly (each segment's ``notes`` say so); more is refused.

    Parameters
    ----------
    source : path-like or pandas.DataFrame
        A CSV file with a header row (delimiter ``,``, ``;`` or tab and the decimal sign
        detected from the header and the first rows), a Parquet file (by its content), or
        a DataFrame.
    inputs, outputs : sequence of str
        Column names of the inputs and outputs (``outputs`` may be empty).
    time : str or None
        The time column; for a DataFrame None takes the index (a DatetimeIndex or seconds), as
        does the default ``"time"`` where the frame has no such column.
    delimiter, decimal : str, optional
        Override the detected delimiter (one character) and decimal sign (``.`` or ``,``).

    Returns
    -------
    Recording

    Raises
    ------
    DataError
        A file that is not a regular readable file, an unknown or repeated column (with the
        closest names offered), a row with another number of fields, a non-numeric or
        infinite cell (row and column named), time not increasing, jitter beyond
        ``MAX_JITTER`` (the worst interval named), or no segment long enough.

    Examples
    --------
    >>> import numpy as np, pandas as pd
    >>> from erakit import load_recording
    >>> t = pd.date_range("2026-03-01 12:00", periods=200, freq="2s")
    >>> u = (np.arange(200) >= 50).astype(float)
    >>> df = pd.DataFrame({"valve": u, "temp": 0.5 * u}, index=t)
    >>> df.iloc[120:130] = np.nan  # the logger lost 20 s while the valve was held
    >>> rec = load_recording(df, inputs=["valve"], outputs=["temp"], time=None)
    >>> [e.n_samples for e in rec.segments], rec.segments[0].dt, int(rec.segments[0].missing.sum())
    ([200], 2.0, 10)
    >>> print(rec.warnings[0])  # doctest: +ELLIPSIS
    DataFrame: a gap after row 119 (2026-03-01 12:03:58) until row 130 (2026-03-01 12:04:20) (20 s without a complete row) bridged: ...
    """
    from ._tables import from_frame, is_parquet, read_csv, read_parquet

    inputs, outputs = list(inputs), list(outputs)
    if not inputs:
        raise DataError("name at least one input column")
    names = inputs + outputs + ([time] if time is not None else [])
    dup = sorted({c for c in names if names.count(c) > 1})
    if dup:
        raise DataError(f"column(s) {dup} named more than once among time, inputs and outputs")
    if hasattr(source, "columns") and hasattr(source, "index"):
        if time == "time" and "time" not in [str(c) for c in source.columns]:
            # the default name, and no such column: a frame's time is its index, unless that only counts rows
            if type(source.index).__name__ == "RangeIndex":
                raise DataError("DataFrame: no column named 'time', and its index counts rows (0, 1, 2, ...), "
                                "which says nothing of the sample time: give the frame a DatetimeIndex, name "
                                "its time column (time=...), or pass time=None to take the row numbers as seconds")
            time = None
        table = from_frame(source, inputs + outputs, time)
    else:
        if time is None:
            raise DataError("name the time column of a file (time=...)")
        path = Path(source)
        table = (read_parquet(path, inputs + outputs, time) if is_parquet(path)
                 else read_csv(path, inputs + outputs, time, delimiter=delimiter, decimal=decimal))
    return _segments(table, inputs, outputs)


def load_recordings(sources: Sequence[str | os.PathLike[str] | Any], *, inputs: Sequence[str],
                    outputs: Sequence[str], time: str | None = "time", delimiter: str | None = None,
                    decimal: str | None = None) -> Recording:
    """Several files (or frames) read by :func:`load_recording` as one: every segment and every
    warning, in the order given (the experiments of one identification)."""
    recs = [load_recording(s, inputs=inputs, outputs=outputs, time=time, delimiter=delimiter, decimal=decimal)
            for s in sources]
    return Recording(tuple(e for r in recs for e in r.segments), tuple(w for r in recs for w in r.warnings),
                     ", ".join(r.source for r in recs), tuple(w for r in recs for w in r.left_out))


def _segments(table: Any, inputs: list[str], outputs: list[str]) -> Recording:
    """Split a table at its gaps, bridge the short ones its inputs are known through, resample jitter,
    and build one Experiment per segment."""
    t, src, q = table.seconds, table.source, len(inputs)
    if t.size < 2:
        raise DataError(f"{src}: the record has {t.size} sample(s); at least 2 are needed to know the sample "
                        "time (and many more to identify a model)")
    d = np.diff(t)
    warnings: list[str] = []
    left_out: list[str] = []       # the warnings that leave the record whole
    again = np.flatnonzero(d == 0) + 1
    if again.size:
        # a row written twice (an export's overlap, a logger's retry): the same time and the same values as
        # the row before say nothing new; the same time with other values is refused below (which is right?)
        v = table.values
        same = (v[again] == v[again - 1]) | (np.isnan(v[again]) & np.isnan(v[again - 1]))
        if same.all():
            left_out.append(f"{src}: {again.size} row(s) repeat the row before them (the same time and values, "
                            f"first {table.when(int(again[0]))}): dropped")
            warnings.append(left_out[-1])
            table = table.without(again)
            t = table.seconds
            d = np.diff(t)
    if t.size < 2:
        raise DataError(f"{src}: the record has {t.size} distinct sample(s); at least 2 are needed to know the "
                        "sample time (and many more to identify a model)")
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0))
        # local timestamps through the end of daylight saving time repeat an hour
        dst = table.stamps is not None and not table.zone and abs(d[k] + 3600 - float(np.median(d))) < 60
        raise DataError(f"{src}: time is not strictly increasing ({table.when(k)} is followed by "
                        f"{table.when(k + 1)}); " + ("the clock went back an hour (daylight saving time ended?): "
                                                     "export the log in UTC or with its zone (+01:00)" if dst else
                                                     "sort the record or remove repeated rows"))
    present = np.all(np.isfinite(table.values), axis=1)
    kept = np.flatnonzero(present)
    if kept.size < 2:
        raise DataError(f"{src}: {'no row has' if kept.size == 0 else 'only one row has'} every named column "
                        f"filled ({t.size} rows); fill in the empty cells")
    dt = float(np.median(d))
    # a missing row (a long interval) or a run of empty cells: either ends a segment
    breaks = np.flatnonzero((np.diff(t[kept]) > GAP_FACTOR * dt) | (np.diff(kept) > 1))
    bounds = np.split(kept, breaks + 1)
    resample, worst = 0.0, (0.0, 0)
    for seg in bounds:
        if seg.size >= 2:
            dev = np.abs(np.diff(t[seg]) / dt - 1.0)
            k = int(np.argmax(dev))
            if dev[k] > worst[0]:
                worst = (float(dev[k]), int(seg[k]))
    if worst[0] > MAX_JITTER:
        k = worst[1]
        raise DataError(f"{src}: the sampling interval varies by up to {100 * worst[0]:.0f} % ({t[k + 1] - t[k]:.6g} s "
                        f"from {table.when(k)} against a typical {dt:.6g} s); erakit resamples jitter up to "
                        f"{100 * MAX_JITTER:.0f} %: fix the logger's clock or resample the record to a fixed "
                        "sample time first")
    if worst[0] > UNIFORM_RTOL:
        resample = worst[0]
        # the logger's period (3 digits: records resampled apart share it); any grid is exact in time. The
        # mean interval over the segments, not the median: jitter moves each instant, not the clock, so
        # the mean is off by jitter / N where the median is off by jitter / sqrt(N), enough to round a 1 s
        # logger's 0.9995 s down to 0.999 s in one file of a test and up to 1 s in the next
        span = sum(float(t[seg[-1]] - t[seg[0]]) for seg in bounds)
        dt = float(f"{span / sum(seg.size - 1 for seg in bounds):.3g}")     # a segment has no gap inside
    for lo, hi, where in ((0, kept[0], "before the first"), (kept[-1] + 1, t.size, "after the last")):
        if hi > lo:
            warnings.append(f"{src}: {hi - lo} row(s) from {table.when(lo)} with empty cells {where} complete row, "
                            "not used")
    # the gaps: bridged where every input is known through them (the record stays one, the outputs there
    # left out of the fit), else the record is split there
    pieces, holds = [[(bounds[0], None)]], _held_inputs(table.values[kept, :q])
    for a, b in zip(bounds[:-1], bounds[1:]):
        i, j = int(a[-1]), int(b[0])
        # local timestamps through the start of daylight saving time skip an hour the logger did not miss:
        # not bridged (an hour the plant never saw), split and said
        dst = table.stamps is not None and not table.zone and abs(t[j] - t[i] - dt - 3600) < max(dt, 60)
        # the gap's grid must meet the row after it (within the jitter resampled, or exactly)
        fill = None if dst else _bridge(table, i, j, dt, q, holds, MAX_JITTER if resample else UNIFORM_RTOL)
        if fill is not None:
            n_out = int(fill[2].sum())
            left_out.append(f"{src}: a gap after {table.when(i)} until {table.when(j)} ({t[j] - t[i] - dt:.6g} s "
                            f"without a complete row) bridged: the inputs are known through it ("
                            f"{'logged' if fill[3] else 'held at their level on both sides'})"
                            + (f", the outputs of its {n_out} sample(s) left out of the fit" if n_out else
                               ", and so are the outputs"))
            warnings.append(left_out[-1])
            pieces[-1].append((b, fill))
            continue
        warnings.append(f"{src}: a gap after {table.when(i)} until {table.when(j)} ({t[j] - t[i] - dt:.6g} s "
                        "without a complete row): the record is identified as separate segments, each with its "
                        "own offsets and initial state" + ("; an hour exactly: daylight saving time began? A log "
                                                           "exported in UTC (or with its zone) shows no gap there"
                                                           if dst else ""))
        pieces.append([(b, None)])
    segments = []
    for piece in pieces:
        first, last = int(piece[0][0][0]), int(piece[-1][0][-1])
        # the samples it measured (a bridged gap's are none)
        n_rows = sum(seg.size + (int((~fill[2]).sum()) if fill is not None else 0) for seg, fill in piece)
        label = f"{src} rows {table.row(first)}-{table.row(last)}" if len(pieces) > 1 else src
        if n_rows < MIN_SEGMENT and len(pieces) > 1:
            warnings.append(f"{label}: a segment of {n_rows} measured sample(s) between gaps, dropped (fewer than "
                            f"{MIN_SEGMENT}: it could only fit its own initial state)")
            continue
        parts_t, parts_v, parts_m = [], [], []
        for seg, fill in piece:
            if fill is not None:
                parts_t.append(fill[0])
                parts_v.append(fill[1])
                parts_m.append(fill[2])
            whole = slice(seg[0], seg[-1] + 1)  # whole rows between gaps
            parts_t.append(t[whole])
            parts_v.append(table.values[whole])
            parts_m.append(np.zeros(seg[-1] + 1 - seg[0], bool))
        ts, vals, miss = (x[0] if len(x) == 1 else np.concatenate(x) for x in (parts_t, parts_v, parts_m))
        notes: tuple[str, ...] = ()
        if resample:
            grid = ts[0] + dt * np.arange(int(np.floor((ts[-1] - ts[0]) / dt + 1e-9)) + 1)
            # inputs are commands, piecewise constant as the discrete model takes them: each grid point takes
            # the nearest logged sample (with jitter under half a sample, the same sample), so a step stays a
            # step where it was logged; outputs are measurements, interpolated to the grid's instants (and
            # not measured where either sample they come from was not)
            after = np.clip(np.searchsorted(ts, grid), 1, ts.size - 1)
            nearest = np.where(grid - ts[after - 1] <= ts[after] - grid, after - 1, after)
            vals = np.column_stack([vals[nearest, :q], *(np.interp(grid, ts, v) for v in vals[:, q:].T)])
            miss = miss[after - 1] | miss[after]
            ts = grid
            notes = (f"resampled onto a uniform {dt:g} s grid (sampling intervals varied by up to "
                     f"{100 * resample:.1f} %): inputs from the nearest sample, outputs interpolated linearly",)
        if table.stamps is not None:
            notes += (f"starts {str(table.stamps[first].astype('datetime64[s]')).replace('T', ' ')}{table.zone}"
                      + (f" (its time read as {table.read_as})" if table.read_as else ""),)
        if miss.any():      # what a record of these samples holds there (the gaps' outputs are NaN so far)
            vals = np.concatenate([vals[:, :q], _fill_missing(ts, vals[:, q:], miss)], axis=1)
        # a logger's glitches (a spike, a dropout, a last row cut off) are no measurement: left out, said
        lost = np.zeros(ts.size, bool)
        for i, bad, cut in _glitches(vals[:, :q], vals[:, q:]) if outputs else []:
            lost[bad] = True
            lost[-1] |= cut
            where = _runs(bad) + ([(ts.size - 1, ts.size)] if cut else [])
            at = [f"t = {ts[a] - t[0]:g} s ({vals[a, q + i]:.6g})" if b == a + 1 else
                  f"t = {ts[a] - t[0]:g}-{ts[b - 1] - t[0]:g} s ({vals[a, q + i]:.6g}, ..)" for a, b in where]
            left_out.append(f"{label}: output {outputs[i]!r} has {len(at)} glitch(es) far out of its neighbours (more "
                           f"than {SPIKE_FACTOR:g} x its noise: a spike, a sensor's dropout or a last row cut off) at "
                           f"{', '.join(at[:3])}{f' and {len(at) - 3} more' if len(at) > 3 else ''}: those samples are "
                           "left out of the fit")
            warnings.append(left_out[-1])
        # a live reading that repeats its value (a logger holding its last one): the repeats are no measurement
        for i in range(len(outputs)):
            for a, r in _frozen_runs(vals[:, q + i], ~(miss | lost)):
                if _leaves_out(a, r, ts.size):
                    lost[a + 1: a + r + 1] = True
                    left_out.append(f"{label}: output {outputs[i]!r} repeats {vals[a, q + i]:.6g} for {r} sample(s) "
                                    f"from t = {ts[a + 1] - t[0]:g} s while it is noisy elsewhere (a logger holding "
                                    "its last value): those samples are left out of the fit")
                    warnings.append(left_out[-1])
        if miss.any() or lost.any():
            gaps = len([f for _, f in piece if f is not None and f[2].any()])
            why = [f"{gaps} gap(s) bridged"] * bool(gaps) \
                + [f"{int(lost.sum())} in glitches or repeats"] * bool(lost.any())
            notes += ((f"the outputs of {int((miss | lost).sum())} sample(s) not measured ({', '.join(why)}), left "
                       "out of the fit"),)
        exp = Experiment(ts, vals[:, :q], vals[:, q:], inputs=inputs, outputs=outputs, source=label, notes=notes,
                         missing=(miss | lost) if outputs else None)
        if len(pieces) > 1 and outputs:
            try:
                analyze_experiment(exp)
            except ExcitationError:
                warnings.append(f"{label}: no input moves between these gaps, segment dropped (with its own "
                                "offsets and initial state it says nothing about the inputs' effect)")
                continue
        segments.append(exp)
    if not segments:
        longest = max(b.size for b in bounds)
        raise DataError(f"{src}: no usable segment between its gaps (the longest has {longest} sample(s), "
                        f"{MIN_SEGMENT} are needed, with an input moving); fill in the gaps or record again")
    return Recording(tuple(segments), tuple(warnings), src, tuple(left_out))


#: A gap is bridged (the record kept whole, the outputs there left out of the fit) where its inputs are known
#: through it and it is at most this share of the record's rows; longer, the record is split there.
BRIDGE_SHARE = 0.2


def _held_inputs(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per input, the most samples a gap may last for the input to count as held through it when it reads
    the same on both sides: its shortest hold between two changes in the complete rows (unbounded where
    it changes at most once, as on a step test; 1 where it is noisy or moves at every sample)."""
    out = np.full(u.shape[1], np.inf)
    for c in range(u.shape[1]):
        change = np.flatnonzero(np.diff(u[:, c]) != 0)
        if change.size >= 2:
            out[c] = float(np.min(np.diff(change)))
    return out


def _bridge(table: Any, i: int, j: int, dt: float, q: int, holds: NDArray[np.float64], tol: float):
    """The fill-in of the gap between complete rows ``i`` and ``j``, or None where it is not bridged:
    ``(times, values, missing, logged)`` for the grid samples between them, the inputs from rows logged
    there (within half a sample) or held (the same on both sides, for no longer than the input's shortest
    hold), the outputs measured where such a row has them all, else NaN (and missing: the record fills
    them in, :func:`_fill_missing`); ``logged``: no input had to be taken as held. Not bridged either where the gap
    is no whole number of samples (within ``tol`` of a sample time): the grid would not meet the row
    after it."""
    t, v = table.seconds, table.values
    steps = (t[j] - t[i]) / dt
    m = int(np.rint(steps)) - 1
    if m < 1 or m > BRIDGE_SHARE * t.size or abs(steps - (m + 1)) > tol:
        return None
    times = t[i] + dt * np.arange(1, m + 1)
    rows = np.full(m, -1)
    if j > i + 1:       # the incomplete rows inside the gap, on the grid point nearest to each
        between = np.arange(i + 1, j)
        at = np.rint((t[between] - t[i]) / dt).astype(int) - 1
        ok = (at >= 0) & (at < m) & (np.abs(t[between] - times[np.clip(at, 0, m - 1)]) <= dt / 2)
        rows[at[ok]] = between[ok]
    vals = np.empty((m, v.shape[1]))
    logged = True
    for c in range(q):
        col = np.where(rows >= 0, v[np.maximum(rows, 0), c], np.nan)
        unknown = ~np.isfinite(col)
        if unknown.any():
            if v[i, c] != v[j, c] or m > holds[c]:
                return None
            col[unknown] = v[i, c]
            logged = False
        vals[:, c] = col
    measured = (rows >= 0) & np.all(np.isfinite(v[np.maximum(rows, 0), q:]), axis=1)
    vals[:, q:] = np.nan
    vals[measured, q:] = v[rows[measured], q:]
    return times, vals, ~measured, logged


def load_csv(path: str | os.PathLike[str], *, inputs: Sequence[str], outputs: Sequence[str],
             time: str = "time", delimiter: str | None = None, decimal: str | None = None) -> Experiment:
    """Load one gap-free experiment from a CSV (or Parquet) file with a header row.

    As :func:`load_recording` (timestamps, detected delimiter and decimal sign, jitter
    resampled), for a record without gaps.

    Parameters
    ----------
    path : path-like
        The file. Columns are named by the header; other columns are ignored.
    inputs, outputs : sequence of str
        Column names of the inputs and outputs, in the order the model will use
        (``outputs`` may be empty, e.g. to simulate a model on recorded inputs).
    time : str
        Name of the time column (seconds or timestamps, see :func:`load_recording`).
    delimiter, decimal : str, optional
        Override the detected delimiter and decimal sign.

    Raises
    ------
    DataError
        As :func:`load_recording`; also for a record with gaps (with the fix).
    """
    rec = load_recording(path, inputs=inputs, outputs=outputs, time=time, delimiter=delimiter, decimal=decimal)
    if not rec.whole:
        said = [w for w in rec.warnings if w not in rec.left_out]
        raise DataError(f"{said[0]}; this needs one record without gaps it is split at: split the file at the gap "
                        "(in Python, erakit.load_recording returns the segments)")
    return rec.segments[0]


@dataclass(frozen=True, eq=False)
class TestInfo:
    """What kind of test a record is and where it rests.

    Attributes
    ----------
    kind : str
        ``"step"``, ``"impulse"`` or ``"general"``.
    moving_inputs : tuple of int
        Indices of the inputs that change during the record.
    start : int
        Sample of the first input change (the end of the rest period).
    u0, y0 : ndarray
        Operating point: means of inputs and outputs over samples ``0 .. start-1``
        (for an impulse test, pooled with the record's last fifth, where the
        response has died out).
    amplitude : ndarray, shape (q,)
        Step size (step test) or pulse area in input-units x samples (impulse
        test) for each input; zero for inputs that do not move.
    at_first_sample : bool
        A step already applied at the record's first sample (no rest period was recorded).
    at_rest : bool
        The record starts at rest (always for step and impulse tests; for a general record,
        where its inputs hold and its outputs are steady first). A general record that does not
        may start anywhere: its operating point (here the means, a starting value) and its initial
        state are estimated.
    span : int
        Samples the pulse of an impulse test takes (0 for the other kinds).
    """

    __test__ = False  # not a pytest test class, despite the name

    kind: str
    moving_inputs: tuple[int, ...]
    start: int
    u0: NDArray[np.float64]
    y0: NDArray[np.float64]
    amplitude: NDArray[np.float64]
    at_first_sample: bool = False
    at_rest: bool = True
    span: int = 0

    def applied_inputs(self, exp: Experiment) -> NDArray[np.float64]:
        """The inputs the test applied to the plant: for a step or pulse test, the rest level ``u0``
        but for the move it read (the level after the step; the pulse's samples as logged), since the
        variations of a held input are sensor noise the outputs do not answer (:func:`analyze_experiment`;
        fitted as inputs, they drive the model with noise); for a general record, the inputs as logged.
        The logged inputs themselves where they differ from those by rounding only."""
        if self.kind == "general":
            return exp.u
        u = np.tile(self.u0, (exp.n_samples, 1))
        j = self.moving_inputs[0]
        if self.kind == "step":
            u[self.start:, j] += self.amplitude[j]
        else:
            u[self.start: self.start + self.span, j] = exp.u[self.start: self.start + self.span, j]
        off = np.abs(u - exp.u).max(initial=0.0)
        return exp.u if off <= 1e-9 * max(1.0, float(np.abs(exp.u).max(initial=0.0))) else u

    def describe(self, exp: Experiment, *, notes: bool = False) -> str:
        """One sentence, e.g. ``"step of +2 on valve at t = 50 s"``; with ``notes``, how the record
        was read follows (``exp.notes``: resampled, when it starts)."""
        text = self._sentence(exp)
        return text + "".join(f"; {n}" for n in exp.notes) if notes else text

    def _sentence(self, exp: Experiment) -> str:
        if self.kind == "general":
            names = ", ".join(exp.inputs[j] for j in self.moving_inputs)
            return f"general record, inputs moving: {names}"
        j = self.moving_inputs[0]
        t = exp.time[self.start]
        what = "step of" if self.kind == "step" else "pulse of area"
        text = f"{what} {self.amplitude[j]:+.4g} on {exp.inputs[j]} at t = {t:.6g} s"
        if self.at_first_sample:
            text += (f" (at the first sample: the level before it taken as 0 for {exp.inputs[j]} and as the first "
                     "sample for the outputs)")
        applied = self.applied_inputs(exp)
        if applied is not exp.u:
            noise = ", ".join(f"{exp.inputs[k]} {float(robust_std(exp.u[:, k] - applied[:, k])):.3g}"
                              for k in range(exp.u.shape[1]) if np.any(exp.u[:, k] != applied[:, k]))
            text += (f" (the inputs' variations about it, std {noise}: sensor noise the outputs do not answer, "
                     "so the fit takes the test's levels as its inputs)")
        return text


def _input_tolerance(x: NDArray[np.float64]) -> float:
    """Smallest change of an input that counts as a move (robust to sensor noise)."""
    scale = max(1.0, float(np.max(np.abs(x))))
    if np.unique(x).size <= max(10, x.size // 20):
        return 1e-9 * scale  # a commanded signal on a few levels: every change is a move
    noise = float(diff_noise_std(x)) if x.size > 1 else 0.0
    return max(1e-9 * scale, 5.0 * noise)


#: A sample, or a run of samples, is a glitch where it stands out of its six neighbours (three on each
#: side) by this many sample-to-sample noise levels while they agree with each other (a logger's glitch, a
#: bit error, a sensor's dropout to 0 or to a sentinel value, a cut-off last row).
SPIKE_FACTOR = 30.0

#: The most big jumps a run of glitches may hold inside (garbage read in a burst); the longest run is
#: ``BRIDGE_SHARE`` of the record, as the longest gap bridged.
BURST_JUMPS = 4


def _glitches(u: NDArray[np.float64], ys: NDArray[np.float64]) -> list[tuple[int, NDArray[np.int64], bool]]:
    """Per output of a record's outputs ``ys`` (N, p) with a glitch: its index, the samples that are
    glitches (a spike or a run of them, entered and left by a jump, every sample ``SPIKE_FACTOR`` noise
    levels out of the three neighbours on each side, which agree, and none next to a change of the inputs
    ``u``) and whether its last sample is cut off (far out of the three before it)."""
    N = ys.shape[0]
    out: list[tuple[int, NDArray[np.int64], bool]] = []
    if N < 8:
        return out
    # an input moves from the sample before: any change of a commanded one, beyond its noise for one read back
    # by a sensor (whose noise changes it at every sample: every sample was next to a move, and no glitch
    # was ever found in such a record)
    tol = np.array([_input_tolerance(u[:, j]) for j in range(u.shape[1])])
    change = np.r_[False, np.any(np.abs(np.diff(u, axis=0)) > tol, axis=1)]
    # within two samples of an input change an output may jump by itself (a pulse through D): no spike there
    near_move = np.convolve(change, np.ones(5), mode="same") > 0
    for i in range(ys.shape[1]):
        y = ys[:, i]
        if np.ptp(y) == 0:
            continue
        d = np.diff(y)
        d = d[d != 0] if np.count_nonzero(d) >= 8 else d  # the noise where the sensor is live (not clipped, held)
        level = MAD_TO_STD * float(np.median(np.abs(d - np.median(d))))
        # a quantized reading whose noise is below its resolution changes by single steps (a slow rise: no
        # spread at all): a spike stands that many steps out
        limit = SPIKE_FACTOR * max(level, float(coarse_resolution(y)), 1e-12 * float(np.max(np.abs(y))))
        # a glitch stands dev > limit out of the median of its six neighbours, which agree within dev / 4: so
        # it is entered and left by jumps of more than 3/4 limit. Only runs between such jumps are tested (a
        # long record's windows are never all formed: the reader's memory and time stay those of the data)
        jump = np.flatnonzero(np.abs(np.diff(y)) > 0.75 * limit) + 1     # y[k] jumps from y[k - 1]
        bad = np.zeros(N, bool)
        longest = max(1, int(BRIDGE_SHARE * N))
        if jump.size <= max(100, N // 10):   # glitches are rare: a signal that jumps everywhere has none to tell
            # (a run starts where a jump enters it and ends before one leaves it, none next to an input change)
            for k, a in enumerate(jump):
                if near_move[a]:
                    continue
                for b in jump[k + 1: k + 2 + BURST_JUMPS]:
                    if b - a > longest or a < 3 or b > N - 3:
                        break
                    nb = np.r_[y[a - 3: a], y[b: b + 3]]
                    dev = float(np.min(np.abs(y[a:b] - np.median(nb))))
                    if dev > limit and np.ptp(nb) < dev / 4 and not near_move[a:b].any():
                        bad[a:b] = True
                        break
        bad = np.flatnonzero(bad)
        tail = y[-4:-1]
        cut = abs(y[-1] - np.median(tail)) > limit and np.ptp(tail) < abs(y[-1] - np.median(tail)) / 4 \
            and not near_move[-1]
        if bad.size or cut:
            out.append((i, bad, bool(cut)))
    return out


def _runs(idx: NDArray[np.int64]) -> list[tuple[int, int]]:
    """Consecutive runs ``[a, b)`` of the sorted sample indices ``idx``."""
    cut = np.flatnonzero(np.diff(idx) > 1) + 1
    return [(int(r[0]), int(r[-1]) + 1) for r in np.split(idx, cut)] if idx.size else []


def _check_outputs(exp: Experiment) -> None:
    """Refuse an output that is constant throughout, one with spikes or dropouts (a run of samples far
    out of its neighbours) or a cut-off last row (named by row and time), and one that freezes
    (:func:`_check_frozen_outputs`)."""
    N = exp.n_samples
    for name, y in zip(exp.outputs, exp.y.T):
        if np.ptp(y) == 0:
            raise DataError(f"{exp.source}: output {name!r} reads {y[0]:.6g} in every sample while the inputs move: a "
                            "dead or disconnected sensor; repair it, or leave that output out (--outputs)")
    for i, bad, cut in _glitches(exp.u, exp.y):
        name, y = exp.outputs[i], exp.y[:, i]
        tail = y[-4:-1]
        if bad.size:
            runs = _runs(bad)
            rows = ", ".join(f"row {a + 2} (t = {exp.time[a]:g} s: {y[a]:.6g})" if b == a + 1 else
                             f"rows {a + 2}-{b + 1} (t = {exp.time[a]:g}-{exp.time[b - 1]:g} s: {y[a]:.6g}, ..)"
                             for a, b in runs[:3])
            more = f" and {len(runs) - 3} more" if len(runs) > 3 else ""
            raise DataError(f"{exp.source}: output {name!r} has {len(runs)} spike(s) or dropout(s) far out of its "
                            f"neighbours (more than {SPIKE_FACTOR:g} x its noise): {rows}{more}; a logger glitch? mark "
                            "those samples missing (Experiment(..., missing=...), or blank the cells and read the file "
                            "with load_recording: the record stays whole, those samples left out of the fit) or repair "
                            "them")
        if cut:
            raise DataError(f"{exp.source}: output {name!r} reads {y[-1]:.6g} in its last row (row {N + 1}, "
                            f"t = {exp.time[-1]:g} s) against about {np.median(tail):.6g} before it: a record cut off "
                            "in its last line? remove that row")
    _check_frozen_outputs(exp)


#: A live reading holds one value this many samples more at least (a stuck sensor, a logger that holds
#: its last value); longer where its own shorter runs of repeats make such a run likely by chance.
FROZEN_MIN = 5


def _frozen_runs(y: NDArray[np.float64], ok: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Runs ``(a, r)`` where a live reading ``y`` (measured at ``ok``) repeats its sample ``a`` exactly for
    ``r`` samples more.

    A live sensor's reading changes from sample to sample; a stuck one (or a logger that repeats its
    last value) does not. Clean simulated records also repeat values, at rest (from the first sample) or
    once converged (after ever smaller changes), a saturated sensor sits at its extreme (identify warns
    about that), and a quantized or commanded reading repeats by nature, so a run counts only where the
    reading changed on at least 90 % of the other samples, it is longer than its shorter runs of repeats
    make likely (fewer than one such run in a thousand records: a repeat that follows a repeat with
    probability ``c`` makes a run of ``r`` with ``c^(r-1)``), and at least ``FROZEN_MIN`` (where repeats
    follow repeats more often than chance, as a reading in steps coarser than its noise does wherever
    it moves slowly, ``max(20, N / 20)``), starts after the first samples, lies inside the record's
    range, is no longer than the live part, and the changes just before it were not vanishing.
    """
    N = y.size
    same = (np.diff(y) == 0) & ok[1:] & ok[:-1]     # a gap's fill-in reads nothing
    if not same.any():
        return []
    spans = np.array(_runs(np.flatnonzero(same)))          # [a, b): sample a repeated by a + 1 .. b
    starts, runs = spans[:, 0], spans[:, 1] - spans[:, 0]
    long = runs >= FROZEN_MIN
    others = same.size - int(runs[long].sum())
    rate = (int(same.sum()) - int(runs[long].sum())) / max(others, 1)
    if rate > 0.1:
        return []
    # how often a repeat follows a repeat, in the shorter runs (in a run of r, r - 1 follow one)
    short = runs[~long]
    follow = float(np.sum(short - 1) / short.sum()) if short.size else 0.0
    min_run = FROZEN_MIN if follow == 0 else \
        max(FROZEN_MIN, math.ceil(1 + math.log(1e-3 / runs.size) / math.log(follow)))
    if follow > 2 * rate:
        # repeats that come in runs (a reading in coarse steps, flat wherever the signal moves slowly) are no
        # independent chance: only a run of a twentieth of the record tells a freeze there
        min_run = max(min_run, 20, N // 20)
    spread, lo, hi = float(np.ptp(y)), float(np.min(y)), float(np.max(y))
    out = []
    for a, r in zip(starts[long].tolist(), runs[long].tolist()):
        if r < min_run or a < 10 or r > others or not lo < y[a] < hi:
            continue
        if np.median(np.abs(np.diff(y[max(0, a - 20):a + 1]))) <= 1e-6 * spread:
            continue  # converging to a steady value, not stuck
        out.append((a, r))
    return out


def _leaves_out(a: int, r: int, N: int) -> bool:
    """Whether a frozen run ``(a, r)`` of a record of ``N`` samples is left out as a logger's (no longer
    than a gap that is bridged, and not up to the record's end, which has no reading after it)."""
    return r <= BRIDGE_SHARE * N and a + r < N - 1


def _check_frozen_outputs(exp: Experiment) -> None:
    """Refuse an output that holds one exact value for a run after moving like a live sensor
    (:func:`_frozen_runs`)."""
    N = exp.n_samples
    for i, name in enumerate(exp.outputs):
        y = exp.y[:, i]
        runs = _frozen_runs(y, exp.measured)
        if not runs:
            continue
        a, run = max(runs, key=lambda ar: ar[1])
        t0, t1 = exp.time[a], exp.time[min(a + run, N - 1)]
        fix = ("mark the repeats missing (Experiment(..., missing=...), or read the file with load_recording, "
               "which leaves them out)" if _leaves_out(a, run, N) else
               "cut the record before the freeze or repeat the test")
        raise DataError(f"{exp.source}: output {name!r} is frozen at {y[a]:.6g} from t = {t0:g} s to t = {t1:g} s "
                        f"({run + 1} identical samples) while it is noisy elsewhere: a stuck sensor or a logger "
                        f"repeating its last value; {fix}")


def analyze_experiment(exp: Experiment) -> TestInfo:
    """Recognise the test kind of a record and measure its operating point.

    A **step test** moves exactly one input, once, to a new level it then holds.
    An **impulse test** moves one input away from rest for at most
    ``max(5, N/50)`` samples and back. Anything else with moving inputs is a
    **general** record. The rest period is everything before the first change; a general
    record that does not start at rest (inputs held for ``REST_MIN`` samples, outputs without
    drift) starts mid-excitation, and its operating point, only a starting value (identification
    estimates it with the record's initial state), is the inputs' and outputs' means.

    An input moves when it leaves its first value by more than its noise (sample-to-sample
    changes, robustly, where it takes many values; any change where it holds a few commanded
    levels). An input that changes at nearly every sample has no rest to measure a noise on:
    where no input steps or swings out of its noise (a move of 10 noise levels, or a spread of
    3), or several do, every input that varies at all moves (an excitation throughout the
    record). Beside one input that steps or swings, another's white variation is sensor noise
    on a held input unless the outputs answer it (an F-test of its lags in a regression of the
    outputs on their past), and so is the wiggle of the stepped or pulsed input itself while
    it is held: where the outputs answer that, the input is an excitation (a loop's output, a
    dither) and the record a general one.

    A record whose inputs are all constant, one of them nonzero, and whose outputs move away
    from their first sample is a step at the first sample (the input given as its deviation from
    the level before the step): the level before it is 0 for the input and the first sample for
    the outputs.

    Raises
    ------
    ExcitationError
        If no input moves at all (and the record is no step at its first sample).
    DataError
        If an output is frozen (one exact value for a long run while it is noisy elsewhere).
    """
    N, q = exp.u.shape
    first, tols, doubtful = _first_moves(exp)
    moving = tuple(int(j) for j in np.nonzero(first < N)[0])
    if not moving:
        info = _step_at_first_sample(exp)
        if info is None:
            raise ExcitationError(f"{exp.source}: no input moves in this record ({', '.join(exp.inputs)} "
                                  "are constant); a test needs a step, a pulse or another excitation (a record "
                                  "that starts with the step already applied needs its inputs as deviations "
                                  "from their level before the step)")
        _check_outputs(exp)
        return info
    _check_outputs(exp)
    start = int(first[list(moving)].min())
    u0 = exp.u[:start].mean(axis=0)
    y0 = exp.y[:start].mean(axis=0)
    amplitude = np.zeros(q)
    kind = _one_input_test(exp.u[start:, moving[0]] - u0[moving[0]], tols[moving[0]], N) if len(moving) == 1 \
        else None
    # white variations beside the one input that steps or swings (doubtful: _first_moves): sensor noise on
    # held inputs where the record is otherwise a step or pulse test on that input and they do not drive the
    # outputs; else excitations, and the record a general one
    promoted = [k for k in doubtful if kind is None or _drives_outputs(exp, k, np.array(moving))]
    # the rest period ends where an input first leaves its noise: a dither or a jitter that drives the
    # outputs makes the record a general one, not one that starts mid-excitation
    rest_end = start
    if promoted:
        first[promoted] = [doubtful[k] for k in promoted]
        moving = tuple(int(j) for j in np.nonzero(first < N)[0])
        start, kind = int(first[list(moving)].min()), None
        u0, y0 = exp.u[:start].mean(axis=0), exp.y[:start].mean(axis=0)
    if kind:
        j = moving[0]
        if _excited_while_held(exp, j, start, start + kind[2]):
            # its variations around the step or pulse drive the outputs: an excitation throughout (a loop's
            # output, a dither), not a held input's sensor noise
            kind, start = None, _first_change(exp.u[:, j])
            u0, y0 = exp.u[:start].mean(axis=0), exp.y[:start].mean(axis=0)
        if kind:
            amplitude[j] = kind[1]
            y0 = y0 if kind[0] == "step" else _impulse_baseline(exp.y, start, y0)
            return TestInfo(kind[0], moving, start, u0, y0, amplitude, span=kind[2])
    if _at_rest(exp.y, start) and _at_rest(exp.u, start):
        # outputs and inputs steady over the first samples (a smooth excitation under way drifts within its
        # tolerance there and is no rest)
        return TestInfo("general", moving, start, u0, y0, amplitude, at_rest=True)
    if rest_end > start and _at_rest(exp.u, rest_end):
        # the inputs hold within their white variations until one steps or swings: the record may start at
        # rest with a dither or an actuator's jitter on (the outputs answer it, so they wander): taken as at
        # rest, which identify weighs against an initial state estimated
        return TestInfo("general", moving, rest_end, exp.u[:rest_end].mean(axis=0),
                        exp.y[:rest_end].mean(axis=0), amplitude, at_rest=True)
    # starts mid-excitation: the operating point is estimated with the initial state (the means start it)
    return TestInfo("general", moving, start, exp.u.mean(axis=0), exp.y.mean(axis=0), amplitude, at_rest=False)


def _one_input_test(dev: NDArray[np.float64], tol: float, N: int) -> tuple[str, float, int] | None:
    """The test one input's deviation ``dev`` from its rest level (from its first move on) makes, with
    its amplitude and the samples its move takes: ("step", level, 0) where it holds one level within
    ``tol``, ("impulse", area, span) where it is back within ``max(MAX_PULSE_SAMPLES, N / 50)`` samples
    (``N``: the record's length); else None."""
    level = float(np.median(dev))
    if abs(level) > tol and np.all(np.abs(dev - level) <= max(tol, 1e-6 * abs(level))):
        return "step", float(np.mean(dev)), 0
    active = np.nonzero(np.abs(dev) > tol)[0]
    span = active[-1] + 1 if active.size else N
    if span <= max(MAX_PULSE_SAMPLES, N // 50) and abs(dev[:span].sum()) > tol:
        return "impulse", float(dev[:span].sum()), int(span)
    return None


def _excited_while_held(exp: Experiment, j: int, start: int, end: int) -> bool:
    """Whether input ``j``'s variations within its noise, over the longer of the parts of the record
    where it is held (before ``start``, from ``end`` on), drive the outputs (:func:`_drives_outputs`):
    then they are an excitation, not a sensor's noise. Parts too short to tell, or where the input
    holds exactly, leave the test as it is."""
    if max(start, exp.n_samples - end) < REST_CHECKED:
        return False
    piece = exp.part(0, start) if start >= exp.n_samples - end else exp.part(end)
    if _first_change(piece.u[:, j]) == piece.n_samples:    # held exactly: no wiggle to test
        return False
    return _drives_outputs(piece, j, np.zeros(0, np.int64), unknown=False)


#: A general record starts at rest when its inputs hold for at least this many samples first
#: and the outputs do not drift over them (beyond their noise).
REST_MIN = 10


def rest_drift(y: NDArray[np.float64], start: int,
               colour: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """How far each output drifts over the first ``start`` samples (a fitted slope times ``start``), and
    the most its noise explains: 6 standard errors of that drift, with the noise from the record's
    sample-to-sample changes, times ``colour`` per output where the noise is correlated (its long-run
    std over that std: :func:`~erakit.refine.noise_colour`; a slow disturbance drifts further)."""
    rest = y[:start]
    t = np.arange(start) - (start - 1) / 2
    drift = np.abs((t @ (rest - rest.mean(axis=0))) / (t @ t)) * start
    limit = 6 * measurement_std(y, axis=0) / np.sqrt(start / 12)
    limit = limit if colour is None else limit * np.asarray(colour, float)
    # a quantized reading that flips by one step within the rest fits a drift of up to 1.5 steps: under two
    # steps no drift shows at the logger's resolution
    return drift, np.maximum(limit, 2 * coarse_resolution(y, axis=0))


#: A test's rest period is checked for a drift from this many samples on (fewer tell too little).
REST_CHECKED = 20


def rest_moving(y: NDArray[np.float64], start: int,
                colour: NDArray[np.float64] | None = None) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Per output, whether it drifts over a test's rest period (its first ``start`` samples) beyond its
    noise (:func:`rest_drift`, with its ``colour``; nothing is checked below ``REST_CHECKED`` samples),
    and the drift."""
    if start < REST_CHECKED:
        return np.zeros(y.shape[1], dtype=bool), np.zeros(y.shape[1])
    drift, limit = rest_drift(y, start, colour)
    return drift > np.maximum(limit, 1e-12), drift


def _at_rest(y: NDArray[np.float64], start: int) -> bool:
    """Whether the signals ``y`` (a record's outputs, or its inputs) are steady over the first ``start``
    samples (no drift beyond their noise): the plant rests, and the record's first samples give its
    operating point."""
    if start < REST_MIN:
        return False
    drift, limit = rest_drift(y, start)
    return bool(np.all(drift <= np.maximum(limit, 1e-12 * np.abs(y[:start]).max(initial=0))))


#: An input swings (a low-frequency excitation) where its spread exceeds its sample-to-sample noise
#: this many times (sensor noise on a held input, and a white excitation, have a ratio near 1).
EXCITATION_SPREAD = 3.0


def _first_moves(exp: Experiment) -> tuple[NDArray[np.int64], NDArray[np.float64], dict[int, int]]:
    """Per input, the first sample where it moves (N where it never does) and its noise tolerance; and the
    inputs in doubt (their first change): white variations beside one input that steps or swings, which
    :func:`analyze_experiment` settles."""
    N, q = exp.u.shape
    first = np.full(q, N)
    tols = np.empty(q)
    varies = np.zeros(q, bool)
    changed = np.full(q, N)
    for j in range(q):
        x = exp.u[:, j]
        tols[j] = _input_tolerance(x)
        # against the first sample, noisy itself: the difference of two noisy samples has sqrt(2) their std
        moved = np.nonzero(np.abs(x - x[0]) > math.sqrt(2) * tols[j])[0]
        if moved.size:
            first[j] = moved[0]
        changed[j] = _first_change(x)
        varies[j] = changed[j] < N
    stepped = first < N
    # an input that left its noise by a step or a slow swing: its spread well above its sample-to-sample
    # changes, or a move far beyond them (no white signal strays 10 of its stds); a white excitation's
    # excursions, or a noisy held input's, are no such move
    noise = np.array([float(diff_noise_std(exp.u[:, j])) for j in range(q)])
    spread = np.array([float(robust_std(exp.u[:, j])) for j in range(q)]) > EXCITATION_SPREAD * noise
    far = np.max(np.abs(exp.u - np.median(exp.u, axis=0)), axis=0) > SWING_NOISE * noise
    swung = stepped & (spread | far)
    doubtful: dict[int, int] = {}
    for j in np.nonzero(varies & ~swung)[0]:
        at = int(changed[j])     # a white variation moves from its first change, not its first excursion
        if swung.sum() == 1:
            # beside one input that steps or swings, a white variation may be a held input's sensor noise
            # (a white noise strays past 5 stds of itself in long records: whether it crossed its tolerance
            # says nothing): in doubt
            doubtful[int(j)], first[j] = at, N
        else:
            # among excitations, or with none: an input that varies at every sample moves (its "noise" is
            # the signal itself)
            first[j] = at
    return first, tols, doubtful


def _first_change(x: NDArray[np.float64]) -> int:
    """The first sample where a signal differs from its first (beyond rounding), ``len(x)`` where none does."""
    changed = np.nonzero(np.abs(x - x[0]) > 1e-9 * max(1.0, float(np.max(np.abs(x)))))[0]
    return int(changed[0]) if changed.size else x.size


#: An input whose largest deviation from its median is this many sample-to-sample noise levels moved
#: (a step or a pulse): a white signal of a million samples strays about 5.
SWING_NOISE = 10.0


#: An input's variations drive the outputs where a regression on its lags explains them at this
#: significance (F-test per output, Bonferroni over outputs): a held input's sensor noise passes it
#: once in a million records (at 1e-4, one of 120 noisy benchmark step and pulse records was read as
#: excited; a dither the outputs answer shows 1e-24 and less at 3 % of the input's step).
DRIVE_SIGNIFICANCE = 1e-6
#: The drive test regresses on at most this many samples (the record's first).
DRIVE_MAX_SAMPLES = 20000


def _drives_outputs(exp: Experiment, j: int, stepped: NDArray[np.int64], unknown: bool = True) -> bool:
    """Whether input ``j``'s variations explain the outputs beyond an autoregression on their own past and
    the ``stepped`` inputs' lags: an F-test per output of ``j``'s lags 1..L (a dead time of up to L samples
    still shows), at :data:`DRIVE_SIGNIFICANCE` over all outputs; ``unknown`` where the record is too short
    to tell."""
    from scipy.special import fdtrc  # the F distribution's upper tail

    if exp.n_samples > DRIVE_MAX_SAMPLES:   # the test's power is ample long before; its cost is not
        exp = exp.part(0, DRIVE_MAX_SAMPLES)
    N, p = exp.y.shape
    na = int(min(4, max(1, N // 50)))
    lags = int(min(30, max(2, N // 10)))
    k0 = max(na, lags)
    rows = N - k0
    if rows < 4 * (1 + na + (na + 1) * stepped.size + lags + 1):
        return unknown

    def lagged(x: NDArray[np.float64], n_lags: int, first: int) -> NDArray[np.float64]:
        return np.column_stack([x[k0 - i: N - i] for i in range(first, n_lags + 1)])

    base = [np.ones((rows, 1))] + [lagged(exp.u[:, s], na, 0) for s in stepped]
    # from lag 1: a sampled plant answers an input a sample later at the soonest, while a sensor's crosstalk
    # (a force transducer picking up the structure it hit) or a loop acting on the sample it measures
    # shows at lag 0
    test = lagged(exp.u[:, j], lags, 1)
    for a in range(p):
        y = exp.y[:, a]
        X0 = np.hstack(base + [lagged(y, na, 1)])
        X1 = np.hstack([X0, test])
        target = y[k0:]
        fit0, _, rank0, _ = np.linalg.lstsq(X0, target, rcond=None)
        fit1, _, rank1, _ = np.linalg.lstsq(X1, target, rcond=None)
        sse0, sse1 = float(np.sum((target - X0 @ fit0) ** 2)), float(np.sum((target - X1 @ fit1) ** 2))
        extra, dof = rank1 - rank0, rows - rank1
        if extra <= 0 or dof <= 0:
            continue
        if sse1 <= 0:
            return sse0 > 0
        if fdtrc(extra, dof, ((sse0 - sse1) / extra) / (sse1 / dof)) * p < DRIVE_SIGNIFICANCE:
            return True
    return False


def _step_at_first_sample(exp: Experiment) -> TestInfo | None:
    """A step already applied at sample 0 (see :func:`analyze_experiment`), or None."""
    u = exp.u
    nonzero = np.nonzero(np.abs(u[0]) > 0)[0]
    if nonzero.size != 1 or exp.n_samples < 10:
        return None
    y = exp.y
    noise = measurement_std(y, axis=0)
    swing = np.max(np.abs(y - y[0]), axis=0)
    # the outputs must move clearly away from their first sample (a response, not noise)
    if not np.any(swing > 10 * noise + 1e-12 * np.maximum(np.abs(y[0]), 1e-300)):
        return None
    j = int(nonzero[0])
    amplitude = np.zeros(u.shape[1])
    amplitude[j] = float(u[0, j])
    return TestInfo("step", (j,), 0, np.zeros(u.shape[1]), y[0].astype(float).copy(), amplitude,
                    at_first_sample=True)


@dataclass(frozen=True, eq=False)
class Records:
    """Experiments with their recognised tests: the material an identification works on.

    Attributes
    ----------
    experiments : tuple of Experiment
    tests : tuple of TestInfo
        One per experiment (its kind, rest period and operating point).

    Examples
    --------
    >>> from erakit.benchmark import simulate_step_tests
    >>> from erakit.data import Records
    >>> records = Records.analyze(simulate_step_tests())
    >>> len(records), [t.kind for t in records.tests]
    (2, ['step', 'step'])
    """

    experiments: tuple[Experiment, ...]
    tests: tuple[TestInfo, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "experiments", tuple(self.experiments))
        object.__setattr__(self, "tests", tuple(self.tests))
        if not self.experiments:
            raise DataError("no experiment given")
        if len(self.tests) != len(self.experiments):
            raise ParameterError(f"{len(self.experiments)} experiment(s) need as many tests; got {len(self.tests)}")

    @classmethod
    def analyze(cls, experiments: Sequence[Experiment]) -> Records:
        """The experiments with the tests :func:`analyze_experiment` recognises in them."""
        exps = tuple(experiments)
        return cls(exps, tuple(analyze_experiment(e) for e in exps))

    def __len__(self) -> int:
        return len(self.experiments)

    def __iter__(self) -> Iterator[tuple[Experiment, TestInfo]]:
        return iter(zip(self.experiments, self.tests))

    def with_tests(self, tests: Sequence[TestInfo]) -> Records:
        """The same experiments with other tests (e.g. operating points estimated by a regression)."""
        return Records(self.experiments, tuple(tests))

    @property
    def longest(self) -> int:
        """Samples of the longest record."""
        return max(e.n_samples for e in self.experiments)

    @cached_property
    def rests_moving(self) -> tuple[bool, ...]:
        """Per record, whether it is a step or pulse test whose outputs drift over its rest period beyond
        their noise (:func:`rest_moving`: a plant still settling, or a drifting sensor); read once per records
        (every fit of an identification asks)."""
        return tuple(i.kind != "general" and bool(rest_moving(e.y, i.start)[0].any()) for e, i in self)

    def input_deviations(self) -> list[NDArray[np.float64]]:
        """Each record's inputs its test applied (:meth:`TestInfo.applied_inputs`) less its operating
        point, ``u - u0``."""
        return [i.applied_inputs(e) - i.u0 for e, i in self]

    def applied(self) -> Records:
        """The records with the inputs their tests applied (:meth:`TestInfo.applied_inputs`): the same
        experiments where those are the logged ones."""
        exps = []
        for e, i in self:
            u = i.applied_inputs(e)
            exps.append(e if u is e.u else Experiment(e.time, u, e.y, inputs=e.inputs, outputs=e.outputs,
                                                      source=e.source, notes=e.notes, missing=e.missing))
        return Records(tuple(exps), self.tests)

    def outputs(self) -> list[NDArray[np.float64]]:
        """Each record's outputs as measured."""
        return [np.asarray(e.y, dtype=float) for e in self.experiments]

    def measured(self) -> list[NDArray[np.bool_] | None] | None:
        """Per record which samples' outputs were measured (None for a record measured throughout);
        None where every record was (see :attr:`Experiment.missing`)."""
        if all(e.missing is None for e in self.experiments):
            return None
        return [None if e.missing is None else ~e.missing for e in self.experiments]


def _impulse_baseline(y: NDArray[np.float64], start: int, y_rest: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rest level of an impulse test: the pre-pulse mean, pooled with the record's last fifth.

    A pulse response dies out, so the end of the record rests at the same level; a
    hammer test often has only a few samples before the hit, and a baseline error
    would turn into a constant (a spurious pole at z = 1) in every Markov parameter.
    The tail is pooled only per output where it is noise alone and agrees with the
    pre-pulse mean.
    """
    N = y.shape[0]
    tail = y[N - max(N // 5, 1):]
    if tail.shape[0] < 10 or N - tail.shape[0] <= start:
        return y_rest
    noise = measurement_std(tail, axis=0)
    t_mean = tail.mean(axis=0)
    # the tail must be noise only (its spread no larger than the sample-to-sample noise
    # says) and agree with the pre-pulse mean
    quiet = tail.std(axis=0) <= 1.5 * noise + 1e-300
    agree = quiet & (np.abs(t_mean - y_rest) <= 4 * noise / np.sqrt(max(start, 1)) + 1e-12 * np.abs(y_rest))
    pooled = (start * y_rest + tail.shape[0] * t_mean) / (start + tail.shape[0])
    return np.where(agree, pooled, y_rest)
