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

    h[k] = D + sum over real modes  c b^T z^(k-1)  + sum over pairs 2 Re(c b^T z^(k-1)).

The scale ambiguity between ``c`` and ``b`` leaves the Jacobian rank-deficient
in one direction per mode; the least-squares solver copes, and covariances are
taken with a pseudo-inverse, which is exact for the identifiable quantities
reported (time constants, frequencies, damping, DC gains, step responses).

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
from numpy.typing import NDArray
from scipy import fft as sfft
from scipy.linalg import solve_triangular
from scipy.optimize import least_squares

from .data import Experiment, TestInfo
from .exceptions import ParameterError
from .markov import markov_noise_std, tail_residual
from .models import StateSpaceModel

__all__ = ["Refinement", "refine", "extend", "noise_domain"]

Z95 = 1.959963984540054


@dataclass(frozen=True)
class _Layout:
    """Where each mode's parameters sit in the parameter vector."""
    kinds: tuple[str, ...]      # "real" or "pair" per mode
    offsets: tuple[int, ...]    # start of each mode's block
    n_modal: int                # parameters of the modes
    d_mask: NDArray[np.bool_]   # which D entries are free
    p: int
    q: int
    n_exp: int

    @property
    def n_params(self) -> int:
        return self.n_modal + int(self.d_mask.sum()) + self.n_exp * self.p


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
        Residual standard deviation per output, in the fitted domain.
    covariance : ndarray
        Asymptotic covariance of the parameter vector.
    y0 : ndarray, shape (n_experiments, p)
        Estimated operating-point outputs of each experiment.
    n_iterations : int
    n_residuals : int
        Number of fitted residuals (samples x outputs).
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
        return self._interval(lambda th: np.array([dt / math.exp(_clamp(th[lay.offsets[i]]))
                                                   for i in idx]))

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
        return val[:, 0], half[:, 0], val[:, 1], half[:, 1]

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
            "frequencies_hz": f.tolist(), "frequencies_ci95_hz": fh.tolist(),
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


def _layout_from(model: StateSpaceModel, free_d: NDArray[np.bool_], n_exp: int):
    lam, Psi = np.linalg.eig(model.A)
    Bm = np.linalg.solve(Psi, model.B)
    Cm = model.C @ Psi
    p, q = model.n_outputs, model.n_inputs
    order = np.argsort(-np.abs(lam))
    kinds, offsets, theta, done = [], [], [], set()
    pos = 0
    for i in order:
        if i in done:
            continue
        z = lam[i]
        done.add(i)
        if abs(z.imag) > 1e-9 * max(1, abs(z)):
            j = next(k for k in order if k not in done and abs(lam[k] - np.conj(z)) < 1e-6 * max(1, abs(z)))
            done.add(j)
            if z.imag < 0:
                i, z = j, lam[j]
            s = np.log(z)
            r = math.log(max(-s.real, 1e-4))  # unstable pairs start just inside the unit circle
            c, b = _balanced(Cm[:, i], Bm[i])
            theta += [r, s.imag, *c.real, *c.imag, *b.real, *b.imag]
            kinds.append("pair")
            offsets.append(pos)
            pos += 2 + 2 * p + 2 * q
        else:
            # an unstable or aliased ERA pole (noise) starts inside the stable, non-aliased range:
            # the parameterization keeps it there and the fit decides where it goes
            zr = float(np.clip(abs(z.real), 1e-3, 1 - 1e-4))
            r = math.log(-math.log(zr))
            c, b = _balanced(Cm[:, i].real, Bm[i].real)
            theta += [r, *c, *b]
            kinds.append("real")
            offsets.append(pos)
            pos += 1 + p + q
    theta += list(model.D[free_d])
    lay = _Layout(tuple(kinds), tuple(offsets), pos, free_d, p, q, n_exp)
    theta = np.array(theta, dtype=float)
    # c b^T is invariant under c -> a c, b -> b / a: fix the largest entry of each b
    fixed = np.zeros(theta.size, bool)
    for kind, o in zip(kinds, offsets):
        if kind == "real":
            jb = o + 1 + p
            fixed[jb + int(np.argmax(np.abs(theta[jb: jb + q])))] = True
        else:
            jb = o + 2 + 2 * p
            mag = np.hypot(theta[jb: jb + q], theta[jb + q: jb + 2 * q])
            j = int(np.argmax(mag))
            fixed[jb + j] = fixed[jb + q + j] = True
    return lay, theta, fixed


