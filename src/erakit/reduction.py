"""Model reduction with proven error bounds, and the H-infinity norm that checks them.

Three methods, each done in the model's own domain (discrete models stay discrete,
at their own ``dt``; python-control's ``balred`` silently returns a continuous model
for a discrete one):

``"balanced"``
    Square-root balanced truncation. A priori
    ``sigma_(r+1) <= ||G - G_r||_inf <= 2 (sigma_(r+1) + ... + sigma_n)``.
``"dc-matched"``
    Balanced singular perturbation (residualization of the weak balanced states):
    same bound, and the DC gain of ``G_r`` equals that of ``G``.
``"modal"``
    Keep the ``r`` modes (a complex pair counts two) with the largest H-infinity
    norm of their own term; the bound is the sum of the discarded terms' norms
    (triangle inequality), and ``sigma_(r+1)`` still bounds the error from below.

Dead times are not states: they are kept as they are, and since a dead time is an
all-pass factor, ``||G - G_r||_inf`` is the same with or without them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
from numpy.typing import NDArray

from ._validation import check_choice, check_int
from .exceptions import ModelError
from .models import StateSpaceModel, coupled_groups

__all__ = ["HinfNorm", "Reduction", "REDUCTION_METHODS", "channel_model", "hankel_singular_values", "hinf_norm",
           "reduce", "truncate_balanced"]

#: Values of ``method`` accepted by :func:`reduce`.
REDUCTION_METHODS = ("balanced", "dc-matched", "modal")

# Balanced states weaker than this (relative to sigma_1) are numerically uncontrollable
# or unobservable; balancing them would divide by ~0.
_MINIMAL_TOL = 1e-12


def _require_stable(model: StateSpaceModel, what: str) -> None:
    if not model.is_stable():
        rho = np.max(np.abs(model.poles())) if model.is_discrete else np.max(model.poles().real)
        where = f"max |z| = {rho:.6g}" if model.is_discrete else f"max Re(s) = {rho:.6g}"
        raise ModelError(f"{what} needs a stable model; this one has a pole on or outside the stability "
                         f"boundary ({where}). Remove the unstable modes (identify a lower order) first.")


def _smith_factor(A: NDArray[np.float64], B: NDArray[np.float64]) -> NDArray[np.float64]:
    """L with ``L L^T = sum_k A^k B B^T A^kT`` (the discrete Gramian, A stable), by the squared Smith
    iteration on the factor itself: ``Z <- [Z, A Z]``, ``A <- A^2``, Z compressed by an SVD at each
    step. The Gramian is never formed, so its small directions keep their own relative accuracy
    (forming it first loses everything below 1e-16 of its largest eigenvalue: a model with a nearly
    uncontrollable or unobservable state then balances wrongly and breaks the error bound)."""
    n = A.shape[0]
    Z, Ak = B.copy(), A.copy()
    for _ in range(64):                       # 2^64 terms: far beyond any stable pole's decay
        AZ = Ak @ Z
        if not np.any(AZ) or np.linalg.norm(AZ) <= 1e-17 * np.linalg.norm(Z):
            break
        U, sv, _ = np.linalg.svd(np.hstack([Z, AZ]), full_matrices=False)
        Z = U[:, :n] * sv[:n]
        Ak = Ak @ Ak
    return Z


def _gramian_factors(model: StateSpaceModel) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Factors ``Lp, Lq`` of the controllability and observability Gramians (``P = Lp Lp^T``,
    ``Q = Lq Lq^T``) of the model's own domain. A continuous model goes through the Cayley
    transform, which leaves both Gramians unchanged."""
    A, B, C = model.A, model.B, model.C
    if not model.is_discrete:
        lam = np.abs(np.linalg.eigvals(A))
        a = float(np.sqrt(lam.max() * lam.min())) if lam.min() > 0 else float(max(lam.max(), 1.0))
        inv = np.linalg.inv(a * np.eye(A.shape[0]) - A)
        A, B, C = (a * np.eye(A.shape[0]) + A) @ inv, np.sqrt(2 * a) * inv @ B, np.sqrt(2 * a) * C @ inv
    return _smith_factor(A, B), _smith_factor(A.T, C.T)


