"""Tables of named columns from CSV files, Parquet files and pandas DataFrames.

One mechanism for every source: the requested columns as float arrays (NaN where a cell is
empty) and the time column as seconds, with the absolute timestamps kept for messages.
pyarrow does the parsing (fast, strict about numbers: no ``1_000``, no non-ASCII digits, no
``0x10``, and it reads ISO 8601 timestamps with or without a zone); this module checks what it
cannot: the file itself, the header, and where in the file a bad row or cell is.
"""

from __future__ import annotations

import csv
import difflib
import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exceptions import DataError

#: Largest CSV or Parquet file read (bytes); larger ones are refused before reading.
MAX_FILE_BYTES = 4 * 2 ** 30
#: Longest header line and longest row of a CSV file (bytes).
MAX_HEADER_BYTES = 2 ** 16
MAX_ROW_BYTES = 2 ** 23
#: Largest magnitude of a value: beyond it no sensor reads, and arithmetic on it overflows.
MAX_VALUE = 1e150
#: Timestamps read beside ISO 8601: the forms loggers write that cannot be misread (day first with dots,
#: as European loggers write them; year first with slashes). Day or month first with slashes is ambiguous
#: and is not guessed.
TIMESTAMP_FORMATS = ("%d.%m.%Y %H:%M:%S", "%d.%m.%Y %H:%M", "%Y/%m/%d %H:%M:%S", "%Y/%m/%d %H:%M")
#: Day or month first with slashes, read where the file itself tells which: a 12-hour clock (AM/PM) is
#: month first (the US form); otherwise the form under which every row parses, and where both do, the
#: one whose times run forward evenly (the other jumps by a month where the day changes); where even
#: the intervals agree (a record within days 1-12 of a month), day first, said.
SLASH_FORMATS = {"month/day/year, 12-hour clock": ("%m/%d/%Y %I:%M:%S %p", "%m/%d/%Y %I:%M %p"),
                 "day/month/year": ("%d/%m/%Y %H:%M:%S", "%d/%m/%Y %H:%M"),
                 "month/day/year": ("%m/%d/%Y %H:%M:%S", "%m/%d/%Y %H:%M")}
#: Delimiters recognised in a header line, in order of preference on a tie.
DELIMITERS = (",", ";", "\t")

_DECIMAL_COMMA = re.compile(rb"(?:^|[;\t])\s*[+-]?\d+,\d+(?:[eE][+-]?\d+)?\s*(?=$|[;\t])", re.M)


@dataclass(frozen=True, eq=False)
class Table:
    """Named columns of one source.

    ``seconds`` is the time since the first row; ``stamps`` the absolute times
    (``datetime64[ns]``, UTC where the source had a zone) or None where time was given in
    seconds; ``values[:, j]`` is column ``names[j]`` (NaN where empty); row ``i`` is
    ``first_row + i`` in the source's own numbering (the header is row 1 of a CSV file), or
    ``row_numbers[i]`` where rows were dropped (:meth:`without`).
    """

    seconds: NDArray[np.float64]
    stamps: NDArray[np.datetime64] | None
    values: NDArray[np.float64]
    names: tuple[str, ...]
    source: str
    first_row: int
    zone: str = ""  # " UTC" where the times carried a zone (converted to UTC), for messages
    row_numbers: NDArray[np.int64] | None = None
    read_as: str = ""  # how the time column was read, where it is no plain seconds or ISO form

    def row(self, i: int) -> int:
        """Row ``i``'s number in the source."""
        return int(self.row_numbers[i]) if self.row_numbers is not None else self.first_row + int(i)

    def when(self, i: int) -> str:
        """Row ``i`` for a message: its number and its time."""
        at = (str(self.stamps[i].astype("datetime64[ms]")).replace("T", " ").removesuffix(".000") + self.zone
              if self.stamps is not None else f"t={self.seconds[i]:g} s")
        return f"row {self.row(i)} ({at})"

    def without(self, drop: NDArray[np.int64]) -> Table:
        """The table without rows ``drop``, every other row keeping its number in the source."""
        keep = np.setdiff1d(np.arange(self.seconds.size), drop)
        numbers = np.array([self.row(i) for i in keep], dtype=np.int64)
        return replace(self, seconds=self.seconds[keep], values=self.values[keep], row_numbers=numbers,
                       stamps=None if self.stamps is None else self.stamps[keep])