def _clamp(r: float) -> float:
    """The pole parameter's usable range: above 6 the pole is at the origin for all purposes,
    below -30 it is an integrator for all purposes (tau = 1e13 samples) but still 1 - z > 0."""
    return min(max(r, -30.0), 6.0)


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


def _markov_jacobian(th: NDArray[np.float64], lay: _Layout, n: int) -> NDArray[np.float64]:
    """d h / d theta for the modal and D parameters, shape (n_modal + n_D, n, p, q)."""
    p, q = lay.p, lay.q
    nd = int(lay.d_mask.sum())
    J = np.zeros((lay.n_modal + nd, n, p, q))
    k = np.arange(n - 1)
    eye_p, eye_q = np.eye(p), np.eye(q)
    for (kind, z, c, b), o in zip(_modes(th, lay), lay.offsets):
        zk = z ** k
        R = np.outer(c, b)
        rate = -math.exp(_clamp(th[o]))  # dz/dr = rate z
        if kind == "real":
            J[o, 1:] = (k * zk * rate)[:, None, None] * R[None]
            J[o + 1: o + 1 + p, 1:] = zk[None, :, None, None] * (eye_p[:, :, None] * b[None, None, :])[:, None]
            J[o + 1 + p: o + 1 + p + q, 1:] = zk[None, :, None, None] * (c[None, :, None] * eye_q[:, None, :])[:, None]
        else:
            kz = k * zk
            J[o, 1:] = 2 * np.real((kz * rate)[:, None, None] * R[None])
            J[o + 1, 1:] = 2 * np.real((1j * kz)[:, None, None] * R[None])
            dc = eye_p[:, :, None] * b[None, None, :]          # (p, p, q): d(c b^T)/dc_a
            db = c[None, :, None] * eye_q[:, None, :]          # (q, p, q)
            base = o + 2
            J[base: base + p, 1:] = 2 * np.real(zk[None, :, None, None] * dc[:, None])
            J[base + p: base + 2 * p, 1:] = 2 * np.real(1j * zk[None, :, None, None] * dc[:, None])
            base += 2 * p
            J[base: base + q, 1:] = 2 * np.real(zk[None, :, None, None] * db[:, None])
            J[base + q: base + 2 * q, 1:] = 2 * np.real(1j * zk[None, :, None, None] * db[:, None])
    idx = np.argwhere(lay.d_mask)
    for m, (a, b_) in enumerate(idx):
        J[lay.n_modal + m, 0, a, b_] = 1.0
    return J


def _dc_gain(th, lay):
    G = _D(th, lay).astype(complex)
    for kind, z, c, b in _modes(th, lay):
        R = np.outer(c, b) / (1 - z)
        G = G + (R if kind == "real" else 2 * R.real)
    return G.real


def _to_model(th, lay, template: StateSpaceModel) -> StateSpaceModel:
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
    from scipy.linalg import block_diag
    A = block_diag(*blocks_A)
    return template.replace(A=A, B=np.vstack(Bs), C=np.hstack(Cs), D=_D(th, lay))