def _balance(model: StateSpaceModel):
    """Hankel singular values and the square-root balancing projections (n x k each)."""
    Lp, Lq = _gramian_factors(model)
    U, s, Vt = np.linalg.svd(Lq.T @ Lp)
    n = s.size
    if n and s[-1] > _MINIMAL_TOL * s[0]:
        # once more in this pass's balanced basis: the Gramians are nearly diagonal there, so the
        # iteration's rounding is relative to each value, not to the largest (on an ill-conditioned
        # realization the first pass is off by up to 1e-5 in its weak values, and a tight bound breaks)
        root = np.sqrt(s)
        T = Lp @ Vt.T / root
        if np.linalg.cond(T) < 1e10:     # a nearly non-minimal model: its first pass is as good as any
            Ti = np.linalg.inv(T)
            Lp2, Lq2 = _gramian_factors(model.replace(A=Ti @ model.A @ T, B=Ti @ model.B, C=model.C @ T))
            U, s, Vt = np.linalg.svd(Lq2.T @ Lp2)
            Lp, Lq = T @ Lp2, Ti.T @ Lq2
    return s, Lp, Lq, U, Vt


def hankel_singular_values(model: StateSpaceModel) -> NDArray[np.float64]:
    """Hankel singular values of a stable model, largest first.

    The square roots of the eigenvalues of the product of the controllability and
    observability Gramians, from the Lyapunov equation of the model's own domain
    (discrete or continuous). Dead times do not change them.

    Examples
    --------
    >>> from erakit.benchmark import cooling_plant
    >>> from erakit.reduction import hankel_singular_values
    >>> [float(f"{s:.4g}") for s in hankel_singular_values(cooling_plant(dt=1.0))]
    [46.22, 34.57, 6.429, 0.8461, 0.01601, 0.004925]
    """
    _require_stable(model, "Hankel singular values")
    if model.n_states == 0:
        return np.zeros(0)
    return _balance(model)[0]


@dataclass(frozen=True)
class HinfNorm:
    """The H-infinity norm of a stable model and the frequency where it peaks.

    Attributes
    ----------
    value : float
        ``max_w sigma_max(G(e^{jw dt}))`` (discrete) or ``max_w sigma_max(G(jw))``.
    frequency_hz : float
        Where the peak is (``inf`` if it is only approached at high frequency of a
        continuous model).
    """

    value: float
    frequency_hz: float

    def __float__(self) -> float:
        return self.value


def _sigma_max(A, B, C, D, s: complex) -> float:
    n = A.shape[0]
    G = D + (C @ np.linalg.solve(s * np.eye(n) - A, B) if n else 0)
    return float(np.linalg.norm(G, 2))


