"""Maximum-likelihood refinement of an ERA model against the measured records.

ERA is fast and needs no initial guess, but on noisy data it is not the
statistical optimum. :func:`refine` starts from the ERA model and minimises the
weighted simulation error over all experiments together (an output-error fit,
the maximum-likelihood estimate for white Gaussian noise on the measured
signal), with the operating point of every experiment estimated alongside.

Parameterization (well conditioned, stable by construction): the real modal
form. A real pole is ``z = exp(-exp(r))`` (so ``0 < z < 1``), a complex pair
``z = exp(-exp(r) + i w)``; each mode has an output vector ``c`` and an input
vector ``b`` (complex for a pair), so the Markov parameters are

    h[0] = D,  h[k] = sum over real modes  c b^T z^(k-1)  + sum over pairs 2 Re(c b^T z^(k-1))  (k >= 1).

The scale ambiguity between ``c`` and ``b`` is removed by fixing each mode's
largest input-vector entry at its start value. A mode may connect only some
channels: the entries of ``c`` and ``b`` that are exactly zero in the starting
model (read block by block from ``A``'s coupling) stay zero and are not parameters.
That is how a transfer-function matrix, every channel with poles of its own
(:func:`channel_model`), is refined by the same machinery as ERA's shared modes.
The output vectors, D and the offsets enter linearly and are solved exactly at every step (variable projection);
a compact Levenberg-Marquardt moves the poles and input vectors. Residuals and the
Jacobian come from each mode's scalar responses to each input (``_Simulator``),
so one evaluation costs O(N) per mode and input.

The noise model is chosen from the data: if the Markov parameters' tail noise
has lag-1 autocorrelation near -0.5, the noise entered the measured outputs
(differencing a step made it MA(1)) and the raw records are fitted; if it is
white, the noise sits on the Markov parameters themselves (the founding paper's
setting) and the differenced records are fitted. Either way the fitted errors
are white, which is what makes least squares maximum likelihood.

Uncertainty: asymptotic (Gauss-Newton) covariance ``s^2 (J^T W J)^+`` with the
per-output residual variances, propagated to derived quantities by the delta
method; 95 % intervals are +-1.96 standard deviations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as la
from numpy.typing import NDArray
from scipy import fft as sfft
from scipy.linalg import solve_triangular

from ._progress import tick
from .data import Experiment, TestInfo
from .exceptions import ParameterError
from .markov import markov_noise_std, tail_residual
from .models import StateSpaceModel, coupled_groups
from .reduction import _MINIMAL_TOL, _balance, _balanced_parts

__all__ = ["Growth", "Refinement", "channel_model", "extend", "extend_channels", "noise_domain", "refine"]

Z95 = 1.959963984540054


@dataclass(frozen=True)
class _Layout:
    """Where each mode's parameters sit in the parameter vector, and which channels each mode drives.

    ``outs[m]`` and ``ins[m]`` are the outputs and inputs mode ``m`` connects: every one for
    a shared mode (ERA's realization), one of each for a mode of a single channel (the
    transfer-function-matrix structure, :func:`channel_model`). Entries outside them stay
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

    @property
    def n_params(self) -> int:
        return self.n_modal + int(self.d_mask.sum()) + self.n_exp * self.p

    def free_per_output(self) -> NDArray[np.int64]:
        """Identifiable parameters that shape each output: its modes' poles, output and input
        vectors (less the one entry that fixes the scale), its D row and offsets. A mode shared
        by several outputs is counted once, at the first of them, so the sum is the total."""
        k = self.d_mask.sum(axis=1) + self.n_exp
        for kind, o, i in zip(self.kinds, self.outs, self.ins):
            w = 1 if kind == "real" else 2
            k[int(np.argmax(o))] += w * (1 + int(o.sum()) + int(i.sum()) - 1)
        return k.astype(np.int64)


