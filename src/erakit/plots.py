"""Figures: pure functions that draw on a given matplotlib Axes (or a new Figure) and return it.

matplotlib is imported lazily and only through its object-oriented API (no
pyplot state), so importing erakit never touches a display or global settings.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["figure", "figure_png", "plot_closed_loop", "plot_experiment", "plot_rga", "plot_frequency_response", "plot_poles_zeros",
           "plot_response_grid", "plot_singular_values", "plot_stabilization"]

_COLORS = ("#1f4e9c", "#d1495b", "#2e8b57", "#8e6c8a", "#e09f3e", "#555555")


def figure(width: float = 7.5, height: float = 4.0) -> Any:
    """A new matplotlib Figure not registered with pyplot (safe headless)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    return fig


def figure_png(fig: Any) -> str:
    """The figure as a base64 PNG data URI for an HTML ``img`` tag."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


#: Panels beyond which a figure is laid out with fixed margins (see _panels).
MANY_PANELS = 12


def _panels(fig: Any, rows: int, cols: int) -> Any:
    """``fig.subplots(rows, cols)`` sharing x; beyond ``MANY_PANELS`` panels with fixed margins instead of
    the constrained layout, whose cost grows with the panels (seconds per figure for a 5 x 6 model). The
    panels' titles are placed at ``y=1.0`` by their callers: matplotlib's automatic title placement
    measures every axis again at each draw (a third of a 30-panel figure's time)."""
    if rows * cols <= MANY_PANELS:
        return fig.subplots(rows, cols, squeeze=False, sharex=True)
    w, h = fig.get_size_inches()
    fig.set_layout_engine("none")
    margins = dict(left=0.75 / w, right=1 - 0.2 / w, bottom=0.55 / h, top=1 - 0.95 / h, wspace=0.45, hspace=0.45)
    return fig.subplots(rows, cols, squeeze=False, sharex=True, gridspec_kw=margins)


def _label(name: str, units: Mapping[str, str] | None) -> str:
    u = (units or {}).get(name)
    return f"{name} [{u}]" if u else name


def _log_ticks(axis: Any) -> None:
    """A log axis labelled at its decades only (1, 2 and 5 of each where it spans fewer than three): matplotlib
    labels a short axis's minor ticks too, and their labels ("3x10^1 4x10^1 ...") run into each other."""
    from matplotlib import ticker

    lo, hi = sorted(axis.get_view_interval())
    if lo > 0 and hi > lo and np.log10(hi / lo) < 3:
        axis.set_major_locator(ticker.LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axis.set_minor_formatter(ticker.NullFormatter())


def plot_singular_values(s: NDArray[np.float64], *, order: int | None = None, noise_floor: float | None = None,
                         title: str = "Hankel singular values", ax: Any = None, n_show: int = 40) -> Any:
    """Singular values of H(0) on a log scale, with the chosen order and the noise floor."""
    if ax is None:
        ax = figure(6.0, 3.4).add_subplot()
    s = np.asarray(s, dtype=float)[:n_show]
    idx = np.arange(1, s.size + 1)
    ax.semilogy(idx, np.maximum(s, 1e-300), "o-", color=_COLORS[0], ms=4, lw=1, label="singular values")
    if order:
        ax.semilogy(idx[:order], s[:order], "o", color=_COLORS[1], ms=6, label=f"model order {order}")
        ax.axvline(order + 0.5, color=_COLORS[1], ls=":", lw=1)
    if noise_floor and noise_floor > 0:
        ax.axhline(noise_floor, color=_COLORS[5], ls="--", lw=1, label=f"noise floor {noise_floor:.3g}")
    ax.set_xlabel("index i")
    ax.set_ylabel("singular value s_i")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    _log_ticks(ax.yaxis)
    return ax


def plot_response_grid(t: NDArray[np.float64], curves: Sequence[tuple[str, NDArray[np.float64], str]],
                       inputs: Sequence[str], outputs: Sequence[str], *, title: str,
                       units: Mapping[str, str] | None = None, kind: str = "step",
                       fig: Any = None, bands: Mapping[str, NDArray[np.float64]] | None = None) -> Any:
    """A p x q grid of responses (one panel per input-output channel).

    Parameters
    ----------
    t : ndarray, shape (n,)
        Time in seconds.
    curves : sequence of (label, array (n, p, q), matplotlib style)
    kind : str
        ``"step"`` or ``"impulse"``: labels the y axes (unit-step / unit-pulse response).
    bands : mapping label -> half-width array (n, p, q), optional
        Shaded 95 % intervals around the curve of that label.
    """
    p, q = len(outputs), len(inputs)
    if fig is None:
        fig = figure(3.6 * q + 0.6, 2.5 * p + 0.6)
    axes = _panels(fig, p, q)
    for i in range(p):
        for j in range(q):
            ax = axes[i, j]
            for c, (label, y, style) in enumerate(curves):
                ax.plot(t, y[:, i, j], style, lw=1.2, label=label, color=_COLORS[c % len(_COLORS)],
                        ms=2 if "." in style or "o" in style else None)
                if bands and label in bands:
                    hw = bands[label][:, i, j]
                    ax.fill_between(t, y[:, i, j] - hw, y[:, i, j] + hw, color=_COLORS[c % len(_COLORS)],
                                    alpha=0.2, lw=0)
            per = f"{(units or {}).get(outputs[i], '')}/{(units or {}).get(inputs[j], '')}".strip("/")
            ax.set_title(f"{inputs[j]} -> {outputs[i]}", fontsize=9, y=1.0)
            ax.set_ylabel(f"{outputs[i]}" + (f" [{per}]" if per and per != "/" else ""), fontsize=8)
            ax.grid(True, alpha=0.3)
            ax.tick_params(labelsize=8)
            if i == p - 1:
                ax.set_xlabel("time [s]", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    what = "unit-step response" if kind == "step" else "unit-pulse response (Markov parameters)"
    fig.suptitle(f"{title}: {what}", fontsize=10)
    return fig


def plot_experiment(t: NDArray[np.float64], u: NDArray[np.float64], y: NDArray[np.float64],
                    y_model: NDArray[np.float64] | None, inputs: Sequence[str], outputs: Sequence[str], *,
                    title: str, fits: Sequence[float] | None = None,
                    units: Mapping[str, str] | None = None, fig: Any = None) -> Any:
    """Inputs (top row) and measured vs simulated outputs of one record."""
    p, q = len(outputs), len(inputs)
    cols = max(p, q)
    if fig is None:
        fig = figure(3.4 * cols + 0.6, 4.8)
    axes = _panels(fig, 2, cols)
    for j in range(cols):
        ax = axes[0, j]
        if j < q:
            ax.plot(t, u[:, j], color=_COLORS[2], lw=1.2)
            ax.set_ylabel(_label(inputs[j], units), fontsize=8)
            ax.set_title(f"input {inputs[j]}", fontsize=9, y=1.0)
        else:
            ax.set_visible(False)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8)
    for i in range(cols):
        ax = axes[1, i]
        if i < p:
            ax.plot(t, y[:, i], ".", ms=1.5, color=_COLORS[5], label="measured")
            if y_model is not None:
                ax.plot(t, y_model[:, i], color=_COLORS[1], lw=1.3, label="model")
            ttl = f"output {outputs[i]}"
            if fits is not None:
                ttl += f" (fit {fits[i]:.2f} %)"
            ax.set_title(ttl, fontsize=9, y=1.0)
            ax.set_ylabel(_label(outputs[i], units), fontsize=8)
            ax.set_xlabel("time [s]", fontsize=8)
            ax.legend(fontsize=7)
        else:
            ax.set_visible(False)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def plot_stabilization(stab: Any, *, order: int | None = None, ax: Any = None) -> Any:
    """Stabilization diagram: natural frequency of every pole against model order.

    Real poles are triangles at ``1 / (2 pi tau)``, pairs circles at ``|s| / 2 pi``;
    filled markers have settled (see :func:`erakit.era.stabilization_diagram`).
    """
    if ax is None:
        ax = figure(7.0, 3.8).add_subplot()
    for n, z, ok in zip(stab.orders, stab.poles, stab.stable):
        s = np.log(z.astype(complex)) / stab.dt
        f = np.abs(s) / (2 * np.pi)
        real = np.abs(z.imag) < 1e-10
        for mask, marker in ((real, "^"), (~real, "o")):
            for settled in (True, False):
                sel = mask & (ok == settled)
                if sel.any():
                    ax.semilogx(f[sel], np.full(sel.sum(), n), marker, ms=5, color=_COLORS[0 if settled else 5],
                                mfc=_COLORS[0] if settled else "none", lw=0)
    if order:
        ax.axhline(order, color=_COLORS[1], ls=":", lw=1, label=f"chosen order {order}")
        ax.legend(fontsize=8, loc="lower right")
    ax.set_xlabel("natural frequency [Hz] (real poles: 1 / (2 pi tau))")
    ax.set_ylabel("model order")
    ax.set_title("Stabilization diagram (triangles: real poles, circles: pairs; filled = settled)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    _log_ticks(ax.xaxis)
    return ax.figure


def plot_poles_zeros(model: Any, *, ax: Any = None) -> Any:
    """Poles (x) and invariant zeros (o) of a model; the unit circle for a discrete one.

    Channel zeros (of each input-output pair) are drawn as small hollow squares.
    """
    if ax is None:
        ax = figure(4.8, 4.4).add_subplot()
    lam, z = model.poles(), model.zeros()
    chz = [w for row in model.channel_zeros() for zz in row for w in zz]
    if model.is_discrete:
        th = np.linspace(0, 2 * np.pi, 400)
        ax.plot(np.cos(th), np.sin(th), color=_COLORS[5], lw=0.8)
    ax.plot(lam.real, lam.imag, "x", color=_COLORS[1], ms=8, mew=1.6, label="poles")
    if z.size:
        ax.plot(z.real, z.imag, "o", color=_COLORS[0], mfc="none", ms=8, label="invariant zeros")
    if chz:
        chz = np.array(chz)
        ax.plot(chz.real, chz.imag, "s", color=_COLORS[2], mfc="none", ms=5, label="channel zeros")
    pts = np.concatenate([lam, z, np.array(chz, dtype=complex).ravel()]) if lam.size else z
    if model.is_discrete and pts.size and np.all(np.abs(pts - 1) < 0.2):
        # thermal plants: everything crowds near z = 1; zoom so the pattern is visible
        ax.set_xlim(min(pts.real.min(), 1.0) - 0.01, max(pts.real.max(), 1.0) + 0.01)
        span = max(0.02, np.abs(pts.imag).max() * 1.3)
        ax.set_ylim(-span, span)
        ax.set_title("Poles and zeros (zoomed near z = 1)", fontsize=9)
    else:
        ax.set_title("Poles and zeros", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
    ax.axvline(1.0 if model.is_discrete else 0.0, color=_COLORS[5], ls=":", lw=0.8)
    ax.set_xlabel("real part")
    ax.set_ylabel("imaginary part")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return ax.figure


def plot_frequency_response(models: Sequence[tuple[str, Any]], *, frequency_hz: NDArray[np.float64] | None = None,
                            units: Mapping[str, str] | None = None, fig: Any = None) -> Any:
    """Bode magnitude of every channel for one or more models (same inputs and outputs)."""
    first = models[0][1]
    p, q = first.n_outputs, first.n_inputs
    if frequency_hz is None:
        nyq = 0.5 / first.dt if first.is_discrete else 10.0
        frequency_hz = np.logspace(np.log10(nyq) - 4, np.log10(nyq) - 0.001, 300)
    if fig is None:
        fig = figure(3.6 * q + 0.6, 2.4 * p + 0.6)
    axes = _panels(fig, p, q)
    for c, (label, m) in enumerate(models):
        G = m.frequency_response(frequency_hz)
        for i in range(p):
            for j in range(q):
                axes[i, j].loglog(frequency_hz, np.abs(G[:, i, j]), lw=1.2, color=_COLORS[c % len(_COLORS)],
                                  ls="-" if c == 0 else "--", label=label)
    for i in range(p):
        for j in range(q):
            ax = axes[i, j]
            per = f"{(units or {}).get(first.outputs[i], '')}/{(units or {}).get(first.inputs[j], '')}"
            ax.set_title(f"{first.inputs[j]} -> {first.outputs[i]}", fontsize=9, y=1.0)
            ax.set_ylabel("|G|" + (f" [{per}]" if per != "/" else ""), fontsize=8)
            ax.grid(True, which="both", alpha=0.3)
            ax.tick_params(which="both", labelsize=7)
            _log_ticks(ax.xaxis)
            _log_ticks(ax.yaxis)
            if i == p - 1:
                ax.set_xlabel("frequency [Hz]", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Frequency response (magnitude), up to the Nyquist frequency", fontsize=10)
    return fig


def plot_closed_loop(results: Sequence[Any], *, units: Mapping[str, str] | None = None,
                     y_min: Sequence[float] | None = None, fig: Any = None) -> Any:
    """Closed-loop runs side by side: each output with its reference, then each applied input.

    ``results`` are :class:`erakit.closed_loop.LoopResult` objects of one scenario
    (noise-free outputs drawn; the measured ones faint for the first run).
    """
    first = results[0]
    p, q = first.y.shape[1], first.u.shape[1]
    if fig is None:
        fig = figure(7.5, 2.0 * (p + q) + 0.6)
    axes = _panels(fig, p + q, 1)[:, 0]
    for i in range(p):
        ax = axes[i]
        ax.plot(first.t, first.y_measured[:, i], color="#bbbbbb", lw=0.5, label="measured (first)")
        ax.plot(first.t, first.reference[:, i], "k--", lw=1.0, label="reference")
        for c, r in enumerate(results):
            ax.plot(r.t, r.y[:, i], color=_COLORS[c % len(_COLORS)], lw=1.3, label=r.design)
        if y_min is not None and np.isfinite(y_min[i]):
            ax.axhline(y_min[i], color="#d1495b", lw=0.8, ls=":", label="minimum")
        ax.set_ylabel(_label(first.outputs[i], units), fontsize=8)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8)
    for j in range(q):
        ax = axes[p + j]
        for c, r in enumerate(results):
            ax.plot(r.t, r.u[:, j], color=_COLORS[c % len(_COLORS)], lw=1.2, label=r.design)
        ax.set_ylabel(_label(first.inputs[j], units), fontsize=8)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[-1].set_xlabel("time [s]", fontsize=8)
    axes[0].legend(fontsize=7, ncol=3)
    fig.suptitle("closed loop on the plant (noise-free outputs; inputs as applied)", fontsize=10)
    return fig


def plot_rga(ia: Any, *, inputs: Sequence[str], outputs: Sequence[str], ax: Any = None) -> Any:
    """Magnitude of every relative gain over frequency (an :class:`~erakit.control.Interaction`)."""
    if ax is None:
        ax = figure(7.5, 3.2).subplots()
    f = ia.frequency_hz
    k = 0
    for i, yo in enumerate(outputs):
        for j, ui in enumerate(inputs):
            ax.semilogx(f, np.abs(ia.rga[:, i, j]), color=_COLORS[k % len(_COLORS)], lw=1.3,
                        ls="-" if ia.pairing[i] == j else "--", label=f"{ui} -> {yo}")
            k += 1
    ax.axhline(1.0, color="k", lw=0.6, alpha=0.5)
    ax.set_xlabel("frequency [Hz]", fontsize=8)
    ax.set_ylabel("|relative gain|", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.tick_params(labelsize=8)
    _log_ticks(ax.xaxis)
    ax.legend(fontsize=7)
    ax.set_title("RGA over frequency (solid: the recommended pairing)", fontsize=9)
    return ax