def _hinf_continuous(A, B, C, D, tol: float) -> tuple[float, float]:
    """Bruinsma & Steinbuch (1990): level-set iteration on the Hamiltonian, cross-checked on a grid."""
    n = A.shape[0]
    sig_d = float(np.linalg.norm(D, 2)) if D.size else 0.0
    if n == 0 or not np.any(B) or not np.any(C):
        return sig_d, np.inf
    lam = np.linalg.eigvals(A)
    mag = np.abs(lam)
    w_cand = np.concatenate([[0.0], mag, np.abs(lam.imag),
                             np.geomspace(max(mag.min(), 1e-12) / 100, mag.max() * 100, 400)])
    vals = [_sigma_max(A, B, C, D, 1j * w) for w in w_cand]
    k = int(np.argmax(vals))
    gamma, w_peak = vals[k], w_cand[k]
    if sig_d > gamma:
        gamma, w_peak = sig_d, np.inf
    if gamma == 0:
        return 0.0, 0.0
    p, q = D.shape
    for _ in range(60):
        g = (1 + 2 * tol) * gamma
        R = D.T @ D - g * g * np.eye(q)
        S = D @ D.T - g * g * np.eye(p)
        Ri = np.linalg.inv(R)
        H = np.block([[A - B @ Ri @ D.T @ C, -g * B @ Ri @ B.T],
                      [g * C.T @ np.linalg.solve(S, C), -A.T + C.T @ D @ Ri @ B.T]])
        ev = np.linalg.eigvals(H)
        scale = max(1.0, float(np.max(np.abs(ev))))
        w_im = np.sort(ev.imag[(np.abs(ev.real) < 1e-7 * scale) & (ev.imag >= 0)])
        if w_im.size < 2:
            break
        mids = (w_im[:-1] + w_im[1:]) / 2
        mvals = [_sigma_max(A, B, C, D, 1j * w) for w in mids]
        k = int(np.argmax(mvals))
        if mvals[k] <= gamma:
            break
        gamma, w_peak = mvals[k], mids[k]
    return gamma, w_peak


def hinf_norm(model: StateSpaceModel, *, tol: float = 1e-10) -> HinfNorm:
    """H-infinity norm of a stable model, in its own domain.

    Continuous models by the Hamiltonian level-set method of Bruinsma & Steinbuch;
    discrete models through the bilinear map ``z = (1 + s) / (1 - s)``, which keeps
    the norm, and back. Dead times (all-pass) do not change it.

    Examples
    --------
    >>> from erakit import StateSpaceModel
    >>> from erakit.reduction import hinf_norm
    >>> round(hinf_norm(StateSpaceModel([[0.5]], [[1.0]], [[1.0]], [[0.0]], dt=1.0)).value, 12)
    2.0
    """
    _require_stable(model, "the H-infinity norm")
    A, B, C, D = model.A, model.B, model.C, model.D
    if not model.is_discrete:
        g, w = _hinf_continuous(A, B, C, D, tol)
        return HinfNorm(g, w / (2 * np.pi))
    n = A.shape[0]
    if n == 0:
        return HinfNorm(float(np.linalg.norm(D, 2)), 0.0)
    M = np.linalg.inv(A + np.eye(n))
    g, w = _hinf_continuous(M @ (A - np.eye(n)), np.sqrt(2) * M @ B, np.sqrt(2) * C @ M, D - C @ M @ B, tol)
    wd = 2 * np.arctan(w) / model.dt if np.isfinite(w) else np.pi / model.dt
    # the value at the peak from the model's own matrices: the bilinear map's rounding (the inverse of
    # A + I) is not the model's, and at a sharp resonance it moves the mapped value by a few 1e-9
    g = max(g, _sigma_max(A, B, C, D, np.exp(1j * wd * model.dt)))
    return HinfNorm(g, wd / (2 * np.pi))


@dataclass(frozen=True, eq=False)
class Reduction:
    """A reduced model and what is proven and measured about its error.

    Attributes
    ----------
    model : StateSpaceModel
        The reduced model (same domain, ``dt``, signals, operating point, dead times).
    method : str
    full_order : int
    hankel_singular_values : ndarray
        Of the full model.
    lower_bound : float
        ``sigma_(r+1)``: no model of order r does better in H-infinity norm.
    error_bound : float
        The a-priori upper bound on ``||G - G_r||_inf`` (see the module text).
    hinf_error : HinfNorm
        The actual ``||G - G_r||_inf``, computed.
    """

    model: StateSpaceModel
    method: str
    full_order: int
    hankel_singular_values: NDArray[np.float64]
    lower_bound: float
    error_bound: float
    hinf_error: HinfNorm

    @property
    def order(self) -> int:
        return self.model.n_states

    def __str__(self) -> str:
        return (f"{self.method} reduction {self.full_order} -> {self.order} states: "
                f"||G - Gr||_inf = {self.hinf_error.value:.4g} (at {self.hinf_error.frequency_hz:.3g} Hz); "
                f"bounds {self.lower_bound:.4g} <= error <= {self.error_bound:.4g}")

    def to_dict(self) -> dict:
        return {"method": self.method, "full_order": self.full_order, "order": self.order,
                "hankel_singular_values": self.hankel_singular_values.tolist(),
                "lower_bound": self.lower_bound, "error_bound": self.error_bound,
                "hinf_error": self.hinf_error.value, "hinf_error_frequency_hz": self.hinf_error.frequency_hz}


