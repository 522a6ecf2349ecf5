"""Small helpers shared by all modules: argument checks, atomic file writes, JSON-ready values."""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import DataError, ParameterError


def as_matrix(value: ArrayLike, name: str, *, shape: tuple[int | None, int | None] | None = None,
              error: type[Exception] = DataError) -> NDArray[np.float64]:
    """Return ``value`` as a finite 2-D float array, checking its shape.

    ``shape`` entries of ``None`` are free. The error names ``name`` and both shapes.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be numeric; got {type(value).__name__} ({exc})") from None
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(-1, 1) if shape is None or shape[1] in (None, 1) else arr.reshape(1, -1)
    if arr.ndim != 2:
        raise error(f"{name} must be 2-D; got an array with shape {arr.shape}")
    if shape is not None:
        for axis, want in enumerate(shape):
            if want is not None and arr.shape[axis] != want:
                expected = tuple("any" if s is None else s for s in shape)
                raise error(f"{name} has shape {arr.shape}; expected {expected}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name} contains NaN or infinite values; remove or repair them first")
    return arr


def check_choice(value: Any, name: str, choices: Sequence[Any]) -> Any:
    """Raise :class:`ParameterError` unless ``value`` is one of ``choices``."""
    if value not in choices:
        allowed = ", ".join(repr(c) for c in choices)
        raise ParameterError(f"{name} must be one of {allowed}; got {value!r}")
    return value


def check_int(value: Any, name: str, *, minimum: int | None = None,
              maximum: int | None = None, allow_none: bool = False) -> int | None:
    """Return ``value`` as an int within bounds, or raise :class:`ParameterError`."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ParameterError(f"{name} must be an integer; got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ParameterError(f"{name} must be >= {minimum}; got {value}")
    if maximum is not None and value > maximum:
        raise ParameterError(f"{name} must be <= {maximum}; got {value}")
    return value


def check_positive(value: Any, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite positive float, or raise :class:`ParameterError`."""
    try:
        val = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a number; got {value!r}") from None
    if not np.isfinite(val) or val < 0 or (val == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(f"{name} must be a finite number {bound}; got {value!r}")
    return val


def check_names(names: Sequence[str] | None, count: int, kind: str) -> tuple[str, ...]:
    """Default or validate signal names: ``count`` unique non-empty strings."""
    if names is None:
        return tuple(f"{kind}{i + 1}" for i in range(count))
    names = tuple(str(n) for n in names)
    if len(names) != count:
        raise ParameterError(f"{count} {kind} name(s) needed; got {len(names)}: {list(names)}")
    if len(set(names)) != len(names) or any(not n for n in names):
        raise ParameterError(f"{kind} names must be unique and non-empty; got {list(names)}")
    return names


def check_targets(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Output paths that can be written as files: not a folder, a device or a pipe, in a folder that
    exists, no two the same file; a :class:`ParameterError` naming the first that cannot."""
    targets = [Path(p) for p in paths]
    for path in targets:
        if path.is_dir():
            raise ParameterError(f"output {path} is a folder; give a file name")
        if path.exists() and not path.is_file():
            raise ParameterError(f"output {path} exists and is not a regular file (a device or a pipe); "
                                 "give a file name")
        directory = path.parent if str(path.parent) else Path(".")
        if not directory.is_dir():
            raise ParameterError(f"cannot write {path}: folder {directory} does not exist")
    if len({p.resolve() for p in targets}) < len(targets):
        raise ParameterError("two outputs name the same file; give each its own name")
    return targets


def write_atomic(path: str | os.PathLike[str], content: str | bytes) -> Path:
    """Write ``content`` (text as UTF-8, or bytes) to ``path`` through a temporary file and a rename."""
    return write_all({path: content})[0]


def write_all(files: Mapping[str | os.PathLike[str], str | bytes]) -> list[Path]:
    """Write several files so that either all of them appear or none does: each goes to a
    temporary file beside its target first, and the renames follow only when every write
    succeeded (a full disk or a read-only folder leaves nothing behind, and the targets as they were)."""
    targets = check_targets(list(files))
    temps: list[str] = []
    try:
        umask = os.umask(0)
        os.umask(umask)
        for path, content in zip(targets, files.values()):
            fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".", prefix=f".{path.name}.",
                                       suffix=".tmp")
            temps.append(tmp)
            with os.fdopen(fd, "wb") as fh:
                fh.write(content.encode("utf-8") if isinstance(content, str) else content)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a normal file follows the umask
        for tmp, path in zip(temps, targets):
            os.replace(tmp, path)
    except OSError as exc:
        for tmp in temps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise ParameterError(f"cannot write {targets[len(temps) - 1] if temps else targets[0]}: "
                             f"{exc.strerror or exc}") from None
    except BaseException:
        for tmp in temps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise
    return targets


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays as plain Python, mappings keyed by strings, and
    non-finite floats as None (JSON has no inf or NaN)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return str(obj)
