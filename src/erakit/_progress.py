"""A one-line progress report on long identifications (stderr), silent on short ones.

The long loops (Hankel products, refinement evaluations) call :func:`tick`; the
stages of :func:`erakit.identify` call :func:`stage`. Both do nothing unless a
:class:`Progress` is active (``with Progress(stream): ...``), so library calls stay
quiet and cost one context-variable lookup per call.
"""

from __future__ import annotations

import contextvars
import time
from typing import IO

__all__ = ["Progress", "stage", "tick"]

_ACTIVE: contextvars.ContextVar["Progress | None"] = contextvars.ContextVar("erakit_progress", default=None)


class Progress:
    """Report the current stage and its work count on ``stream``, redrawn at most every ``interval`` s.

    Nothing is written before ``after`` seconds have passed (short work stays silent). On a
    terminal one line is redrawn in place and cleared when the block ends; with ``lines``
    (a log file, a pipe, a CI console) each report is a line of its own.
    """

    def __init__(self, stream: IO[str], *, after: float = 1.0, interval: float = 0.25, lines: bool = False) -> None:
        self.stream, self.after, self.interval, self.lines = stream, after, interval, lines
        self.t0 = self.last = 0.0
        self.label, self.count, self.unit = "", 0, ""
        self.shown = False
        self._token: contextvars.Token | None = None

    def __enter__(self) -> Progress:
        self.t0 = time.perf_counter()
        self._token = _ACTIVE.set(self)
        return self

    def __exit__(self, *exc) -> None:
        _ACTIVE.reset(self._token)
        if self.shown and not self.lines:
            self.stream.write("\r" + " " * 79 + "\r")
            self.stream.flush()

    def _draw(self, force: bool = False) -> None:
        now = time.perf_counter()
        # a stage change redraws a terminal's line at once; a log gets a line every interval at most
        if now - self.t0 < self.after or ((self.lines or not force) and now - self.last < self.interval):
            return
        self.last, self.shown = now, True
        work = f": {self.count} {self.unit}" if self.count else ""
        text = f"erakit [{now - self.t0:5.0f} s] {self.label}{work}"
        self.stream.write(f"{text}\n" if self.lines else f"\r{text:<79.79s}")
        self.stream.flush()


def stage(label: str, unit: str = "") -> None:
    """Start a stage (its work counter restarts)."""
    p = _ACTIVE.get()
    if p is not None:
        p.label, p.unit, p.count = label, unit, 0
        p._draw(force=True)


def tick(n: int = 1) -> None:
    """Count ``n`` units of work in the current stage."""
    p = _ACTIVE.get()
    if p is not None:
        p.count += n
        p._draw()