class _Response:
    """The zero-state response of one record's input deviations, for any batch of Markov sequences.

    Piecewise-constant inputs with few changes (step tests, staircases) are a sum of
    shifted, scaled step responses: ``y[k] = sum_c S[k - k_c] du_c`` with ``S`` the cumulative
    Markov sequence, O(N) per change and exact. Anything else goes through one FFT convolution.
    """

    # a change costs about one pass over the sequence; an FFT convolution about a dozen
    MAX_CHANGES = 12

    def __init__(self, du: NDArray[np.float64], n_fft: int):
        self.N, self.q = du.shape
        jumps = np.diff(du, axis=0, prepend=np.zeros((1, self.q)))
        at = np.flatnonzero(np.any(jumps != 0, axis=1))
        self.changes = [(int(k), jumps[k]) for k in at] if at.size <= self.MAX_CHANGES else None
        self.n_fft = n_fft
        self.moving = [j for j in range(self.q) if np.any(du[:, j])]
        if self.changes is None:
            self.Uf = sfft.rfft(du, n=n_fft, axis=0)     # (F, q)

    def __call__(self, h: NDArray[np.float64]) -> NDArray[np.float64]:
        """h of shape (..., n >= N, p, q) -> responses (..., N, p)."""
        N = self.N
        lead = h.shape[:-3]
        if not self.moving:
            return np.zeros((*lead, N, h.shape[-2]))
        h = h[..., :N, :, :]
        if self.changes is not None:
            y = np.zeros((*lead, N, h.shape[-2]))
            for j in self.moving:
                S = np.cumsum(h[..., j], axis=-2)         # step response of input j, (..., N, p)
                for k, jump in self.changes:
                    if jump[j]:
                        y[..., k:, :] += jump[j] * S[..., : N - k, :]
            return y
        Hf = sfft.rfft(h, n=self.n_fft, axis=-3)           # (..., F, p, q)
        Yf = sum(Hf[..., j] * self.Uf[:, j, None] for j in self.moving)
        return sfft.irfft(Yf, n=self.n_fft, axis=-2)[..., :N, :]


def extend(ref: Refinement, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
           markov: NDArray[np.float64] | None = None, n_candidates: int = 6) -> StateSpaceModel:
    """A starting model one real mode larger than ``ref.model``, for the next order's refinement.

    ERA's realization of the next order on noisy data can put its extra state on noise (a
    pair near Nyquist) and lead the refinement into a poor minimum; growing the refined
    model keeps what the data already support. The new pole is the best of
    ``n_candidates`` time constants, log-spaced from 2 samples to a third of the record,
    each judged by the cost after its output vector is solved (variable projection).
    """
    m = ref.model
    exps = list(experiments)
    dt = m.dt
    longest = max(e.n_samples for e in exps) * dt
    taus = np.geomspace(2 * dt, max(longest / 3, 4 * dt), n_candidates)
    b_new = np.ones((1, m.n_inputs))
    best, best_cost = None, np.inf
    for tau in taus:
        z = math.exp(-dt / tau)
        trial = m.replace(A=np.block([[m.A, np.zeros((m.n_states, 1))], [np.zeros((1, m.n_states)), np.array([[z]])]]),
                          B=np.vstack([m.B, b_new]), C=np.hstack([m.C, np.zeros((m.n_outputs, 1))]))
        cost = refine(trial, exps, tests, domain=ref.domain, markov=markov, scale=ref.noise_std, max_nfev=1).cost
        if cost < best_cost:
            best, best_cost = trial, cost
    return best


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