def _missing(name: str, available: Sequence[str], source: str, what: str = "") -> DataError:
    close = difflib.get_close_matches(name, list(available), n=3)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    if what == "time":   # most often the default name, where the logger calls it otherwise
        hint += " (name the time column with --time NAME, or time=NAME)"
    if len(available) == 1 and name in available[0]:  # one column holding all the names: another delimiter
        seps = [c for c in available[0] if not (c.isalnum() or c in "_-. ")] or [" "]
        sep = max(set(seps), key=seps.count)
        hint = f"; is the delimiter {sep!r}? give --delimiter {sep!r} (delimiter={sep!r})"
    shown = ", ".join(available) if len(available) <= 30 else ", ".join(available[:30]) + ", ..."
    return DataError(f"{source}: no column named {name!r} (columns: {shown}){hint}")


def _regular_file(path: Path) -> int:
    """The file's size; only a regular file of bounded size is read (a FIFO or a device could
    block forever or never end)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise DataError(f"cannot read {path}: no such file") from None
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise DataError(f"{path} is a folder; give a CSV or Parquet file")
    if not stat.S_ISREG(st.st_mode):
        raise DataError(f"{path} is not a regular file (a pipe or a device); save the record to a file first")
    if st.st_size > MAX_FILE_BYTES:
        raise DataError(f"{path} is {st.st_size / 2 ** 30:.1f} GiB; erakit reads files of at most "
                        f"{MAX_FILE_BYTES / 2 ** 30:.0f} GiB: split the record into several files "
                        "(several experiments of one plant)")
    if not os.access(path, os.R_OK):
        raise DataError(f"cannot read {path}: permission denied")
    return st.st_size


def is_parquet(path: Path) -> bool:
    """Parquet by its magic bytes (whatever the file is called); only a regular file is opened."""
    _regular_file(path)
    try:
        with path.open("rb") as fh:
            return fh.read(4) == b"PAR1"
    except OSError:
        return False


def _header(path: Path, delimiter: str | None) -> tuple[list[str], str, bytes]:
    """The header's names, the delimiter and the first bytes of the file (for the decimal sign)."""
    with path.open("rb") as fh:
        head = fh.read(MAX_HEADER_BYTES + 1)
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise DataError(f"{path} is UTF-16 text; save it as UTF-8 (or plain ASCII) CSV")
    if b"\0" in head:
        raise DataError(f"{path} is not a text CSV file (it holds binary bytes); export the record as CSV")
    end = head.find(b"\n")
    if end < 0 and len(head) > MAX_HEADER_BYTES:
        raise DataError(f"{path}: the header line is longer than {MAX_HEADER_BYTES // 1024} KiB; erakit "
                        "reads headers up to that length: keep only the columns you need")
    line = head if end < 0 else head[:end]
    try:
        text = line.decode("utf-8-sig").rstrip("\r")
    except UnicodeDecodeError:
        raise DataError(f"{path} is not UTF-8 text (its header cannot be decoded); save it as UTF-8 CSV") from None
    if not text.strip():
        raise DataError(f"{path} is empty or starts with a blank line; expected a header row and data rows")
    if delimiter is None:
        counts = [text.count(d) for d in DELIMITERS]
        delimiter = DELIMITERS[int(np.argmax(counts))] if max(counts) else ","
    names = [h.strip() for h in next(csv.reader([text], delimiter=delimiter))]
    return names, delimiter, head


def _decimal(head: bytes, delimiter: str) -> str:
    """',' where the delimiter is not a comma and the data rows hold numbers like ``1,5``."""
    if delimiter == ",":
        return "."
    body = head[head.find(b"\n") + 1:]
    return "," if _DECIMAL_COMMA.search(body) else "."


def _bad_row(path: Path, delimiter: str, width: int) -> tuple[int, int]:
    """The first row (file numbering) whose field count is not the header's, and its count."""
    with path.open(newline="", encoding="utf-8-sig", errors="replace") as fh:
        reader = csv.reader(fh, delimiter=delimiter)
        for r, row in enumerate(reader, start=1):
            if row and any(c.strip() for c in row) and len(row) != width:
                return r, len(row)
    return 0, 0


def _bad_cell(path: Path, delimiter: str, column: int, value: str) -> int:
    """The first row (file numbering) whose field ``column`` is ``value``."""
    with path.open(newline="", encoding="utf-8-sig", errors="replace") as fh:
        for r, row in enumerate(csv.reader(fh, delimiter=delimiter), start=1):
            if r > 1 and len(row) > column and row[column].strip() == value.strip():
                return r
    return 0