def _delay_free(model: StateSpaceModel) -> StateSpaceModel:
    return model.replace(input_delay_s=None, output_delay_s=None)


def error_system(G: StateSpaceModel, Gr: StateSpaceModel) -> StateSpaceModel:
    """``G - Gr`` as one state-space model (same domain and dt; dead times must agree)."""
    if (G.dt != Gr.dt or G.D.shape != Gr.D.shape or not np.allclose(G.input_delay_s, Gr.input_delay_s)
            or not np.allclose(G.output_delay_s, Gr.output_delay_s)):
        raise ModelError("the two models must share dt, signal counts and dead times to be compared")
    return StateSpaceModel(la.block_diag(G.A, Gr.A), np.vstack([G.B, Gr.B]), np.hstack([G.C, -Gr.C]),
                           G.D - Gr.D, dt=G.dt)


def _balanced_parts(model: StateSpaceModel, r: int, residualize: bool, balance):
    s, Lp, Lq, U, Vt = balance
    k = int(np.sum(s > _MINIMAL_TOL * s[0])) if s.size and s[0] > 0 else 0
    if r > k:
        raise ModelError(f"order {r} exceeds the model's numerically minimal order {k} (Hankel singular "
                         f"values {np.array2string(s, precision=3)}); nothing to reduce")
    k = k if residualize else r
    root = np.sqrt(s[:k])
    Tr = Lp @ Vt[:k].T / root
    Tl = Lq @ U[:, :k] / root
    A, B, C, D = Tl.T @ model.A @ Tr, Tl.T @ model.B, model.C @ Tr, model.D.copy()
    if residualize and r < k:
        A11, A12, A21, A22 = A[:r, :r], A[:r, r:], A[r:, :r], A[r:, r:]
        B1, B2, C1, C2 = B[:r], B[r:], C[:, :r], C[:, r:]
        # steady state of the weak states: x2 = M (A21 x1 + B2 u), discrete (I - A22) or continuous (-A22)
        M = np.linalg.inv(np.eye(k - r) - A22) if model.is_discrete else np.linalg.inv(-A22)
        A, B = A11 + A12 @ M @ A21, B1 + A12 @ M @ B2
        C, D = C1 + C2 @ M @ A21, D + C2 @ M @ B2
    return A[:r, :r], B[:r], C[:, :r], D


def truncate_balanced(model: StateSpaceModel, order: int, *, dc_matched: bool = False) -> StateSpaceModel:
    """``model`` reduced to at most ``order`` states by balanced truncation, without bounds or norms.

    Never more states than the model's numerically minimal order (Hankel singular values
    above ``1e-12 sigma_1``); ``dc_matched`` residualizes the weak states (the DC gain is
    kept). The building block of :func:`reduce`, for callers that need the reduced model alone
    (e.g. one channel of a model, :func:`channel_model`). Dead times are kept.

    Examples
    --------
    >>> from erakit.benchmark import cooling_plant
    >>> from erakit.reduction import truncate_balanced
    >>> truncate_balanced(cooling_plant(dt=1.0), 3, dc_matched=True).n_states
    3
    """
    _require_stable(model, "balanced truncation")
    order = check_int(order, "order", minimum=0)
    if model.n_states == 0:
        return model
    balance = _balance(model)
    hsv = balance[0]
    r = int(min(order, np.sum(hsv > _MINIMAL_TOL * hsv[0]) if hsv[0] > 0 else 0))
    if r == 0:
        return model.replace(A=np.zeros((0, 0)), B=np.zeros((0, model.n_inputs)), C=np.zeros((model.n_outputs, 0)),
                             hankel_singular_values=None, mode_indicators=())
    A, B, C, D = _balanced_parts(model, r, dc_matched, balance)
    return model.replace(A=A, B=B, C=C, D=D, hankel_singular_values=hsv[:r], mode_indicators=())