def _linear_columns(lay: _Layout, n_exp_offsets: int) -> list[NDArray[np.int64]]:
    """Per output, the parameters its response is linear in: output vectors, D row, offsets."""
    p, q = lay.p, lay.q
    d_idx = np.flatnonzero(lay.d_mask.ravel())      # free D entries, row-major like theta
    n_d = d_idx.size
    cols = []
    for a in range(p):
        c = []
        for kind, o in zip(lay.kinds, lay.offsets):
            c += [o + 1 + a] if kind == "real" else [o + 2 + a, o + 2 + p + a]
        c += [lay.n_modal + m for m, flat_ in enumerate(d_idx) if flat_ // q == a]
        c += [lay.n_modal + n_d + e * p + a for e in range(n_exp_offsets)]
        cols.append(np.array(c, dtype=np.int64))
    return cols


def refine(model: StateSpaceModel, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
           domain: str = "auto", markov: NDArray[np.float64] | None = None,
           max_nfev: int = 100, scale: NDArray[np.float64] | None = None) -> Refinement:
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
        Fixed residual weights (noise std per output). By default a first pass with
        equal weights estimates them; fixed weights make costs of different fits
        comparable.

    Returns
    -------
    Refinement
    """
    if domain not in ("auto", "raw", "differenced"):
        raise ParameterError(f"domain must be 'auto', 'raw' or 'differenced'; got {domain!r}")
    if domain == "auto":
        domain = noise_domain(markov) if markov is not None else "raw"
    exps = list(experiments)
    p, q, dt = model.n_outputs, model.n_inputs, model.dt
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
    dmax = int(max(din.max(initial=0) + dout.max(initial=0), 0))
    nh = N_max + dmax

    raw = domain == "raw"
    n_y0 = len(exps) * p if raw else 0
    if not raw:
        theta0 = theta0[: theta0.size - len(exps) * p]  # offsets cancel in differences

    def shift(h):
        # delays move every channel's sequence right; works on (..., n, p, q)
        if not (din.any() or dout.any()):
            return h
        out = np.zeros_like(h)
        for a in range(p):
            for b in range(q):
                d = int(dout[a] + din[b])
                out[..., d:, a, b] = h[..., : h.shape[-3] - d, a, b]
        return out

    def y0_of(th):
        return th[th.size - n_y0:].reshape(len(exps), p) if raw else y0_init

    responses = [_Response(du, n_fft) for du in dus]

    def fun_raw(th):
        h = shift(_markov(th, lay, nh, dt))
        out = []
        for resp, y0, y in zip(responses, y0_of(th), ys):
            r = y - y0 - resp(h)
            out.append(r if raw else np.diff(r, axis=0))
        return out

    def jac_raw(th):
        Jh = shift(_markov_jacobian(th, lay, nh))        # (P, nh, p, q)
        blocks = []
        for e, (resp, y) in enumerate(zip(responses, ys)):
            G = -resp(Jh)                                 # (P, N, p)
            if raw:
                Gy = np.zeros((n_y0, y.shape[0], p))
                for a in range(p):
                    Gy[e * p + a, :, a] = -1.0
                G = np.concatenate([G, Gy], axis=0)
            else:
                G = np.diff(G, axis=1)
            blocks.append(G)
        return blocks

    def flat(blocks_r, scale):
        return np.concatenate([(r / scale).ravel() for r in blocks_r])

    def flat_jac(blocks_j, scale):
        # rows ordered like flat(): sample-major, then output
        return np.concatenate([(G / scale[None, None, :]).reshape(G.shape[0], -1).T for G in blocks_j], axis=0)

    theta_start = theta0.copy()
    free = np.ones(theta0.size, bool)
    free[: fixed_modal.size] = ~fixed_modal
    # Variable projection (Golub & Pereyra): given the poles and input vectors, the outputs are
    # linear in the output vectors, D and the offsets, and each output's share is solved exactly
    # by least squares; the solver moves only the nonlinear parameters. For sums of close
    # exponentials (thermal plants) this removes the ill-conditioned directions that make a
    # joint fit crawl, and the minimizers are those of the joint problem.
    lin_cols = _linear_columns(lay, n_y0 // p if raw else 0)
    lin = np.zeros(theta0.size, bool)
    for cols in lin_cols:
        lin[cols] = True
    nonlin = free & ~lin
    sizes = [y.shape[0] - (0 if raw else 1) for y in ys]
    starts = np.cumsum([0] + [n * p for n in sizes[:-1]])
    out_rows = [np.concatenate([s0 + np.arange(n) * p + a for s0, n in zip(starts, sizes)]) for a in range(p)]

    class _Projection:
        """The linear solve at one set of nonlinear parameters (cached between fun and jac)."""

        def __init__(self, x, th_prev, scale, Y):
            th = th_prev.copy()
            th[nonlin] = x
            J = flat_jac(jac_raw(th), scale)
            self.bases = []
            for rows, cols in zip(out_rows, lin_cols):
                Phi = -J[np.ix_(rows, cols)]
                U, sv, Vt = np.linalg.svd(Phi, full_matrices=False)
                keep = sv > sv[0] * 1e-10 if sv.size and sv[0] > 0 else np.zeros(sv.size, bool)
                U, sv, Vt = U[:, keep], sv[keep], Vt[keep]
                th[cols] = Vt.T @ ((U.T @ Y[rows]) / sv)
                self.bases.append(U)
            self.x, self.th = x.copy(), th

    fixed_scale = scale is not None
    scale = np.ones(p) if scale is None else np.asarray(scale, dtype=float)
    n_eval = 0
    for pass_ in ([1] if fixed_scale else [0, 1]):
        # the first pass (equal weights) only needs to find the basin; the second converges
        zero = theta0.copy()
        zero[lin] = 0.0
        Y = flat(fun_raw(zero), scale)          # the measured records (deviations), as fitted
        cache: dict[str, _Projection] = {}

        def at(x, scale=scale, Y=Y, cache=cache):
            if "p" not in cache or not np.array_equal(cache["p"].x, x):
                cache["p"] = _Projection(x, cache["p"].th if "p" in cache else theta0, scale, Y)
            return cache["p"]

        def fun(x, scale=scale):
            return flat(fun_raw(at(x).th), scale)

        def jac(x, scale=scale):
            proj = at(x)
            Ja = flat_jac(jac_raw(proj.th), scale)[:, nonlin]
            for rows, U in zip(out_rows, proj.bases):
                Ja[rows] -= U @ (U.T @ Ja[rows])   # Kaufman's approximation of the projected Jacobian
            return Ja

        if nonlin.any():
            sol = least_squares(fun, theta0[nonlin], jac=jac, method="trf", x_scale="jac",
                                max_nfev=max_nfev if pass_ else max(10, max_nfev // 4),
                                # a relative cost change of 1e-7 is far below one unit of the
                                # normalised cost (N residuals): statistically converged
                                xtol=1e-7, ftol=1e-7, gtol=1e-8)
            theta0 = at(sol.x).th
            n_eval += int(sol.nfev)
        else:
            theta0 = at(np.zeros(0)).th
        blocks = fun_raw(theta0)
        R = np.vstack(blocks)
        new_scale = np.sqrt(np.mean(R ** 2, axis=0))
        new_scale = np.where(new_scale > 0, new_scale, 1.0)
        if pass_ == 0:
            # the second pass weights each output by its own residual noise (ML for unknown variances)
            scale = new_scale
    if fixed_scale:
        new_scale = scale
    r0 = flat(fun_raw(theta_start), scale)
    initial_cost = float(r0 @ r0)
    r_final = flat(blocks, scale)            # the last pass's residuals at the optimum
    # covariance of theta for residuals normalised by the std they have at the optimum:
    # (J^T J)^-1 over the free parameters (fixed entries get 0)
    J = flat_jac(jac_raw(theta0), new_scale)
    sqrt_free, null_free = _inverse_normal(J[:, free])
    cov_sqrt = np.zeros((theta0.size, sqrt_free.shape[1]))
    cov_sqrt[free] = sqrt_free
    cov = cov_sqrt @ cov_sqrt.T
    null = np.zeros((theta0.size, null_free.shape[1]))
    null[free] = null_free
    th = theta0
    y0s = y0_of(th)
    if not raw:
        # offsets cancel in differences: estimate them from the levels, given the dynamics
        h = shift(_markov(th, lay, nh, dt))
        y0s = np.array([(y - resp(h)).mean(axis=0) for resp, y in zip(responses, ys)])
    refined = _to_model(th, lay, model).replace(y0=y0s.mean(axis=0))
    prov = dict(refined.provenance)
    prov.update({"refinement": f"output-error ({domain} records, variable projection), {n_eval} evaluations"})
    refined = refined.replace(provenance=prov, mode_indicators=model.mode_indicators)
    return Refinement(refined, initial_cost, float(r_final @ r_final), domain, new_scale, cov, y0s,
                      n_eval, int(r_final.size), th, lay, null, cov_sqrt)