def _arrow_error(exc: Exception, path: Path, names: list[str], delimiter: str) -> DataError:
    """pyarrow's message turned into one that names the row, the column and the fix."""
    msg = str(exc)
    if "Expected" in msg and "columns, got" in msg:
        row, got = _bad_row(path, delimiter, len(names))
        where = f"row {row} has {got} fields" if row else "a row has another number of fields"
        fix = (" (a decimal comma in a comma-separated file? quote such numbers or use ';' as the delimiter)"
               if got > len(names) else "")
        return DataError(f"{path}: {where} but the header has {len(names)}{fix}; fix or remove that row")
    m = re.search(r"CSV column #(\d+): (?:Row #(\d+): )?CSV conversion error to \w+: invalid value '(.*)'", msg, re.S)
    if m:
        col, value = int(m.group(1)), m.group(3)
        row = int(m.group(2)) if m.group(2) else _bad_cell(path, delimiter, col, value)
        where = f"row {row}, column {names[col]!r}" if row else f"column {names[col]!r}"
        shown = value if len(value) <= 40 else value[:40] + "..."
        return DataError(f"{path}: {where} has a non-numeric value {shown!r} (numbers are written like "
                         "1500 or -2.5e-3); fix or remove that row")
    if "Could not skip initial" in msg:
        return DataError(f"{path} has a header but no data rows")
    if "straddl" in msg or "block" in msg:
        return DataError(f"{path}: a row is longer than {MAX_ROW_BYTES // 2 ** 20} MiB; erakit reads rows up to "
                         "that length: remove the oversized cell")
    if "UTF8" in msg or "utf-8" in msg.lower():
        return DataError(f"{path} is not UTF-8 text; save it as UTF-8 CSV")
    return DataError(f"{path}: cannot be read as CSV ({msg.splitlines()[0][:200]})")


def read_csv(path: str | os.PathLike[str], columns: Sequence[str], time: str, *,
             delimiter: str | None = None, decimal: str | None = None) -> Table:
    """The named columns and the time column ``time`` of a CSV file with a header row."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    path = Path(path)
    _regular_file(path)
    if delimiter is not None and (len(delimiter) != 1 or delimiter in "\"\r\n"):
        raise DataError(f"the delimiter must be one character such as ',' ';' or a tab; got {delimiter!r}")
    if decimal not in (None, ".", ","):
        raise DataError(f"the decimal sign must be '.' or ','; got {decimal!r}")
    names, delimiter, head = _header(path, delimiter)
    decimal = decimal or _decimal(head, delimiter)
    if decimal == delimiter:
        raise DataError(f"{path}: the decimal sign and the delimiter are both {delimiter!r}; "
                        "give --delimiter ';' for decimal commas")
    wanted = [time, *columns]
    index = {}
    for name in wanted:
        hits = [j for j, h in enumerate(names) if h == name]
        if not hits:
            raise _missing(name, names, str(path), "time" if name == time else "")
        if len(hits) > 1:
            raise DataError(f"{path}: the header names column {name!r} {len(hits)} times (columns "
                            f"{', '.join(str(j + 1) for j in hits)}); rename all but one")
        index[name] = hits[0]
    keys = [f"c{j}" for j in range(len(names))]
    types = {keys[index[n]]: pa.float64() for n in columns}
    try:
        table = pcsv.read_csv(
            path,
            read_options=pcsv.ReadOptions(column_names=keys, skip_rows=1, block_size=MAX_ROW_BYTES, use_threads=False,
                                          encoding="utf8"),
            parse_options=pcsv.ParseOptions(delimiter=delimiter),
            convert_options=pcsv.ConvertOptions(include_columns=[keys[index[n]] for n in wanted],
                                                 column_types=types, decimal_point=decimal,
                                                 strings_can_be_null=True,
                                                 timestamp_parsers=[pcsv.ISO8601, *TIMESTAMP_FORMATS]),
            # the system allocator gives the parse buffers back for the arrays that follow
            memory_pool=pa.system_memory_pool())
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError) as exc:
        raise _arrow_error(exc, path, names, delimiter) from None
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror or exc}") from None
    if table.num_rows == 0:
        raise DataError(f"{path} has a header but no data rows")
    cols = {n: table.column(keys[index[n]]) for n in wanted}
    del table  # each column is freed once converted
    return _table(cols.pop(time), repr(time), cols, columns, str(path), first_row=2)


def read_parquet(path: str | os.PathLike[str], columns: Sequence[str], time: str) -> Table:
    """The named columns and the time column ``time`` of a Parquet file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    _regular_file(path)
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{path} cannot be read as Parquet ({str(exc).splitlines()[0][:200]})") from None
    wanted = [time, *columns]
    for name in wanted:
        if name not in schema.names:
            raise _missing(name, schema.names, str(path), "time" if name == time else "")
    try:
        table = pq.read_table(path, columns=wanted)
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{path} cannot be read as Parquet ({str(exc).splitlines()[0][:200]})") from None
    if table.num_rows == 0:
        raise DataError(f"{path} has no data rows")
    cols = {n: table.column(n) for n in wanted}
    del table
    return _table(cols.pop(time), repr(time), cols, columns, str(path), first_row=1)