def _modal_parts(model: StateSpaceModel, r: int):
    lam, V = np.linalg.eig(model.A)
    if np.linalg.cond(V) > 1e10:
        raise ModelError("modal truncation needs distinct modes; this model's eigenvectors are nearly "
                         "dependent (repeated poles). Use method='balanced' instead.")
    cols, blocks, used = [], [], np.zeros(lam.size, bool)
    for i, z in enumerate(lam):
        if used[i]:
            continue
        used[i] = True
        if abs(z.imag) <= 1e-12 * max(1.0, abs(z)):
            cols.append([np.real(V[:, i])])
            blocks.append(1)
        else:
            j = next(j for j in range(lam.size) if not used[j] and abs(lam[j] - np.conj(z)) < 1e-8 * max(1, abs(z)))
            used[j] = True
            cols.append([V[:, i].real, V[:, i].imag])
            blocks.append(2)
    T = np.column_stack([c for group in cols for c in group])
    Ti = np.linalg.inv(T)
    Am, Bm, Cm = Ti @ model.A @ T, Ti @ model.B, model.C @ T
    starts = np.cumsum([0] + blocks[:-1])
    terms = []
    for a, b in zip(starts, blocks):
        sl = slice(a, a + b)
        sub = StateSpaceModel(Am[sl, sl], Bm[sl], Cm[:, sl], np.zeros_like(model.D), dt=model.dt)
        terms.append((hinf_norm(sub).value, sl))
    order = sorted(range(len(terms)), key=lambda t: -terms[t][0])
    keep, size = [], 0
    for t in order:
        if size >= r:
            break
        keep.append(t)
        size += terms[t][1].stop - terms[t][1].start
    if size != r:
        raise ModelError(f"modal truncation to order {r} would split a complex pair; use order {size - 2} "
                         f"or {size}")
    idx = np.concatenate([np.arange(terms[t][1].start, terms[t][1].stop) for t in sorted(keep)]) \
        if keep else np.zeros(0, int)
    bound = float(sum(terms[t][0] for t in range(len(terms)) if t not in keep))
    return Am[np.ix_(idx, idx)], Bm[idx], Cm[:, idx], model.D.copy(), bound


