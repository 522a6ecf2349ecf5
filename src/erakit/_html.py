"""Small HTML pieces for the notebook summaries (``_repr_html_``): tables and an inline SVG plot
of the Hankel singular values. No matplotlib: a notebook cell renders at once."""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

STYLE = ("font-family:system-ui,sans-serif;font-size:13px;line-height:1.35;max-width:900px")
_TABLE = "border-collapse:collapse;margin:4px 0 8px 0"
_CELL = "border:1px solid #ccc;padding:2px 8px;text-align:right"


def esc(text: Any) -> str:
    return html.escape(str(text))


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f'<th style="{_CELL};background:#f3f3f3">{esc(h)}</th>' for h in header)
    body = "".join("<tr>" + "".join(f'<td style="{_CELL}{";text-align:left" if j == 0 else ""}">{esc(c)}</td>'
                                    for j, c in enumerate(r)) + "</tr>" for r in rows)
    return f'<table style="{_TABLE}"><tr>{head}</tr>{body}</table>'


def section(title: str, body: str) -> str:
    return f'<div style="margin-top:6px"><b>{esc(title)}</b>{body}</div>'


def block(title: str, parts: Sequence[str]) -> str:
    return f'<div style="{STYLE}"><div style="font-size:15px"><b>{esc(title)}</b></div>{"".join(parts)}</div>'


def lines(items: Sequence[str], *, warn: bool = False) -> str:
    color = "#a15c00" if warn else "#222"
    return "".join(f'<div style="color:{color}">{esc(s)}</div>' for s in items)


def hsv_svg(values: Sequence[float], order: int | None, *, width: int = 420, height: int = 170) -> str:
    """The singular values on a log scale, the kept ones filled, a line after the chosen order."""
    v = np.asarray(values, float)[:40]
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        return ""
    lo, hi = math.log10(v.min()), math.log10(v.max())
    span = max(hi - lo, 1e-9)
    left, right, top, bottom = 48, 10, 10, 28
    w, h = width - left - right, height - top - bottom

    def xy(i: int, val: float) -> tuple[float, float]:
        x = left + (i + 0.5) * w / v.size
        y = top + (hi - math.log10(val)) / span * h
        return x, y
    dots = []
    for i, val in enumerate(v):
        x, y = xy(i, val)
        kept = order is not None and i < order
        dots.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="{"#1f77b4" if kept else "white"}" '
                    f'stroke="#1f77b4"><title>s{i + 1} = {val:.4g}</title></circle>')
    ticks = []
    for e in range(math.floor(lo), math.ceil(hi) + 1):
        if lo - 1e-9 <= e <= hi + 1e-9:
            y = top + (hi - e) / span * h
            ticks.append(f'<line x1="{left - 4}" x2="{left}" y1="{y:.1f}" y2="{y:.1f}" stroke="#444"/>'
                         f'<text x="{left - 6}" y="{y + 4:.1f}" font-size="10" text-anchor="end">1e{e}</text>')
    cut = ""
    if order is not None and 0 < order < v.size:
        x = left + order * w / v.size
        cut = (f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{top}" y2="{top + h}" stroke="#d62728" stroke-dasharray="4 3"/>'
               f'<text x="{x + 4:.1f}" y="{top + 10}" font-size="10" fill="#d62728">order {order}</text>')
    axes = (f'<line x1="{left}" x2="{left}" y1="{top}" y2="{top + h}" stroke="#444"/>'
            f'<line x1="{left}" x2="{left + w}" y1="{top + h}" y2="{top + h}" stroke="#444"/>'
            f'<text x="{left + w / 2:.0f}" y="{height - 6}" font-size="11" text-anchor="middle">'
            'Hankel singular value index</text>')
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
            f'aria-label="Hankel singular values">{axes}{"".join(ticks)}{cut}{"".join(dots)}</svg>')


def model_parts(model: Any) -> list[str]:
    """A state-space model's summary: signals, sample time and dead times; modes; DC gain; noise model."""
    kind = f"dt = {model.dt:g} s" if model.is_discrete else "continuous"
    delays = (f"; dead times (s): inputs {model.input_delay_s.tolist()}, outputs {model.output_delay_s.tolist()}"
              if model.has_delays else "")
    parts = [lines([f"{', '.join(model.inputs)} -> {', '.join(model.outputs)}; {kind}{delays}"])]
    rows = [[i, m.kind, "" if m.time_constant_s is None else f"{m.time_constant_s:.4g}",
             "" if m.frequency_hz is None else f"{m.frequency_hz:.4g}",
             "" if m.damping_ratio is None else f"{m.damping_ratio:.3f}"]
            for i, m in enumerate(model.modes()[:30], 1)]
    if rows:
        parts.append(section("Modes", table(["#", "kind", "time constant [s]", "freq [Hz]", "damping"], rows)))
    if model.n_states and model.is_stable():
        g = model.dc_gain()
        parts.append(section("DC gain", table(["", *model.inputs],
                                              [[o, *(f"{v:.4g}" for v in g[i])] for i, o in enumerate(model.outputs)])))
    if model.noise_gain is not None:
        std = np.sqrt(np.diag(model.innovations_covariance))
        parts.append(lines(["noise model: innovations form with gain K; innovations std "
                            + ", ".join(f"{n} {v:.4g}" for n, v in zip(model.outputs, std))]))
    return parts