def from_frame(frame: Any, columns: Sequence[str], time: str | None) -> Table:
    """The named columns of a pandas DataFrame; the time from column ``time`` or, with ``time``
    None, from the index (a DatetimeIndex, or numbers in seconds)."""
    import pyarrow as pa

    source = "DataFrame"
    names = [str(c) for c in frame.columns]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise DataError(f"{source}: column(s) {dup} appear more than once; rename them")
    for name in ([time] if time is not None else []) + list(columns):
        if name not in names:
            raise _missing(name, names, source)
    zoned = getattr(frame.index if time is None else frame[time].dtype, "tz", None) is not None
    if time is None:
        index = frame.index
        if getattr(index, "tz", None) is not None:
            index = index.tz_convert("UTC").tz_localize(None)
        try:
            tcol = pa.array(np.asarray(index))
        except (pa.ArrowException, TypeError, ValueError):
            raise DataError(f"{source}: its index is neither timestamps nor seconds; give the frame a "
                            "DatetimeIndex or name its time column (time=...)") from None
    else:
        tcol = _frame_column(frame, time, source, numeric=False)
    cols = {name: _frame_column(frame, name, source, numeric=True) for name in columns}
    return _table(tcol, "the index" if time is None else repr(time), cols, columns, source, first_row=0,
                  zoned=zoned)


def _frame_column(frame: Any, name: str, source: str, *, numeric: bool) -> Any:
    import pyarrow as pa

    col = frame[name]
    if numeric and col.dtype.kind not in "biuf":
        raise DataError(f"{source}: column {name!r} is not numeric (dtype {col.dtype}); convert it first")
    values = np.asarray(col)
    if getattr(col.dtype, "tz", None) is not None:
        values = np.asarray(col.dt.tz_convert("UTC").dt.tz_localize(None))
    try:
        return pa.array(values.astype(float) if numeric else values)
    except (pa.ArrowException, TypeError, ValueError):
        raise DataError(f"{source}: column {name!r} cannot be read as numbers or timestamps") from None