@dataclass(frozen=True, eq=False)
class Refinement:
    """The refined model and its uncertainty.

    Attributes
    ----------
    model : StateSpaceModel
        The refined model in real modal form (slowest mode first).
    initial_cost, cost : float
        Weighted sum of squared errors before and after.
    domain : str
        ``"raw"`` (measured outputs fitted) or ``"differenced"``.
    noise_std : ndarray, shape (p,)
        Residual standard deviation per output, in the fitted domain (the weights
        given, for a fit with fixed ``scale``).
    covariance : ndarray
        Asymptotic covariance of the parameter vector.
    y0 : ndarray, shape (n_experiments, p)
        Estimated operating-point outputs of each experiment.
    n_iterations : int
    n_residuals : int
        Number of fitted residuals (samples x outputs).
    residual_rms : ndarray, shape (p,)
        Root-mean-square residual per output at the optimum (what likelihoods compare).
    converged : bool
        The solver stopped on its tolerances, not on ``max_nfev``.
    """

    model: StateSpaceModel
    initial_cost: float
    cost: float
    domain: str
    noise_std: NDArray[np.float64]
    covariance: NDArray[np.float64]
    y0: NDArray[np.float64]
    n_iterations: int
    n_residuals: int
    residual_rms: NDArray[np.float64]
    converged: bool
    _theta: NDArray[np.float64]
    _layout: _Layout
    _null: NDArray[np.float64]       # directions of theta the data do not determine
    _cov_sqrt: NDArray[np.float64]   # covariance = _cov_sqrt @ _cov_sqrt.T

    def _jac_of(self, fun, eps: float = 1e-6) -> NDArray[np.float64]:
        th = self._theta
        f0 = np.asarray(fun(th), dtype=float).ravel()
        J = np.empty((f0.size, th.size))
        for k in range(th.size):
            step = eps * max(1.0, abs(th[k]))
            t2 = th.copy()
            t2[k] += step
            J[:, k] = (np.asarray(fun(t2), dtype=float).ravel() - f0) / step
        return J

    def _interval(self, fun) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        f0 = np.asarray(fun(self._theta), dtype=float)
        J = self._jac_of(fun)
        half = Z95 * np.linalg.norm(J @ self._cov_sqrt, axis=1)
        if self._null.shape[1] and J.size:
            # a quantity that moves along a direction the data do not determine has no finite interval
            along = np.linalg.norm(J @ self._null, axis=1)
            half[along > 1e-8 * np.maximum(np.linalg.norm(J, axis=1), 1e-300)] = np.inf
        return f0, half.reshape(f0.shape)

    def dc_gain_interval(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """DC gain (p, q) and the half-width of its 95 % interval."""
        lay = self._layout
        return self._interval(lambda th: _dc_gain(th, lay))

    def time_constant_interval(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Time constants (s) of the real modes, slowest first, and 95 % half-widths."""
        lay, dt = self._layout, self.model.dt
        idx = [i for i, k in enumerate(lay.kinds) if k == "real"]
        # the same clamp as the model's own map (th > 6 is a pole at the origin, for all purposes)
        tau, half = self._interval(lambda th: np.array([dt / math.exp(_clamp(th[lay.offsets[i]]))
                                                        for i in idx]))
        return tau, np.where(self._clamped(idx), np.inf, half)

    def _clamped(self, idx: list[int]) -> NDArray[np.bool_]:
        """Modes whose pole parameter sits at the clamp (a pole at the origin or at z = 1): the
        map is flat there, so the delta method would give a zero-width interval; it is unknown."""
        r = np.array([self._theta[self._layout.offsets[i]] for i in idx], dtype=float)
        return (r >= _R_MAX) | (r <= _R_MIN)

    def frequency_interval(self) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                           NDArray[np.float64], NDArray[np.float64]]:
        """Frequencies (Hz) and damping ratios of the pairs, with 95 % half-widths."""
        lay, dt = self._layout, self.model.dt
        idx = [i for i, k in enumerate(lay.kinds) if k == "pair"]

        def fz(th):
            out = []
            for i in idx:
                o = lay.offsets[i]
                s = complex(-math.exp(_clamp(th[o])), th[o + 1]) / dt
                out.append((abs(s) / (2 * math.pi), -s.real / abs(s)))
            return np.array(out).reshape(-1, 2)
        val, half = self._interval(fz)
        half = np.where(self._clamped(idx)[:, None], np.inf, half)
        return val[:, 0], half[:, 0], val[:, 1], half[:, 1]

    def mode_channels(self, kind: str | None = None) -> list[str | None]:
        """Per mode (slowest first; only ``"real"`` or ``"pair"`` modes if ``kind`` is given), the
        channel it belongs to as ``"input -> output"``, or None for a mode shared by every channel."""
        lay, m = self._layout, self.model
        out = []
        for k, o, i in zip(lay.kinds, lay.outs, lay.ins):
            if kind is not None and k != kind:
                continue
            if o.all() and i.all():
                out.append(None)
            else:
                out.append(", ".join(m.inputs[j] for j in np.flatnonzero(i)) + " -> "
                           + ", ".join(m.outputs[a] for a in np.flatnonzero(o)))
        return out

    def uncertainty(self) -> dict[str, Any]:
        """The 95 % intervals as a JSON-ready mapping (stored in the model file)."""
        g, gh = self.dc_gain_interval()
        tau, th = self.time_constant_interval()
        f, fh, z, zh = self.frequency_interval()
        return {
            "method": "asymptotic: Gauss-Newton covariance of the output-error fit, delta method; "
                      "95 % = +-1.96 standard deviations",
            "fitted_records": self.domain,
            "dc_gain": g.tolist(), "dc_gain_ci95": gh.tolist(),
            "time_constants_s": tau.tolist(), "time_constants_ci95_s": th.tolist(),
            "time_constant_channels": self.mode_channels("real"),
            "frequencies_hz": f.tolist(), "frequencies_ci95_hz": fh.tolist(),
            "frequency_channels": self.mode_channels("pair"),
            "damping_ratios": z.tolist(), "damping_ratios_ci95": zh.tolist(),
            "residual_std": self.noise_std.tolist(),
        }

    def step_response_interval(self, n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Unit-step responses (n, p, q) (delays excluded) and 95 % half-widths."""
        lay = self._layout
        return self._interval(lambda th: np.cumsum(_markov(th, lay, n, self.model.dt), axis=0))


def noise_domain(h: NDArray[np.float64]) -> str:
    """``"raw"`` if the Markov tail noise looks differenced (lag-1 correlation < -0.25), else ``"differenced"``."""
    res = tail_residual(h)
    num = np.sum(res[1:] * res[:-1], axis=0)
    den = np.sum(res * res, axis=0)
    ok = den > 0
    if not ok.any():
        return "raw"
    rho = float(np.median(num[ok] / den[ok]))
    return "raw" if rho < -0.25 else "differenced"


def _modal_blocks(model: StateSpaceModel):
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


def _layout_from(model: StateSpaceModel, free_d: NDArray[np.bool_], n_exp: int):
    lam, Bm, Cm, out_mask, in_mask, group = _modal_blocks(model)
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
            r = math.log(max(-s.real, 1e-4))  # unstable pairs start just inside the unit circle
            c, b = _balanced(Cm[:, i] * o_m, Bm[i] * i_m)
            theta += [r, s.imag, *c.real, *c.imag, *b.real, *b.imag]
            kinds.append("pair")
            offsets.append(pos)
            pos += 2 + 2 * p + 2 * q
        else:
            # an unstable or aliased ERA pole (noise) starts inside the stable, non-aliased range:
            # the parameterization keeps it there and the fit decides where it goes
            zr = float(np.clip(abs(z.real), 1e-3, 1 - 1e-4))
            r = math.log(-math.log(zr))
            c, b = _balanced(Cm[:, i].real * o_m, Bm[i].real * i_m)
            theta += [r, *c, *b]
            kinds.append("real")
            offsets.append(pos)
            pos += 1 + p + q
        outs.append(o_m)
        ins.append(i_m)
    theta += list(model.D[free_d])
    lay = _Layout(tuple(kinds), tuple(offsets), pos, free_d, p, q, n_exp,
                  np.array(outs, dtype=bool).reshape(-1, p), np.array(ins, dtype=bool).reshape(-1, q))
    theta = np.array(theta, dtype=float)
    # c b^T is invariant under c -> a c, b -> b / a: fix the largest entry of each b; entries
    # outside a mode's channels are not parameters at all
    fixed = np.zeros(theta.size, bool)
    for kind, o, om, im in zip(kinds, offsets, lay.outs, lay.ins):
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
    return lay, theta, fixed


_R_MIN, _R_MAX = -30.0, 6.0   # the pole parameter's usable range (see _clamp)


def _clamp(r):
    """The pole parameter's usable range (a number or an array): above 6 the pole is at the origin
    for all purposes, below -30 it is an integrator for all purposes (tau = 1e13 samples) but
    still 1 - z > 0."""
    return np.clip(r, _R_MIN, _R_MAX)


def _balanced(c, b):
    """c and b scaled to equal largest magnitudes (their product, the residue, unchanged)."""
    mc, mb = np.abs(c).max(initial=0), np.abs(b).max(initial=0)
    if mc > 0 and mb > 0:
        a = math.sqrt(mb / mc)
        return c * a, b / a
    return c, b


def _modes(th: NDArray[np.float64], lay: _Layout):
    p, q = lay.p, lay.q
    for kind, o in zip(lay.kinds, lay.offsets):
        if kind == "real":
            z = math.exp(-math.exp(_clamp(th[o])))
            yield kind, z, th[o + 1: o + 1 + p], th[o + 1 + p: o + 1 + p + q]
        else:
            z = np.exp(complex(-math.exp(_clamp(th[o])), th[o + 1]))
            c = th[o + 2: o + 2 + p] + 1j * th[o + 2 + p: o + 2 + 2 * p]
            b = th[o + 2 + 2 * p: o + 2 + 2 * p + q] + 1j * th[o + 2 + 2 * p + q: o + 2 + 2 * p + 2 * q]
            yield kind, z, c, b


def _D(th, lay):
    D = np.zeros((lay.p, lay.q))
    D[lay.d_mask] = th[lay.n_modal: lay.n_modal + int(lay.d_mask.sum())]
    return D


def _markov(th: NDArray[np.float64], lay: _Layout, n: int, dt: float) -> NDArray[np.float64]:
    h = np.zeros((n, lay.p, lay.q))
    h[0] = _D(th, lay)
    k = np.arange(n - 1)
    for kind, z, c, b in _modes(th, lay):
        zk = z ** k
        R = np.outer(c, b)
        if kind == "real":
            h[1:] += zk[:, None, None] * R[None]
        else:
            h[1:] += 2 * np.real(zk[:, None, None] * R[None])
    return h


def _dc_gain(th, lay):
    G = _D(th, lay).astype(complex)
    for kind, z, c, b in _modes(th, lay):
        R = np.outer(c, b) / (1 - z)
        G = G + (R if kind == "real" else 2 * R.real)
    return G.real


def _to_model(th, lay, template: StateSpaceModel, **changes: Any) -> StateSpaceModel:
    blocks_A, Bs, Cs = [], [], []
    for kind, z, c, b in _modes(th, lay):
        if kind == "real":
            blocks_A.append(np.array([[z]]))
            Bs.append(b[None, :])
            Cs.append(c[:, None])
        else:
            # real form of the pair: states (Re x, Im x) with x' = z x + b u, y = 2 Re(c x)
            blocks_A.append(np.array([[z.real, -z.imag], [z.imag, z.real]]))
            Bs.append(np.vstack([b.real, b.imag]))
            Cs.append(np.column_stack([2 * c.real, -2 * c.imag]))
    A = la.block_diag(*blocks_A)
    return template.replace(A=A, B=np.vstack(Bs), C=np.hstack(Cs), D=_D(th, lay), **changes)


class _Response:
    """Zero-state responses of one record's input deviations to a batch of scalar sequences.

    Piecewise-constant inputs with few changes (step tests, staircases) are a sum of
    shifted, scaled step responses: ``x[k] = sum_c S[k - k_c] du_c`` with ``S`` the cumulative
    sequence, O(N) per change and exact. Anything else goes through one FFT convolution.
    """

    # a change costs about one pass over the sequences; an FFT convolution about a dozen
    MAX_CHANGES = 12

    def __init__(self, du: NDArray[np.float64], n_fft: int):
        self.N, self.q = du.shape
        jumps = np.diff(du, axis=0, prepend=np.zeros((1, self.q)))
        at = np.flatnonzero(np.any(jumps != 0, axis=1))
        self.changes = [(int(k), jumps[k]) for k in at] if at.size <= self.MAX_CHANGES else None
        self.n_fft = n_fft
        self.moving = [j for j in range(self.q) if np.any(du[:, j])]
        if self.changes is None:
            self.Uf = sfft.rfft(du, n=n_fft, axis=0).T     # (q, F)

    def __call__(self, g: NDArray[np.float64]) -> NDArray[np.float64]:
        """Sequences g of shape (S, n >= N) -> each input's response, (S, q, N)."""
        N = self.N
        x = np.zeros((g.shape[0], self.q, N))
        if not self.moving:
            return x
        g = g[:, :N]
        if self.changes is not None:
            S = np.cumsum(g, axis=1)
            for k, jump in self.changes:
                for j in self.moving:
                    if jump[j]:
                        x[:, j, k:] += jump[j] * S[:, : N - k]
            return x
        Gf = sfft.rfft(g, n=self.n_fft, axis=1)
        for j in self.moving:
            x[:, j] = sfft.irfft(Gf * self.Uf[j], n=self.n_fft, axis=1)[:, :N]
        return x


class _Simulator:
    """The modal model's outputs on all records and their derivatives, from a few scalar responses.

    Each channel of a mode is ``c_a b_j`` times input j's response through the mode's filter
    ``1 / (q - z)``, and its derivative in the pole is the response through ``1 / (q - z)^2``.
    With every input's responses to the sequences ``z^(k-1)`` and ``(k-1) z^(k-2)`` (real and
    imaginary parts for a pair), the outputs and the whole Jacobian are products and sums of
    those: O(N) per mode and input, however many outputs. Dead times shift each
    (output, input) channel within its record.

    The records are stacked in time (the last axis of every array, so that each output's
    sequence is contiguous) and fitted as measured (``raw``) or differenced within each
    record. Each output is linear in its own parameters ``lin_cols[a]`` (output vectors,
    D row, offsets): ``model_a = theta[lin_cols[a]] @ Phi_a(theta_nonlin)``, residual ``Y - model``.
    """

    def __init__(self, lay: _Layout, dus, ys, n_fft: int, din, dout, raw: bool):
        self.lay, self.raw = lay, raw
        p, q = lay.p, lay.q
        self.responses = [_Response(du, n_fft) for du in dus]
        sizes = [du.shape[0] for du in dus]
        self.n_seq = max(sizes) + 1
        start = np.cumsum([0] + sizes)
        self.n_rows = int(start[-1])
        n_d = int(lay.d_mask.sum())
        self.n_params = lay.n_modal + n_d + (len(dus) * p if raw else 0)
        # dead times: output a sees input j's response d = din[j] + dout[a] samples late, within
        # each record (zero before): one slice copy per (output, input, record)
        d = np.asarray(din, dtype=np.int64)[None, :] + np.asarray(dout, dtype=np.int64)[:, None]   # (p, q)
        self.shifts = None
        if d.any():
            # an input that does not move in a record has no response there: nothing to copy
            self.shifts = [[(j, int(s0), int(s1), int(min(d[a, j], s1 - s0))) for j in range(q)
                            for s0, s1, resp in zip(start[:-1], start[1:], self.responses) if j in resp.moving]
                           for a in range(p)]
        # differencing within records: the difference across a record boundary is dropped
        self.keep = None if raw else np.setdiff1d(np.arange(self.n_rows - 1), start[1:-1] - 1)
        self.Y = self._domain(np.concatenate(ys, axis=0).T)              # (p, fitted rows)
        self.sizes = [n if raw else n - 1 for n in sizes]
        self.lin_cols = _linear_columns(lay, len(dus) if raw else 0)
        self.lin = np.zeros(self.n_params, bool)
        for cols in self.lin_cols:
            self.lin[cols] = True
        # the constant columns of each output: its D entries (the delayed input) and offsets
        du_seen = self._seen(np.concatenate(dus, axis=0).T[None])[:, 0]    # (p or 1, q, rows)
        self.const = []
        for a in range(p):
            cols = [du_seen[min(a, du_seen.shape[0] - 1), j] for a_, j in np.argwhere(lay.d_mask) if a_ == a]
            if raw:
                cols += [np.repeat(np.eye(len(dus))[e], sizes) for e in range(len(dus))]
            self.const.append(self._domain(np.array(cols).reshape(-1, self.n_rows)))
        real = [i for i, k in enumerate(lay.kinds) if k == "real"]
        pair = [i for i, k in enumerate(lay.kinds) if k == "pair"]
        seq = np.cumsum([0] + [2 if k == "real" else 4 for k in lay.kinds])[:-1]
        pos = np.cumsum([0] + [1 if k == "real" else 2 for k in lay.kinds])
        self.n_lin_modal = int(pos[-1])
        self.r_off = np.array([lay.offsets[i] for i in real], dtype=np.int64)
        self.p_off = np.array([lay.offsets[i] for i in pair], dtype=np.int64)
        self.r_seq, self.p_seq = seq[real], seq[pair]
        self.r_pos, self.p_pos = pos[:-1][real], pos[:-1][pair]
        # the rows of the modal block each output sees (a single-channel mode drives one output)
        width = np.diff(pos)
        self.lin_rows = [np.concatenate([pos[m] + np.arange(width[m]) for m in range(len(lay.kinds))
                                         if lay.outs[m, a]] + [np.zeros(0, np.int64)]) for a in range(p)]
        self._key: tuple | None = None
        self._cache = np.zeros(0)

    def _domain(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Stacked raw rows (last axis) -> the fitted rows."""
        return x if self.keep is None else np.diff(x, axis=-1)[..., self.keep]

    def _seen(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Responses (S, q, rows) -> (p, S, q, rows) as each output sees them (dead times applied);
        (1, S, q, rows) when there are no dead times: every output sees the same, and the products
        below broadcast over outputs instead of repeating the work p times."""
        p = self.lay.p
        if self.shifts is None:
            return x[None]
        out = np.zeros((p, *x.shape))
        for a, cuts in enumerate(self.shifts):
            for j, s0, s1, dj in cuts:
                out[a, :, j, s0 + dj: s1] = x[:, j, s0: s1 - dj]
        return out

    def _basis(self, th) -> NDArray[np.float64]:
        """The responses of the modes' sequences as the outputs see them, (p or 1, S, q, rows) as
        :meth:`_seen` gives them; cached on the poles."""
        ro, po = self.r_off, self.p_off
        key = (th[ro].tobytes(), th[po].tobytes(), th[po + 1].tobytes())
        if key == self._key:
            return self._cache
        n = self.n_seq
        k = np.arange(n - 1)
        seqs = np.zeros((2 * ro.size + 4 * po.size, n))
        if ro.size:
            zk = np.exp(-np.exp(_clamp(th[ro])))[:, None] ** k          # z^(k-1), k >= 1
            seqs[self.r_seq, 1:] = zk
            seqs[self.r_seq + 1, 2:] = k[1:] * zk[:, :-1]                            # (k-1) z^(k-2)
        if po.size:
            zk = np.exp(-np.exp(_clamp(th[po])) + 1j * th[po + 1])[:, None] ** k
            seqs[self.p_seq, 1:], seqs[self.p_seq + 1, 1:] = zk.real, zk.imag
            dz = k[1:] * zk[:, :-1]
            seqs[self.p_seq + 2, 2:], seqs[self.p_seq + 3, 2:] = dz.real, dz.imag
        X = np.concatenate([resp(seqs) for resp in self.responses], axis=-1)
        self._key, self._cache = key, self._seen(X)
        return self._cache

    def _vectors(self, th):
        p, q = self.lay.p, self.lay.q
        ro, po = self.r_off, self.p_off
        cr = th[ro[:, None] + 1 + np.arange(p)].T                                   # (p, R)
        br = th[ro[:, None] + 1 + p + np.arange(q)]                                 # (R, q)
        cp = (th[po[:, None] + 2 + np.arange(p)] + 1j * th[po[:, None] + 2 + p + np.arange(p)]).T
        bp = th[po[:, None] + 2 + 2 * p + np.arange(q)] + 1j * th[po[:, None] + 2 + 2 * p + q + np.arange(q)]
        return cr, br, cp, bp

    def linear(self, th) -> list[NDArray[np.float64]]:
        """Per output a, ``d model_a / d theta[lin_cols[a]]`` transposed: (len(lin_cols[a]), fitted rows)."""
        p = self.lay.p
        X = self._basis(th)
        _, br, _, bp = self._vectors(th)
        M = np.empty((X.shape[0], self.n_lin_modal, self.n_rows))
        if self.r_off.size:
            M[:, self.r_pos] = np.einsum("rj,arjn->arn", br, X[:, self.r_seq])
        if self.p_off.size:
            w = np.einsum("rj,arjn->arn", bp, X[:, self.p_seq] + 1j * X[:, self.p_seq + 1])
            M[:, self.p_pos] = 2 * w.real
            M[:, self.p_pos + 1] = -2 * w.imag
        M = self._domain(M)
        return [np.vstack([M[min(a, M.shape[0] - 1), self.lin_rows[a]], self.const[a]]) for a in range(p)]

    def nonlinear(self, th, cols: NDArray[np.int64]) -> NDArray[np.float64]:
        """``d model / d theta[cols]`` for modal columns ``cols`` (poles, input vectors): (len(cols), p, rows)."""
        lay, p, q = self.lay, self.lay.p, self.lay.q
        X = self._basis(th)
        cr, br, cp, bp = self._vectors(th)
        G = np.zeros((lay.n_modal, p, self.n_rows))
        ro, po = self.r_off, self.p_off
        if ro.size:
            rate = -np.exp(_clamp(th[ro]))
            G[ro] = (cr.T * (rate * np.exp(rate))[:, None])[:, :, None] * \
                np.einsum("rj,arjn->ran", br, X[:, self.r_seq + 1])
            jb = ro[:, None] + 1 + p + np.arange(q)
            if np.isin(jb, cols).any():  # single-channel modes have no free input-vector entry
                G[jb] = cr.T[:, None, :, None] * X[:, self.r_seq].transpose(1, 2, 0, 3)
        if po.size:
            rate = -np.exp(_clamp(th[po]))
            zp = np.exp(rate + 1j * th[po + 1])
            Xp = X[:, self.p_seq + 2] + 1j * X[:, self.p_seq + 3]
            dp = (cp.T * zp[:, None])[:, :, None] * np.einsum("rj,arjn->ran", bp, Xp)
            G[po] = 2 * (rate[:, None, None] * dp).real
            G[po + 1] = -2 * dp.imag
            jb = po[:, None] + 2 + 2 * p + np.arange(q)
            if np.isin(np.concatenate([jb, jb + q]), cols).any():
                cx = cp.T[:, None, :, None] * (X[:, self.p_seq] + 1j * X[:, self.p_seq + 1]).transpose(1, 2, 0, 3)
                G[jb] = 2 * cx.real
                G[jb + q] = -2 * cx.imag
        return self._domain(G[cols])

    def residuals(self, th, phis: list[NDArray[np.float64]] | None = None) -> NDArray[np.float64]:
        """``Y - model``, (p, fitted rows); ``phis`` may be :meth:`linear` at ``th``."""
        phis = self.linear(th) if phis is None else phis
        return self.Y - np.array([th[c] @ P for P, c in zip(phis, self.lin_cols)])

    def jacobian(self, th) -> NDArray[np.float64]:
        """``d residual / d theta``, (p, fitted rows, n_params)."""
        J = np.zeros((self.lay.p, self.Y.shape[1], self.n_params))
        for a, (P, c) in enumerate(zip(self.linear(th), self.lin_cols)):
            J[a][:, c] = -P.T
        modal = np.flatnonzero(~self.lin[: self.lay.n_modal])
        J[:, :, modal] = -self.nonlinear(th, modal).transpose(1, 2, 0)
        return J

    def split(self, r: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """Stacked rows (last axis) -> one array per record."""
        return np.split(r, np.cumsum(self.sizes)[:-1], axis=-1)


@dataclass(frozen=True, eq=False)
class Growth:
    """A grown starting model and how well it fits before any refinement.

    Attributes
    ----------
    model : StateSpaceModel
    residual_rms : ndarray, shape (p,)
        Root-mean-square residual per output with the new pole and every linear
        parameter solved, the other poles unchanged: an upper bound of what
        refining it reaches.
    """

    model: StateSpaceModel
    residual_rms: NDArray[np.float64]


def extend(ref: Refinement, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
           n_candidates: int = 6) -> Growth:
    """A starting model one real mode larger than ``ref.model``, for the next order's refinement.

    ERA's realization of the next order on noisy data can put its extra state on noise (a
    pair near Nyquist) and lead the refinement into a poor minimum; growing the refined
    model keeps what the data already support. The new mode drives every channel (input
    vector all ones); its pole is the best of ``n_candidates`` time constants, log-spaced
    from 2 samples to a third of the record, each judged by the weighted cost once every
    output's linear parameters are solved for it (variable projection).
    """
    return _grow(ref, experiments, tests, n_candidates, None)[None]


def extend_channels(ref: Refinement, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
                    n_candidates: int = 6) -> dict[tuple[int, int], Growth]:
    """For every channel ``(output, input)``, ``ref.model`` with one more real pole in that channel alone.

    As :func:`extend`, but the new mode is driven by one input and seen by one output (a
    transfer-function-matrix model grows this way, :func:`channel_model`).
    """
    p, q = ref._layout.p, ref._layout.q
    return _grow(ref, experiments, tests, n_candidates, [(a, j) for a in range(p) for j in range(q)])


def _grow(ref: Refinement, experiments, tests, n_candidates: int, channels) -> dict:
    """The offers of :func:`extend` (``channels`` None, key None) or :func:`extend_channels`.

    The refined model's fit is at a least-squares optimum in its linear parameters, so a
    new regressor ``x`` lowers output a's squared residual by ``(r_a . x~)^2 / |x~|^2``,
    ``x~`` being ``x`` less its projection on that output's present regressors: every
    candidate pole and channel is scored from one simulation of the model and one batch of
    candidate responses.
    """
    m = ref.model
    exps = list(experiments)
    lay, dt = ref._layout, m.dt
    p, q = lay.p, lay.q
    n_fft = sfft.next_fast_len(2 * max(e.n_samples for e in exps), real=True)
    sim = _Simulator(lay, [e.u - i.u0 for e, i in zip(exps, tests)], [np.asarray(e.y, dtype=float) for e in exps],
                     n_fft, m.input_delay, m.output_delay, ref.domain == "raw")
    th, _, bases, r = _project(sim, ref._theta)
    longest = max(e.n_samples for e in exps) * dt
    taus = np.geomspace(2 * dt, max(longest / 3, 4 * dt), n_candidates)
    k = np.arange(sim.n_seq - 1)
    seqs = np.zeros((n_candidates, sim.n_seq))
    seqs[:, 1:] = np.exp(-dt / taus)[:, None] ** k               # z^(k-1), k >= 1
    X = sim._domain(sim._seen(np.concatenate([resp(seqs) for resp in sim.responses], axis=-1)))
    sse = np.sum(r ** 2, axis=1)

    def offer(a: int, x: NDArray[np.float64]):
        """(reduction of output a's squared residual, coefficient) per candidate regressor row of x."""
        xt = x - (x @ bases[a].T) @ bases[a]
        num, den = xt @ r[a], np.einsum("cn,cn->c", xt, xt)
        ok = den > 1e-300
        return np.where(ok, num ** 2 / np.where(ok, den, 1), 0.0), np.where(ok, num / np.where(ok, den, 1), 0.0)

    def grown_model(c_best: int, c_vec, outs, ins) -> StateSpaceModel:
        # the new mode's structure is read back from its zeros: a coefficient that came out exactly
        # zero must not drop its output (the refinement solves the coefficients afresh anyway)
        c_vec = np.where(outs & (c_vec == 0), 1e-12, c_vec)
        g = _Layout(lay.kinds + ("real",), lay.offsets + (lay.n_modal,), lay.n_modal + 1 + p + q,
                    lay.d_mask, p, q, lay.n_exp, np.vstack([lay.outs, outs]), np.vstack([lay.ins, ins]))
        th_g = np.concatenate([th[: lay.n_modal], [math.log(dt / taus[c_best])], c_vec, ins.astype(float),
                               th[lay.n_modal:]])
        return _to_model(th_g, g, m)

    n_fit = r.shape[1]
    out = {}
    if channels is None:
        red, coef = zip(*(offer(a, X[min(a, X.shape[0] - 1)].sum(axis=1)) for a in range(p)))
        red, coef = np.array(red), np.array(coef)                        # (p, candidates)
        c = int(np.argmax(np.sum(red / ref.noise_std[:, None] ** 2, axis=0)))
        out[None] = Growth(grown_model(c, coef[:, c], np.ones(p, bool), np.ones(q, bool)),
                           np.sqrt(np.maximum(sse - red[:, c], 0) / n_fit))
        return out
    for a, j in channels:
        red, coef = offer(a, X[min(a, X.shape[0] - 1), :, j])
        c = int(np.argmax(red))
        rms = np.sqrt(sse / n_fit)
        rms[a] = math.sqrt(max(sse[a] - red[c], 0) / n_fit)
        outs, ins = np.arange(p) == a, np.arange(q) == j
        out[(a, j)] = Growth(grown_model(c, coef[c] * outs, outs, ins), rms)
    return out


def channel_model(model: StateSpaceModel | Sequence[StateSpaceModel],
                  orders: NDArray[np.int64]) -> StateSpaceModel:
    """The model rebuilt with poles of its own for every channel (a transfer-function matrix).

    Channel ``(a, j)`` (output a, input j) keeps its own states if it has exactly
    ``orders[a, j]`` of them already, and is otherwise reduced on its own to that many by
    DC-matched balanced truncation (fewer where the channel has fewer); the channels
    are stacked block-diagonally, each block driven by its input alone and seen by its
    output alone, and :func:`refine` keeps that structure (it reads it from the zeros).
    Given a sequence of models, output ``a``'s channels and D row come from ``model[a]``.

    Thermal and process plants are often like this: each path (valve to superheat, speed
    to power) has its own time constants, which a shared-mode model must spend extra
    states (and parameters) on.
    """
    models = [model] if isinstance(model, StateSpaceModel) else list(model)
    first = models[0]
    p, q = first.n_outputs, first.n_inputs
    source = models if len(models) == p else models * p
    orders = np.asarray(orders, dtype=np.int64).reshape(p, q)
    As, Bs, Cs = [], [], []
    D = np.array([source[a].D[a] for a in range(p)])
    for a in range(p):
        m = source[a]
        groups = coupled_groups(m.A)
        for j in range(q):
            if orders[a, j] <= 0:
                continue
            touching = [g for g in groups if np.any(m.C[a, g]) and np.any(m.B[g, j])]
            own = [g for g in touching if not np.any(np.delete(m.C[:, g], a, axis=0))
                   and not np.any(np.delete(m.B[g], j, axis=1))]
            if len(own) == len(touching) and sum(g.size for g in own) == orders[a, j]:
                blocks = [(m.A[np.ix_(g, g)], m.B[g, j], m.C[a, g]) for g in own]
            else:
                siso = StateSpaceModel(m.A, m.B[:, [j]], m.C[[a]], np.zeros((1, 1)), dt=m.dt)
                balance = _balance(siso)
                hsv = balance[0]
                # no more states than the channel has (its numerically minimal order)
                r = int(min(orders[a, j], np.sum(hsv > _MINIMAL_TOL * hsv[0]) if hsv[0] > 0 else 0))
                blocks = []
                if r:
                    Ab, Bb, Cb, _ = _balanced_parts(siso, r, True, balance)
                    blocks = [(Ab, Bb[:, 0], Cb[0])]
            for Ab, b, c in blocks:
                As.append(Ab)
                Bs.append(np.outer(b, np.arange(q) == j))
                Cs.append(np.outer(np.arange(p) == a, c))
    A = la.block_diag(*As) if As else np.zeros((0, 0))
    B = np.vstack(Bs) if Bs else np.zeros((0, q))
    C = np.hstack(Cs) if Cs else np.zeros((p, 0))
    prov = dict(first.provenance)
    prov["structure"] = "channels, orders " + str(orders.tolist())
    return first.replace(A=A, B=B, C=C, D=D, mode_indicators=(), uncertainty={}, provenance=prov)


def _project(sim: _Simulator, th: NDArray[np.float64]):
    """Each output's linear parameters solved at ``th``'s nonlinear ones.

    Returns the completed parameter vector, the outputs' ``Phi_a`` (:meth:`_Simulator.linear`),
    orthonormal bases of their row spaces, and the residuals.
    """
    th = th.copy()
    phis = sim.linear(th)
    bases = []
    for a, (Phi, cols) in enumerate(zip(phis, sim.lin_cols)):
        th[cols], basis = _least_squares_rows(Phi, sim.Y[a])
        bases.append(basis)
    return th, phis, bases, sim.residuals(th, phis)


def _inverse_normal(J: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A square root S of (J^T J)^-1 = S S^T through the QR factors of J (the condition
    number is not squared; variances ||S^T g||^2 cannot come out negative by round-off).

    A nearly unidentifiable direction (two almost equal poles with large, opposite residues)
    then gets the large variance it has, where a truncated pseudo-inverse of J^T J would drop
    it and report a falsely narrow interval. A singular J gives the pseudo-inverse and a
    basis of its null space.
    """
    P = J.shape[1]
    if P == 0:
        return np.zeros((0, 0)), np.zeros((0, 0))
    R = np.linalg.qr(J, mode="r")
    d = np.abs(np.diag(R))
    if d.min() > 1e-13 * d.max():
        return solve_triangular(R, np.eye(P)), np.zeros((P, 0))
    # singular: the data say nothing along the null directions (a mode with no output, a pole
    # at the origin); what depends on them gets no finite interval (see Refinement._interval)
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    keep = s > 1e-10 * s[0]
    return Vt[keep].T / s[keep], Vt[~keep].T


def _levenberg_marquardt(fun, jac, x0: NDArray[np.float64], *, max_nfev: int, ftol: float,
                         xtol: float) -> tuple[NDArray[np.float64], int]:
    """Minimise ``||fun(x)||^2`` by Levenberg-Marquardt (Nielsen's damping, Marquardt's scaling).

    Few parameters against many residuals: each iteration forms the small normal matrix of the
    column-scaled Jacobian and solves the damped system by Cholesky, far cheaper than the SVD of
    the whole Jacobian a general trust-region solver takes. Stops when an accepted step lowers
    the cost by less than ``ftol`` of it, the step is below ``xtol`` of ``x``, or after
    ``max_nfev`` evaluations. Returns the minimiser and the number of evaluations.
    """
    x = np.array(x0, dtype=float)
    r = fun(x)
    f = float(r @ r)
    nfev = 1
    J = jac(x)
    d = np.maximum(np.linalg.norm(J, axis=0), 1e-300)
    lam, nu = None, 2.0
    while nfev < max_nfev:
        Js = J / d                       # scaled variables: unit-norm columns
        A = Js.T @ Js
        g = Js.T @ r
        if lam is None:
            lam = 1e-3 * float(np.max(np.diag(A)))
        # LAPACK directly (Cholesky and its solve): these small systems run at every iteration, and the
        # wrappers' checks cost more than the factorizations
        L, info = la.lapack.dpotrf(A + lam * np.eye(A.shape[0]), lower=1)
        if info != 0:
            lam, nu = lam * nu, nu * 2
            continue
        step = -la.lapack.dpotrs(L, g, lower=1)[0]
        dx = step / d
        tiny = np.linalg.norm(dx) <= xtol * (np.linalg.norm(x) + xtol)
        x_new = x + dx
        r_new = fun(x_new)
        nfev += 1
        tick()
        f_new = float(r_new @ r_new)
        predicted = float(step @ (A @ step) + 2 * lam * (step @ step))
        rho = (f - f_new) / predicted if predicted > 0 and np.isfinite(f_new) else -1.0
        if rho > 0:
            small = f - f_new <= ftol * f
            x, r, f = x_new, r_new, f_new
            if small or tiny:
                break
            J = jac(x)
            d = np.maximum(d, np.linalg.norm(J, axis=0))
            lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
            nu = 2.0
        elif tiny:
            break            # not even a tiny step lowers the cost: at the minimum to rounding
        else:
            lam, nu = lam * nu, nu * 2
    return x, nfev


def _least_squares_rows(Phi: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[NDArray[np.float64],
                                                                                   NDArray[np.float64]]:
    """``argmin ||y - x @ Phi||`` for a wide ``Phi`` (k, N), and an orthonormal basis (rows) of its row space.

    Householder QR of ``Phi^T`` (backward stable, no squared condition number); an SVD with
    a rank cut where the QR shows a (nearly) dependent column, e.g. a mode without response.
    """
    k = Phi.shape[0]
    if k == 0:
        return np.zeros(0), np.zeros((0, Phi.shape[1]))
    # LAPACK directly (geqrf on the Fortran-ordered Phi^T, orgqr): this runs at every evaluation,
    # and scipy.linalg.qr's checks and wrapping cost more than the factorization of k x N
    qr, tau, _, info = la.lapack.dgeqrf(Phi.T)
    R = np.triu(qr[:k])
    d = np.abs(np.diag(R))
    if info == 0 and d.min() > 1e-10 * d.max():
        Q, _, info = la.lapack.dorgqr(qr, tau, overwrite_a=1)
        if info == 0:
            Qt = Q.T
            return la.lapack.dtrtrs(R, Qt @ y)[0], Qt
    W, sv, Vt = np.linalg.svd(Phi, full_matrices=False)
    keep = sv > sv[0] * 1e-10 if sv[0] > 0 else np.zeros(sv.size, bool)
    W, sv, Vt = W[:, keep], sv[keep], Vt[keep]
    return W @ ((Vt @ y) / sv), Vt


def _linear_columns(lay: _Layout, n_exp_offsets: int) -> list[NDArray[np.int64]]:
    """Per output, the parameters its response is linear in: output vectors, D row, offsets."""
    p, q = lay.p, lay.q
    d_idx = np.flatnonzero(lay.d_mask.ravel())      # free D entries, row-major like theta
    n_d = d_idx.size
    cols = []
    for a in range(p):
        c = []
        for kind, o, drives in zip(lay.kinds, lay.offsets, lay.outs[:, a]):
            if drives:
                c += [o + 1 + a] if kind == "real" else [o + 2 + a, o + 2 + p + a]
        c += [lay.n_modal + m for m, flat_ in enumerate(d_idx) if flat_ // q == a]
        c += [lay.n_modal + n_d + e * p + a for e in range(n_exp_offsets)]
        cols.append(np.array(c, dtype=np.int64))
    return cols


def refine(model: StateSpaceModel, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
           domain: str = "auto", markov: NDArray[np.float64] | None = None,
           max_nfev: int = 100, scale: NDArray[np.float64] | None = None,
           covariance: bool = True) -> Refinement:
    """Refine ``model`` to the minimum weighted simulation error on ``experiments``.

    Parameters
    ----------
    model : StateSpaceModel
        Initial model (from ERA), discrete, with stable non-aliased poles.
    experiments, tests : sequences
        The records and their recognised tests (operating points are starting
        values; each experiment's ``y0`` is estimated).
    domain : {"auto", "raw", "differenced"}
        Fit the measured outputs or their first differences; ``"auto"`` decides
        from the noise of ``markov`` (see :func:`noise_domain`).
    markov : ndarray, optional
        Markov parameters used to decide the domain.
    max_nfev : int
        Budget of model evaluations of the solver.
    scale : ndarray, shape (p,), optional
        Fixed residual weights (noise std per output). By default a first pass,
        weighted by each output's noise as its sample-to-sample changes show it,
        estimates them from its residuals; fixed weights make costs of different fits
        comparable.
    covariance : bool
        Compute the asymptotic covariance (default). ``False`` skips it for fits that
        only compete (order and dead-time searches); their intervals are then unknown
        (infinite, the covariance NaN).

    Returns
    -------
    Refinement
    """
    if domain not in ("auto", "raw", "differenced"):
        raise ParameterError(f"domain must be 'auto', 'raw' or 'differenced'; got {domain!r}")
    if domain == "auto":
        domain = noise_domain(markov) if markov is not None else "raw"
    exps = list(experiments)
    p = model.n_outputs
    din, dout = model.input_delay, model.output_delay
    # deviations of the inputs from each test's rest level
    dus = [e.u - i.u0 for e, i in zip(exps, tests)]
    N_max = max(e.n_samples for e in exps)
    n_fft = sfft.next_fast_len(2 * N_max, real=True)
    # D is estimated only where the data show a direct feedthrough above the noise
    if markov is not None:
        free_d = np.abs(markov[0]) > 3 * markov_noise_std(markov) + 1e-12 * np.abs(markov).max()
    else:
        free_d = np.abs(model.D) > 0
    lay, th0_modal, fixed_modal = _layout_from(model, free_d, len(exps))
    y0_init = np.array([i.y0 for i in tests])
    theta0 = np.concatenate([th0_modal, y0_init.ravel()])
    ys = [np.asarray(e.y, dtype=float) for e in exps]
    raw = domain == "raw"
    if not raw:
        theta0 = theta0[: theta0.size - len(exps) * p]  # offsets cancel in differences
    sim = _Simulator(lay, dus, ys, n_fft, din, dout, raw)
    theta_start = theta0.copy()
    free = np.ones(theta0.size, bool)
    free[: fixed_modal.size] = ~fixed_modal
    # Variable projection (Golub & Pereyra): given the poles and input vectors, the outputs are
    # linear in the output vectors, D and the offsets, and each output's share is solved exactly
    # by least squares; the solver moves only the nonlinear parameters. For sums of close
    # exponentials (thermal plants) this removes the ill-conditioned directions that make a
    # joint fit crawl, and the minimizers are those of the joint problem.
    nonlin = np.flatnonzero(free & ~sim.lin)

    fixed_scale = scale is not None
    if scale is None:
        # first-pass weights: each output's noise std from its sample-to-sample changes (robust,
        # the steps themselves are outliers to the median); equal where that shows no noise
        dY = np.diff(sim.Y, axis=1)
        est = 1.4826 * np.median(np.abs(dY - np.median(dY, axis=1, keepdims=True)), axis=1) / math.sqrt(2)
        scale = np.where(est > 0, est, 1.0)
    else:
        scale = np.asarray(scale, dtype=float)
    n_eval = 0
    for pass_ in ([1] if fixed_scale else [0, 1]):
        # the first pass (weights from the records' noise) only needs to find the basin; the
        # second, weighted by its residuals, converges
        # the linear solve at the latest nonlinear parameters, shared by fun and jac (a plain dict:
        # no class or cycle that would keep the simulator's arrays alive after the fit)
        cache: dict[str, Any] = {}

        def at(x, cache=cache):
            if cache.get("x") is None or not np.array_equal(cache["x"], x):
                th = (cache["th"] if "th" in cache else theta0).copy()
                th[nonlin] = x
                cache["th"], cache["phis"], cache["bases"], cache["r"] = _project(sim, th)
                cache["x"] = x.copy()
            return cache

        def fun(x, scale=scale):
            return (at(x)["r"] / scale[:, None]).ravel()

        def jac(x, scale=scale):
            proj = at(x)
            Ja = -sim.nonlinear(proj["th"], nonlin)              # (n_nonlin, p, rows)
            for a, Vt in enumerate(proj["bases"]):
                Ja[:, a] -= (Ja[:, a] @ Vt.T) @ Vt   # Kaufman's approximation of the projected Jacobian
            return (Ja / scale[:, None]).reshape(nonlin.size, -1).T

        budget = max_nfev if pass_ else min(10, max_nfev)
        if nonlin.size:
            # a trial step along a direction the data barely see (a mode that lost its output) can
            # overflow; a non-finite cost is no decrease and the damping rejects the step
            with np.errstate(over="ignore", invalid="ignore"):
                x_opt, nfev = _levenberg_marquardt(fun, jac, theta0[nonlin],
                                                   max_nfev=budget,
                                                   # a cost change below 0.1 of one unit of the normalised
                                                   # cost (N residuals, each ~1) is statistically nothing
                                                   ftol=min(1e-5, (0.1 if covariance else 0.5) / sim.Y.size),
                                                   xtol=1e-5)
            proj = at(x_opt)
            n_eval += nfev
            converged = nfev < budget
        else:
            proj = at(np.zeros(0))
            converged = True
        theta0, R = proj["th"], proj["r"]
        rms = np.sqrt(np.mean(R ** 2, axis=1))
        new_scale = np.where(rms > 0, rms, 1.0)
        if pass_ == 0:
            # the second pass weights each output by its own residual noise (ML for unknown variances)
            scale = new_scale
    if fixed_scale:
        new_scale = scale
    r0 = (sim.residuals(theta_start) / scale[:, None]).ravel()
    initial_cost = float(r0 @ r0)
    r_final = (R / scale[:, None]).ravel()            # the last pass's residuals at the optimum
    # covariance of theta for residuals normalised by the std they have at the optimum:
    # (J^T J)^-1 over the free parameters (fixed entries get 0)
    if covariance:
        J = (sim.jacobian(theta0) / new_scale[:, None, None]).reshape(-1, theta0.size)
        sqrt_free, null_free = _inverse_normal(J[:, free])
    else:  # unknown: every interval infinite
        sqrt_free, null_free = np.zeros((int(free.sum()), 0)), np.eye(int(free.sum()))
    cov_sqrt = np.zeros((theta0.size, sqrt_free.shape[1]))
    cov_sqrt[free] = sqrt_free
    cov = cov_sqrt @ cov_sqrt.T if covariance else np.full((theta0.size, theta0.size), np.nan)
    null = np.zeros((theta0.size, null_free.shape[1]))
    null[free] = null_free
    th = theta0
    if raw:
        y0s = th[th.size - len(exps) * p:].reshape(len(exps), p)
    else:
        # offsets cancel in differences: estimate them from the levels, given the dynamics
        levels = _Simulator(lay, dus, ys, n_fft, din, dout, raw=True)
        r_lev = levels.residuals(np.concatenate([th, np.zeros(len(exps) * p)]))
        y0s = np.array([r.mean(axis=1) for r in levels.split(r_lev)])
    prov = {**model.provenance,
            "refinement": f"output-error ({domain} records, variable projection), {n_eval} evaluations"}
    refined = _to_model(th, lay, model, y0=y0s.mean(axis=0), provenance=prov)
    return Refinement(refined, initial_cost, float(r_final @ r_final), domain, new_scale, cov, y0s,
                      n_eval, int(r_final.size), rms, converged, th, lay, null, cov_sqrt)
