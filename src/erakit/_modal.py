"""The real modal parameterization of the refinement (private to :mod:`erakit.refine`).

A real pole is ``z = exp(-exp(r))`` (so ``0 < z < 1``), a complex pair
``z = exp(-exp(r) + i w)``; each mode has an output vector ``c`` and an input vector ``b``
(complex for a pair), so the Markov parameters are

    h[0] = D,  h[k] = sum over real modes  c b^T z^(k-1)  + sum over pairs 2 Re(c b^T z^(k-1))  (k >= 1).

Well conditioned and stable by construction. The scale ambiguity between ``c`` and ``b`` is
removed by fixing each mode's largest input-vector entry at its start value. A mode may
connect only some channels: the entries of ``c`` and ``b`` that are exactly zero in the
starting model (read block by block from ``A``'s coupling) stay zero and are not parameters.
The parameter vector is ``[modes..., free D entries (row-major), offsets (experiment-major; raw
records only), drifts (experiment-major, with ``trend``), initial states]``. The initial states, where records may start anywhere (``initial_states``), are
per record the modal state at its first sample: one real number per real mode, a complex one (two)
per pair, so a mode's free response in a record is ``x0 z^k``. A record that starts at rest beside
one that does not keeps its block at zero, fixed (``x0_held``): it is no parameter.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .models import StateSpaceModel, coupled_groups

__all__ = ["Layout", "R_MAX", "R_MIN", "balanced_residue", "dc_gain", "feedthrough", "fixed_entries",
           "layout_from", "markov", "matrices", "modal_blocks", "modes", "to_model"]


R_MIN, R_MAX = -30.0, 6.0   # the pole parameter's usable range (see Layout.clamp)


@dataclass(frozen=True)
class Layout:
    """Where each mode's parameters sit in the parameter vector, and which channels each mode drives.

    ``outs[m]`` and ``ins[m]`` are the outputs and inputs mode ``m`` connects: every one for
    a shared mode (ERA's realization), one of each for a mode of a single channel (the
    transfer-function-matrix structure, :func:`erakit.refine.channel_model`). Entries outside them stay
    exactly zero and are not parameters.
    """
    kinds: tuple[str, ...]      # "real" or "pair" per mode
    offsets: tuple[int, ...]    # start of each mode's block
    n_modal: int                # parameters of the modes
    d_mask: NDArray[np.bool_]   # which D entries are free
    p: int
    q: int
    n_exp: int
    outs: NDArray[np.bool_]     # (modes, p)
    ins: NDArray[np.bool_]      # (modes, q)
    initial_states: bool = False
    trend: bool = False          # a linear drift per record and output beside its offset
    r_min: float = R_MIN         # the slowest pole parameter (see clamp): records bound how slow a mode is seen
    x0_held: tuple[bool, ...] = ()   # per record, its initial state held at rest (zero) where the others' are free

    def clamp(self, r: Any) -> Any:
        """The pole parameter's usable range (a number or an array): above ``R_MAX`` (6) the pole is at
        the origin for all purposes, below ``R_MIN`` (-30) an integrator for all purposes (tau = 1e13
        samples) but still 1 - z > 0. ``r_min`` may bound it tighter: a general record cannot tell a
        mode much slower than itself from an offset or a drift, so the fit is not let invent one."""
        return np.clip(r, self.r_min, R_MAX)

    def slowest_rate(self, theta: NDArray[np.float64]) -> float:
        """The slowest mode's decay per sample at ``theta``, ``-log|z|`` (within :meth:`clamp`; inf without modes)."""
        off = np.asarray(self.offsets, dtype=np.int64)
        return float(np.min(np.exp(self.clamp(theta[off])))) if off.size else math.inf

    def inside(self, r: Any) -> Any:
        """1 where the pole parameter is inside :meth:`clamp`'s range, else 0: its derivative there."""
        return ((r >= self.r_min) & (r <= R_MAX)).astype(float)

    @property
    def n_trend(self) -> int:
        """Drift parameters: per record and output, the slope of a linear trend."""
        return self.n_exp * self.p if self.trend else 0

    @property
    def n_x0(self) -> int:
        """Initial-state parameters: per record, one per real mode and two per pair."""
        return self.n_exp * sum(1 if k == "real" else 2 for k in self.kinds) if self.initial_states else 0

    @property
    def x0_records(self) -> int:
        """Records whose initial states are parameters."""
        return self.n_exp - sum(self.x0_held) if self.initial_states else 0

    def x0_free(self) -> NDArray[np.bool_]:
        """Which of the ``n_x0`` initial-state entries are parameters (not those of the held records)."""
        held = np.zeros(self.n_exp, bool) if not self.x0_held else np.asarray(self.x0_held, bool)
        return np.repeat(~held, self.n_x0 // max(self.n_exp, 1))

    def x0_offsets(self) -> NDArray[np.int64]:
        """Where each mode's initial state sits in record 0's block (a pair takes two entries)."""
        return np.cumsum([0] + [1 if k == "real" else 2 for k in self.kinds])[:-1].astype(np.int64)

    def free_per_output(self) -> NDArray[np.int64]:
        """Identifiable parameters that shape each output: its modes' poles, output and input
        vectors (less the one entry that fixes the scale), its D row and offsets. A mode shared
        by several outputs is counted once, at the first of them, so the sum is the total."""
        k = self.d_mask.sum(axis=1) + self.n_exp * (2 if self.trend else 1)
        for kind, o, i in zip(self.kinds, self.outs, self.ins):
            w = 1 if kind == "real" else 2
            k[int(np.argmax(o))] += w * (1 + int(o.sum()) + int(i.sum()) - 1 + self.x0_records)
        return k.astype(np.int64)

    def with_mode(self, kind: str, outs: NDArray[np.bool_], ins: NDArray[np.bool_]) -> Layout:
        """This layout with one more mode of ``kind`` ("real" or "pair") after the others, connecting
        ``outs`` and ``ins``."""
        size = 1 + self.p + self.q if kind == "real" else 2 + 2 * self.p + 2 * self.q
        return Layout(self.kinds + (kind,), self.offsets + (self.n_modal,), self.n_modal + size,
                      self.d_mask, self.p, self.q, self.n_exp, np.vstack([self.outs, outs]),
                      np.vstack([self.ins, ins]), self.initial_states, self.trend, self.r_min, self.x0_held)


def modal_blocks(model: StateSpaceModel):
    """Eigenvalues, modal input rows, output columns and each mode's channel masks.

    The states are split into the groups ``A`` couples (connected components of its
    nonzero pattern) and each group is diagonalized on its own: a block-diagonal model
    of separate channels then keeps its exact zeros even where two channels share a
    pole value (an eigenvector basis of a repeated eigenvalue would mix them).
    """
    groups = coupled_groups(model.A)
    lams, Bms, Cms, outs, ins = [], [], [], [], []
    for idx in groups:
        lam, Psi = np.linalg.eig(model.A[np.ix_(idx, idx)]) if idx.size > 1 else (model.A[idx, idx], np.eye(1))
        Bb, Cb = model.B[idx], model.C[:, idx]
        lams.append(lam)
        Bms.append(np.linalg.solve(Psi, Bb))
        Cms.append(Cb @ Psi)
        outs += [np.any(Cb != 0, axis=1)] * idx.size
        ins += [np.any(Bb != 0, axis=0)] * idx.size
    return (np.concatenate(lams), np.vstack(Bms), np.hstack(Cms), np.array(outs).reshape(-1, model.n_outputs),
            np.array(ins).reshape(-1, model.n_inputs), np.repeat(np.arange(len(groups)), [g.size for g in groups]))


def layout_from(model: StateSpaceModel, free_d: NDArray[np.bool_], n_exp: int, initial_states: bool = False,
                trend: bool = False, r_min: float = R_MIN, fitted: bool = False, x0_held: tuple[bool, ...] = ()
                ) -> tuple[Layout, NDArray[np.float64], NDArray[np.bool_]]:
    """The layout of ``model`` (modes slowest first), its modal parameters and D entries, and which
    of those are fixed (outside a mode's channels, or the entry that fixes a mode's scale). A pole
    slower than ``r_min`` allows (see :meth:`Layout.clamp`) starts at that bound; a real pole beyond
    ``1 - 1e-4`` at that value, unless ``fitted`` (a model the likelihood refined) and stable."""
    lam, Bm, Cm, out_mask, in_mask, group = modal_blocks(model)
    p, q = model.n_outputs, model.n_inputs
    order = np.argsort(-np.abs(lam), kind="stable")
    kinds, offsets, theta, done, outs, ins = [], [], [], set(), [], []
    pos = 0
    for i in order:
        if i in done:
            continue
        z = lam[i]
        done.add(i)
        o_m, i_m = out_mask[i], in_mask[i]
        if abs(z.imag) > 1e-9 * max(1, abs(z)):
            j = next(k for k in order if k not in done and group[k] == group[i]
                     and abs(lam[k] - np.conj(z)) < 1e-6 * max(1, abs(z)))
            done.add(j)
            if z.imag < 0:
                i, z = j, lam[j]
            s = np.log(z)
            r = max(math.log(max(-s.real, 1e-4)), r_min)  # unstable pairs start just inside the unit circle
            c, b = balanced_residue(Cm[:, i] * o_m, Bm[i] * i_m)
            theta += [r, s.imag, *c.real, *c.imag, *b.real, *b.imag]
            kinds.append("pair")
            offsets.append(pos)
            pos += 2 + 2 * p + 2 * q
        else:
            # an unstable or aliased ERA pole (noise) starts inside the stable, non-aliased range:
            # the parameterization keeps it there and the fit decides where it goes. With ``fitted``, a
            # stable pole keeps its place however slow (within r_min): a refitted integrator starts where
            # the likelihood put it, not where a noise pole of ERA's would
            zr = abs(z.real)
            zr = 1 - 1e-4 if zr >= 1 or (zr > 1 - 1e-4 and not fitted) else max(zr, 1e-3)
            r = max(math.log(-math.log(zr)), r_min)
            # poles at one start that share a channel (clipped there: an integrator's, unstable by noise)
            # would be twins the fit cannot part (their regressors coincide): each further one starts
            # twice as fast
            while any(k == "real" and theta[o] == r and np.any(om & o_m) and np.any(im & i_m)
                      for k, o, om, im in zip(kinds, offsets, outs, ins)):
                r += math.log(2.0)
            c, b = balanced_residue(Cm[:, i].real * o_m, Bm[i].real * i_m)
            theta += [r, *c, *b]
            kinds.append("real")
            offsets.append(pos)
            pos += 1 + p + q
        outs.append(o_m)
        ins.append(i_m)
    theta += list(model.D[free_d])
    lay = Layout(tuple(kinds), tuple(offsets), pos, free_d, p, q, n_exp,
                 np.array(outs, dtype=bool).reshape(-1, p), np.array(ins, dtype=bool).reshape(-1, q), initial_states,
                 trend, r_min, tuple(x0_held) if initial_states else ())
    theta = np.array(theta, dtype=float)
    return lay, theta, fixed_entries(theta, lay)


def fixed_entries(theta: NDArray[np.float64], lay: Layout) -> NDArray[np.bool_]:
    """Which of the modal parameters and D entries ``theta[:n_modal + n_d]`` are not parameters: entries
    outside a mode's channels, and the one entry per mode that fixes the scale of ``c b^T``."""
    # c b^T is invariant under c -> a c, b -> b / a: fix the largest entry of each b; entries
    # outside a mode's channels are not parameters at all
    p, q = lay.p, lay.q
    fixed = np.zeros(lay.n_modal + int(lay.d_mask.sum()), bool)
    for kind, o, om, im in zip(lay.kinds, lay.offsets, lay.outs, lay.ins):
        w = 1 if kind == "real" else 2
        jc, jb = o + w, o + w + w * p
        fixed[jc: jb] = ~np.tile(om, w)
        fixed[jb: jb + w * q] = ~np.tile(im, w)
        if kind == "real":
            fixed[jb + int(np.argmax(np.abs(theta[jb: jb + q])))] = True
        else:
            mag = np.hypot(theta[jb: jb + q], theta[jb + q: jb + 2 * q])
            j = int(np.argmax(mag))
            fixed[jb + j] = fixed[jb + q + j] = True
    return fixed


def balanced_residue(c: NDArray, b: NDArray) -> tuple[NDArray, NDArray]:
    """c and b scaled to equal largest magnitudes (their product, the residue, unchanged)."""
    mc, mb = np.abs(c).max(initial=0), np.abs(b).max(initial=0)
    if mc > 0 and mb > 0:
        a = math.sqrt(mb / mc)
        return c * a, b / a
    return c, b


def modes(th: NDArray[np.float64], lay: Layout) -> Iterator[tuple[str, Any, NDArray, NDArray]]:
    """Per mode (layout order): its kind, pole ``z``, output vector ``c`` and input vector ``b``."""
    p, q = lay.p, lay.q
    for kind, o in zip(lay.kinds, lay.offsets):
        if kind == "real":
            z = math.exp(-math.exp(lay.clamp(th[o])))
            yield kind, z, th[o + 1: o + 1 + p], th[o + 1 + p: o + 1 + p + q]
        else:
            z = np.exp(complex(-math.exp(lay.clamp(th[o])), th[o + 1]))
            c = th[o + 2: o + 2 + p] + 1j * th[o + 2 + p: o + 2 + 2 * p]
            b = th[o + 2 + 2 * p: o + 2 + 2 * p + q] + 1j * th[o + 2 + 2 * p + q: o + 2 + 2 * p + 2 * q]
            yield kind, z, c, b


def feedthrough(th: NDArray[np.float64], lay: Layout) -> NDArray[np.float64]:
    """D (p, q): the free entries from ``th``, zero elsewhere."""
    D = np.zeros((lay.p, lay.q))
    D[lay.d_mask] = th[lay.n_modal: lay.n_modal + int(lay.d_mask.sum())]
    return D


def markov(th: NDArray[np.float64], lay: Layout, n: int) -> NDArray[np.float64]:
    """The first ``n`` Markov parameters (n, p, q), ``h[0] = D``."""
    h = np.zeros((n, lay.p, lay.q))
    h[0] = feedthrough(th, lay)
    k = np.arange(n - 1)
    for kind, z, c, b in modes(th, lay):
        zk = z ** k
        R = np.outer(c, b)
        if kind == "real":
            h[1:] += zk[:, None, None] * R[None]
        else:
            h[1:] += 2 * np.real(zk[:, None, None] * R[None])
    return h


def dc_gain(th: NDArray[np.float64], lay: Layout) -> NDArray[np.float64]:
    """The DC gain (p, q)."""
    G = feedthrough(th, lay).astype(complex)
    for kind, z, c, b in modes(th, lay):
        R = np.outer(c, b) / (1 - z)
        G = G + (R if kind == "real" else 2 * R.real)
    return G.real


def matrices(th: NDArray[np.float64], lay: Layout) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """The real block-diagonal ``A, B, C, D`` of the parameters (one block per mode, layout order)."""
    n = sum(1 if k == "real" else 2 for k in lay.kinds)
    A, B, C = np.zeros((n, n)), np.zeros((n, lay.q)), np.zeros((lay.p, n))
    i = 0
    for kind, z, c, b in modes(th, lay):
        if kind == "real":
            A[i, i], B[i], C[:, i] = z, b, c
            i += 1
        else:
            # real form of the pair: states (Re x, Im x) with x' = z x + b u, y = 2 Re(c x)
            A[i: i + 2, i: i + 2] = [[z.real, -z.imag], [z.imag, z.real]]
            B[i], B[i + 1] = b.real, b.imag
            C[:, i], C[:, i + 1] = 2 * c.real, -2 * c.imag
            i += 2
    return A, B, C, feedthrough(th, lay)


def to_model(th: NDArray[np.float64], lay: Layout, template: StateSpaceModel, **changes: Any) -> StateSpaceModel:
    """``template`` with the parameters' A (real block-diagonal, one block per mode), B, C and D."""
    A, B, C, D = matrices(th, lay)
    return template.replace(A=A, B=B, C=C, D=D, **changes)