def _slash_dates(tcol: Any) -> tuple[NDArray[np.int64], str] | None:
    """A text time column of dates with slashes, day or month first (``SLASH_FORMATS``), as nanoseconds
    since 1970 with how it was read; None where no such form reads every row."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if not (pa.types.is_string(tcol.type) or pa.types.is_large_string(tcol.type)):
        return None     # (bytes that are no text: no dates either)
    found = {}
    for name, forms in SLASH_FORMATS.items():
        for form in forms:
            got = pc.strptime(tcol, format=form, unit="ns", error_is_null=True)
            if not got.null_count:
                found[name] = got.cast("int64").to_numpy(zero_copy_only=False).astype(np.int64)
                break
        if name.endswith("12-hour clock") and name in found:
            return found[name], name
    if not found:
        return None
    if len(found) == 1:
        return next(iter(found.values())), next(iter(found))
    steps = {name: np.diff(ns) for name, ns in found.items()}
    if np.array_equal(*steps.values()):
        return found["day/month/year"], "day/month/year: day and month could be either in every row, the " \
            "intervals are the same"
    # the wrong reading runs back or jumps by a month where the day changes
    name = min(steps, key=lambda k: (bool(np.any(steps[k] <= 0)), float(np.max(np.abs(steps[k]), initial=0))))
    return found[name], name


def _epoch_unit(t: NDArray[np.float64]) -> float:
    """Ticks per second where a numeric time column is Unix time in milli-, micro- or nanoseconds (all
    its values between 2001 and 2286 so read, where as seconds they would span thousands of years);
    0 otherwise (seconds, from any origin)."""
    lo, hi = float(np.min(t)), float(np.max(t))
    return next((s for s in (1e3, 1e6, 1e9) if 1e9 * s <= lo and hi < 1e10 * s), 0.0)


def _table(tcol: Any, label: str, cols: dict[str, Any], columns: Sequence[str], source: str, *,
           first_row: int, zoned: bool = False) -> Table:
    """The Table of a time column ``tcol`` (named ``label`` in messages) and the value columns ``cols``
    (pyarrow arrays), each column released once converted."""
    import pyarrow as pa
    import pyarrow.compute as pc

    n = len(tcol)
    values = np.empty((n, len(columns)))
    for j, name in enumerate(columns):
        col = cols.pop(name)
        values[:, j] = pc.cast(col, pa.float64()).to_numpy(zero_copy_only=False)
        del col
        bad = np.abs(values[:, j]) > MAX_VALUE  # NaN compares False: an empty cell is a gap, not this
        if bad.any():
            i = int(np.argmax(bad))
            what = "infinite (or beyond 1.8e308)" if np.isinf(values[i, j]) else f"{values[i, j]:.6g}"
            raise DataError(f"{source}: row {first_row + i}, column {name!r} is {what}, beyond what a sensor "
                            f"reads (|x| > {MAX_VALUE:g}); fix or remove that row")
    if tcol.null_count:
        i = int(np.argmax(np.asarray(pc.is_null(tcol))))
        raise DataError(f"{source}: row {first_row + i} has no time (column {label} is empty there); "
                        "fill it in or remove that row")
    kind = tcol.type
    zone = " UTC" if (getattr(kind, "tz", None) or zoned) else ""
    read_as = ""
    if pa.types.is_timestamp(kind) or pa.types.is_date(kind):
        ns = pc.cast(tcol, pa.timestamp("ns", tz=getattr(kind, "tz", None))).cast(pa.int64())
        raw = ns.to_numpy(zero_copy_only=False).astype(np.int64)
        stamps = raw.astype("datetime64[ns]")
        seconds = (raw - raw[0]) * 1e-9
    elif pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_decimal(kind):
        seconds = pc.cast(tcol, pa.float64()).to_numpy(zero_copy_only=False)
        stamps = None
        if not np.all(np.isfinite(seconds)):
            i = int(np.argmax(~np.isfinite(seconds)))
            raise DataError(f"{source}: row {first_row + i}: the time is not a finite number; fix that row")
        per_second = _epoch_unit(seconds)
        if per_second:
            read_as = {1e3: "Unix milliseconds", 1e6: "Unix microseconds", 1e9: "Unix nanoseconds"}[per_second]
            # Unix time in milli-, micro- or nanoseconds (a historian's export): as seconds it would read as
            # thousands of years, its sample time a thousand times too long
            raw = (pc.cast(tcol, pa.int64()).to_numpy(zero_copy_only=False).astype(np.int64) * int(1e9 // per_second)
                   if pa.types.is_integer(kind) else np.round(seconds * (1e9 / per_second)).astype(np.int64))
            stamps = raw.astype("datetime64[ns]")
            seconds = (raw - raw[0]) * 1e-9
            zone = " UTC"
    elif (dates := _slash_dates(tcol)) is not None:
        raw, read_as = dates
        stamps = raw.astype("datetime64[ns]")
        seconds = (raw - raw[0]) * 1e-9
    else:
        text = tcol.to_pylist()

        def number(v: Any) -> bool:
            try:
                float(v)
                return True
            except (TypeError, ValueError):
                return False
        sample = next((v for v in text if v is not None and not number(v)), "")
        mixed = " (some with a zone, some without?)" if re.search(r"\d[T ]\d.*([+-]\d\d:?\d\d|Z)$", str(sample)) \
            else ""
        raise DataError(f"{source}: the time column {label} holds neither seconds nor timestamps erakit reads "
                        f"(e.g. {str(sample)[:40]!r}){mixed}; write times as seconds, as ISO 8601 "
                        "(2026-03-01 12:00:05 / 2026-03-01T12:00:05+01:00) or as 01.03.2026 12:00:05")
    return Table(np.asarray(seconds, dtype=float), stamps, values, tuple(columns), source, first_row, zone,
                 read_as=read_as)