def reduce(model: StateSpaceModel, order: int, *, method: str = "balanced") -> Reduction:
    """Reduce a stable model to ``order`` states, with the error bound and the actual error.

    Parameters
    ----------
    model : StateSpaceModel
        Discrete or continuous, stable; dead times are kept as they are.
    order : int
        States to keep, ``0 <= order <= model.n_states``.
    method : {"balanced", "dc-matched", "modal"}
        See the module text.

    Returns
    -------
    Reduction

    Raises
    ------
    ModelError
        If the model is unstable, the order is out of range, or (modal) the order
        would split a complex pair.

    Examples
    --------
    >>> from erakit.benchmark import cooling_plant
    >>> from erakit.reduction import reduce
    >>> red = reduce(cooling_plant(dt=1.0), 4, method="dc-matched")
    >>> red.model.n_states, red.model.dt
    (4, 1.0)
    >>> bool(red.lower_bound <= red.hinf_error.value <= red.error_bound)
    True
    """
    method = check_choice(method, "method", REDUCTION_METHODS)
    _require_stable(model, "model reduction")
    n = model.n_states
    try:
        order = check_int(order, "order", minimum=0, maximum=n)
    except Exception as exc:  # ParameterError: say it in model terms
        raise ModelError(f"{exc} (the model has {n} states)") from None
    base = _delay_free(model)
    balance = _balance(base) if n else None  # Gramians once: the values and the projections
    hsv = balance[0] if n else np.zeros(0)
    tail = float(np.sum(hsv[order:]))
    if method == "modal":
        A, B, C, D, bound = _modal_parts(base, order) if order < n else (base.A, base.B, base.C, base.D, 0.0)
    elif order == n:
        A, B, C, D, bound = base.A, base.B, base.C, base.D, 0.0
    else:
        A, B, C, D = _balanced_parts(base, order, method == "dc-matched", balance)
        bound = 2 * tail
    prov = dict(model.provenance)
    prov["reduction"] = {"method": method, "from_order": n, "error_bound": bound}
    # the intervals belong to the full model's parameters; the residual level is the data's
    unc = {k: model.uncertainty[k] for k in ("residual_std",) if k in model.uncertainty}
    reduced = model.replace(A=A, B=B, C=C, D=D, hankel_singular_values=hsv[:order], mode_indicators=(),
                            uncertainty=unc, provenance=prov)
    err = hinf_norm(error_system(base, _delay_free(reduced)))
    prov["reduction"]["hinf_error"] = err.value
    return Reduction(model=reduced, method=method, full_order=n, hankel_singular_values=hsv,
                     lower_bound=float(hsv[order]) if order < n else 0.0, error_bound=bound, hinf_error=err)


def channel_model(model: StateSpaceModel | Sequence[StateSpaceModel],
                  orders: NDArray[np.int64]) -> StateSpaceModel:
    """The model rebuilt with poles of its own for every channel (a transfer-function matrix).

    Channel ``(a, j)`` (output a, input j) keeps its own states if it has exactly
    ``orders[a, j]`` of them already, and is otherwise reduced on its own to that many by
    DC-matched balanced truncation (fewer where the channel has fewer); the channels
    are stacked block-diagonally, each block driven by its input alone and seen by its
    output alone, and :func:`erakit.refine.refine` keeps that structure (it reads it from the zeros).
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
            for Ab, b, c in _channel_blocks(m, groups, a, j, int(orders[a, j])):
                As.append(Ab)
                Bs.append(np.outer(b, np.arange(q) == j))
                Cs.append(np.outer(np.arange(p) == a, c))
    A = la.block_diag(*As) if As else np.zeros((0, 0))
    B = np.vstack(Bs) if Bs else np.zeros((0, q))
    C = np.hstack(Cs) if Cs else np.zeros((p, 0))
    prov = dict(first.provenance)
    prov["structure"] = "channels, orders " + str(orders.tolist())
    return first.replace(A=A, B=B, C=C, D=D, mode_indicators=(), uncertainty={}, provenance=prov)


def _channel_blocks(m: StateSpaceModel, groups: list[NDArray[np.int64]], a: int, j: int, order: int):
    """Channel (a, j) of ``m`` as blocks ``(A, b, c)``: its own blocks if it has exactly ``order``
    states of its own, else its DC-matched balanced truncation to at most ``order`` states."""
    touching = [g for g in groups if np.any(m.C[a, g]) and np.any(m.B[g, j])]
    own = [g for g in touching if not np.any(np.delete(m.C[:, g], a, axis=0))
           and not np.any(np.delete(m.B[g], j, axis=1))]
    if len(own) == len(touching) and sum(g.size for g in own) == order:
        return [(m.A[np.ix_(g, g)], m.B[g, j], m.C[a, g]) for g in own]
    siso = StateSpaceModel(m.A, m.B[:, [j]], m.C[[a]], np.zeros((1, 1)), dt=m.dt)
    reduced = truncate_balanced(siso, order, dc_matched=True)
    return [(reduced.A, reduced.B[:, 0], reduced.C[0])] if reduced.n_states else []

