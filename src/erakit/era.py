"""The Eigensystem Realization Algorithm (Juang & Pappa 1985).

From Markov parameters ``h`` (``h[0] = D``, ``h[k] = C A^(k-1) B``, shape
``(L, p, q)``) ERA forms the block Hankel matrices ``H(0)`` and ``H(1)``
(:mod:`erakit.hankel`), takes the leading ``n`` singular triplets
``H(0) ~ U_n S_n V_n^T`` and realizes, in balanced coordinates,

    A = S_n^-1/2 U_n^T H(1) V_n S_n^-1/2
    B = first q columns of S_n^1/2 V_n^T
    C = first p rows of U_n S_n^1/2
    D = h[0]

``H(1) V_n`` is computed by the same (dense or FFT) engine as the SVD, so the
Hankel matrix never needs to exist when it is large. The order is explicit or
chosen from the singular values against a measured noise floor
(:mod:`erakit.order`); every mode gets accuracy indicators
(:mod:`erakit.indicators`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._progress import stage
from ._validation import check_choice, check_int, check_positive
from .exceptions import DataError, RealizationError
from .hankel import HankelOperator, SvdCache, block_hankel, hankel_svd
from .indicators import modal_indicators
from .markov import MarkovEstimate, markov_noise_std
from .models import StateSpaceModel
from .order import OrderChoice, hankel_noise_floor, select_order

__all__ = ["EraResult", "Stabilization", "default_hankel_size", "era", "era_dc", "era_family", "era_step_deficit",
           "stabilization_diagram"]

#: Default cap on the automatic order.
MAX_AUTO_ORDER = 40


@dataclass(frozen=True, eq=False)
class EraResult:
    """The outcome of :func:`era`.

    Attributes
    ----------
    model : StateSpaceModel
        The realized discrete model (balanced ERA coordinates).
    singular_values : ndarray
        Singular values of ``H(0)`` that were computed (all of them for the dense
        engine, the leading ones for the randomized engine), descending.
    order : OrderChoice
        The order and why it was chosen.
    rows, cols : int
        Block rows and columns of the Hankel matrices.
    svd_method : str
        ``"dense"`` or ``"randomized"``.
    svd_residual : float
        Accuracy check of the kept singular triplets (relative residual).
    markov : ndarray, shape (L, p, q)
        The sequence realized: the Markov parameters, or the step deficit
        (:func:`era_step_deficit`).
    """

    model: StateSpaceModel
    singular_values: NDArray[np.float64]
    order: OrderChoice
    rows: int
    cols: int
    svd_method: str
    svd_residual: float
    markov: NDArray[np.float64]

    @property
    def noise_floor(self) -> float:
        """Estimated noise floor of the singular values (NaN where the order was given: it
        is measured only to choose one; :func:`~erakit.order.hankel_noise_floor` measures it)."""
        return self.order.noise_floor


#: Triplets an automatic order choice computes first (all ``max_order + 10`` only when needed).
AUTO_FIRST = 12


def default_hankel_size(h: NDArray[np.float64], noise_std: NDArray[np.float64] | None = None,
                        *, min_order: int = 1) -> tuple[int, int]:
    """Block rows and columns for a Markov sequence: half its useful length each.

    On noisy data the useful length is twice the response's extent, the sample by
    which 99 % of each channel's signal energy (``sum h_k^2 - k sigma^2``, the
    noise energy removed) has arrived, largest over the channels; beyond it
    a Hankel matrix only gathers noise, which raises the noise floor above the
    weaker modes. Noise-free data use the whole record.
    """
    L, p, q = h.shape
    if noise_std is None:
        noise_std = markov_noise_std(h)
    usable = L - 1
    sig2 = np.asarray(noise_std, dtype=float).reshape(-1) ** 2
    energy = (h[1:] ** 2).reshape(L - 1, -1)
    # noise below 1e-9 of the response is rounding, not noise: keep the whole record
    if np.any(sig2 > 1e-18 * energy.max(initial=0)) and L > 20:
        E = np.cumsum(energy - sig2[None, :], axis=0)
        ends = [int(np.argmax(E[:, c] >= 0.99 * E[:, c].max())) + 1 for c in range(E.shape[1])
                if E[:, c].max() > 0]
        if ends:
            usable = min(usable, max(2 * max(ends), 4 * min_order, 20))
    rows = max(1, usable // 2)
    cols = max(1, usable - rows)
    return rows, cols


def era(markov: MarkovEstimate | ArrayLike, *, order: int | str = "auto", rows: int | None = None,
        cols: int | None = None, svd: str = "auto", max_order: int | None = None, dt: float = 1.0,
        inputs: Sequence[str] | None = None, outputs: Sequence[str] | None = None,
        provenance: Mapping[str, Any] | None = None, svd_cache: SvdCache | None = None,
        rounding_std: ArrayLike | None = None) -> EraResult:
    """Identify a discrete state-space model from Markov parameters by ERA.

    Parameters
    ----------
    markov : MarkovEstimate or array_like, shape (L, p, q)
        Markov parameters, ``h[0] = D``. An estimate from
        :func:`~erakit.markov_from_experiments` also brings dt, names and the
        operating point.
    order : int or "auto"
        Model order, or ``"auto"`` to count the singular values above the
        measured noise floor (measured only then).
    rows, cols : int, optional
        Block rows / columns of the Hankel matrix (default
        :func:`default_hankel_size`). ``rows + cols + 1 <= L`` is required.
    svd : {"auto", "dense", "randomized"}
        SVD engine (:func:`erakit.hankel.hankel_svd`).
    max_order : int, optional
        Largest order ``"auto"`` may choose (default 40, within the Hankel size).
    dt : float
        Sample time in seconds when ``markov`` is a plain array.
    inputs, outputs : sequence of str, optional
        Names when ``markov`` is a plain array.
    provenance : mapping, optional
        Extra entries for the model's provenance record.
    svd_cache : SvdCache, optional
        Share the Hankel SVD with other realizations of the same Markov parameters (an
        order scan); see :class:`erakit.hankel.SvdCache`.
    rounding_std : array_like, shape (p, q), optional
        The rounding error of quantized outputs in each Markov parameter (default: the
        estimate's ``rounding_std``): the noise floor is at least that of white noise of this
        size, since a settled tail read at a coarse resolution shows no noise at all.

    Returns
    -------
    EraResult

    Raises
    ------
    RealizationError
        If the Markov parameters are all zero, too short for the Hankel size,
        or the order exceeds the Hankel rank.

    Notes
    -----
    Where the outputs' rows (or the inputs' columns) of ``h[1:]`` differ in RMS by more than
    ``CHANNEL_SPREAD`` (1000: units such as Pa beside K), the Hankel matrix is built from
    ``Sy^-1 h_k Su``, those rows and columns at unit RMS, so that the weakest channel's modes
    are not lost under the rounding of the strongest; the realization is scaled back
    (``B = B_s Su^-1``, ``C = Sy C_s``) and the singular values reported are the scaled
    matrix's (at the raw sequence's overall RMS). Closer channels are realized as measured.

    Examples
    --------
    >>> import numpy as np
    >>> from erakit import era
    >>> h = np.zeros((60, 1, 1)); h[1:, 0, 0] = 0.5 * 0.8 ** np.arange(59)
    >>> res = era(h, order="auto")
    >>> res.order.order, np.round(res.model.poles().real, 10).tolist()
    (1, [0.8])
    """
    if isinstance(markov, MarkovEstimate):
        est = markov
        h = est.h
        dt, inputs, outputs, u0, y0, noise = est.dt, est.inputs, est.outputs, est.u0, est.y0, est.noise_std
        rounding_std = est.rounding_std if rounding_std is None else rounding_std
    else:
        try:
            h = np.asarray(markov, dtype=float)
        except (TypeError, ValueError):
            raise DataError("Markov parameters must be a numeric array of shape (L, p, q)") from None
        if h.ndim != 3:
            raise DataError(f"Markov parameters must have shape (L, p, q); got {h.shape}")
        dt = check_positive(dt, "dt")
        u0 = y0 = None
        noise = None
    if not np.all(np.isfinite(h)):
        raise DataError("the Markov parameters contain NaN or infinite values")
    L, p, q = h.shape
    if not np.any(h[1:]):
        raise RealizationError("all Markov parameters h[1:] are zero: the outputs never respond to the "
                               "inputs, so there is nothing to realize (check the columns and the test)")
    check_choice(svd, "svd", ("auto", "dense", "randomized"))
    if noise is None:
        noise = markov_noise_std(h)
        if rounding_std is not None:     # a quantized record's tail reads no noise (see rounding_std)
            noise = np.maximum(noise, np.asarray(rounding_std, dtype=float).reshape(p, q))
    # units must not choose the order: the SVD sees every output and input at a comparable size
    # (h_s = Sy^-1 h Su); the realization is scaled back (B = B_s Su^-1, C = Sy C_s)
    raw, (sy, su) = h, _channel_scales(h)
    h = raw / sy[None, :, None] * su[None, None, :]
    noise = np.asarray(noise, dtype=float).reshape(p, q) / sy[:, None] * su[None, :]
    auto = order == "auto"
    if not auto:
        order = check_int(order, "order", minimum=1)
    dr, dc = default_hankel_size(h, noise, min_order=1 if auto else int(order))
    rows = dr if rows is None else check_int(rows, "rows", minimum=1)
    cols = dc if cols is None else check_int(cols, "cols", minimum=1)
    if rows + cols + 1 > L:
        raise RealizationError(f"a {rows} x {cols} block Hankel matrix needs {rows + cols + 1} Markov "
                               f"parameters (h[0..{rows + cols}]); the record gives {L}. Use fewer rows/cols "
                               f"(at most {(L - 1) // 2} each) or a longer record")
    rank_cap = min(rows * p, cols * q)
    if auto:
        max_order = MAX_AUTO_ORDER if max_order is None else check_int(max_order, "max_order", minimum=1)
        max_order = min(max_order, rank_cap)
        want = max_order
    else:
        if order > rank_cap:
            raise RealizationError(f"order {order} exceeds the rank {rank_cap} a {rows} x {cols} block Hankel "
                                   f"matrix can have with {p} output(s) and {q} input(s); use more rows/cols "
                                   "or a lower order")
        want = order
    # extra triplets show the spectrum beyond the order: ten to choose one, two past a given one
    k_full = min(rank_cap, want + (10 if auto else 2))
    stage(f"ERA: SVD of the {rows * p} x {cols * q} Hankel matrix", "products")
    # an automatic choice first looks at the leading AUTO_FIRST triplets (the cost of the SVD grows
    # with the count); only a spectrum still above the floor near its end asks for all of them
    sv = hankel_svd(h, rows, cols, min(k_full, AUTO_FIRST) if auto else k_full, method=svd, cache=svd_cache)
    # the floor is what the automatic choice needs; a given order skips its bootstrap
    floor = hankel_noise_floor(h, rows, cols) if auto else float("nan")
    rounded = False
    if auto and rounding_std is not None:
        # quantized outputs: their settled tails read one value, and the rounding of the responses before
        # shows nowhere in the tail: white noise of its size bounds the floor from below
        std = np.asarray(rounding_std, dtype=float).reshape(p, q) / sy[:, None] * su[None, :]
        white = np.random.default_rng(0).standard_normal(h.shape) * std[None]
        floor = max(floor, hankel_noise_floor(white, rows, cols, tail=1.0))
        rounded = bool(np.any(std > markov_noise_std(h)))
    choice = select_order(sv.spectrum, noise_floor=floor, max_order=want,
                          order=None if auto else int(order))
    if auto and sv.s.size < k_full and choice.order > sv.s.size - 5:
        sv = hankel_svd(h, rows, cols, k_full, method=svd, cache=svd_cache)
        choice = select_order(sv.spectrum, noise_floor=floor, max_order=want)
    if rounded and choice.rule == "noise-floor" and choice.gap_order < choice.order:
        # where the rounding is more than the tail's noise it is no white noise either: a response read in a
        # few steps rounds in step with itself, and its harmonics stand above any white floor as modes would.
        # The largest gap starts the search, whose scan tries the next orders (climbing on as far as on general
        # records buys the rounding's structure: the hammer tests of benchmarks/quantized.py in 50 steps took
        # 20 states so, against 10 from the gap's 8 and the truth's 8)
        choice = replace(choice, order=choice.gap_order, rule="largest-gap", reason=(
            f"{choice.reason}; the outputs read in steps coarser than their noise, whose rounding is no white noise: "
            f"order {choice.gap_order} by the largest gap"))
    n = choice.order
    if sv.s[n - 1] <= 1e-14 * sv.s[0]:
        raise RealizationError(f"singular value s_{n} of H(0) is zero: the data support at most "
                               f"{int(np.sum(sv.s > 1e-14 * sv.s[0]))} states; choose a lower order")
    U, s, V = sv.U[:, :n], sv.s[:n], sv.V[:, :n]
    A, B, C = _realize(h, rows, cols, U, s, V, sv.method)
    lam, ind = modal_indicators(A, B, C, U, s, V, rows, cols, p, q)
    B, C, h = B / su[None, :], sy[:, None] * C, raw
    prov = {"method": "era", "hankel_rows": rows, "hankel_cols": cols, "svd": sv.method,
            "order_rule": choice.rule, "order_reason": choice.reason}
    prov.update(provenance or {})
    model = StateSpaceModel(A, B, C, h[0], dt=dt, inputs=inputs, outputs=outputs, u0=u0, y0=y0,
                            hankel_singular_values=sv.spectrum, provenance=prov)
    model = model.replace(mode_indicators=_align_indicators(model, lam, ind))
    return EraResult(model, sv.spectrum, choice, rows, cols, sv.method, sv.residual, h)


#: Rows (outputs) or columns (inputs) of the Markov sequence whose RMS differ by more than this factor
#: are scaled to a common size before the Hankel SVD; closer ones are realized as measured.
CHANNEL_SPREAD = 1e3


def _channel_scales(h: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-output and per-input scales for the Hankel SVD: ones, unless the rows (or the columns)
    of ``h[1:]`` differ in RMS by more than ``CHANNEL_SPREAD`` (units such as Pa beside K, or
    1e-6 beside 1e6), which then get unit RMS; the scaled sequence keeps the raw one's overall RMS."""
    L, p, q = h.shape

    def rms(a: NDArray[np.float64], axes: tuple[int, int]) -> NDArray[np.float64]:
        r = np.sqrt(np.mean(a ** 2, axis=axes))
        return np.where(r > 0, r, 1.0)

    def spread(r: NDArray[np.float64]) -> bool:
        return r.size > 1 and float(r.max() / r.min()) > CHANNEL_SPREAD

    sy = rms(h[1:], (0, 2))
    sy = sy if spread(sy) else np.ones(p)
    su = 1.0 / rms(h[1:] / sy[None, :, None], (0, 1))
    su = su if spread(su) else np.ones(q)
    if np.all(sy == 1) and np.all(su == 1):
        return sy, su
    scaled = h[1:] / sy[None, :, None] * su[None, None, :]
    return sy * float(np.sqrt(np.mean(scaled ** 2)) / np.sqrt(np.mean(h[1:] ** 2))), su


def _realize(h, rows, cols, U, s, V, method):
    L, p, q = h.shape
    if method == "dense":
        H1V = block_hankel(h, rows, cols, shift=1) @ V
    else:
        H1V = HankelOperator(h, rows, cols, shift=1).matmat(V)
    isq = 1.0 / np.sqrt(s)
    A = (isq[:, None] * (U.T @ H1V)) * isq[None, :]
    B = np.sqrt(s)[:, None] * V[:q].T
    C = U[:p] * np.sqrt(s)[None, :]
    return A, B, C


def _align_indicators(model: StateSpaceModel, lam, ind) -> list[dict[str, float]]:
    """Indicators in the order of ``model.modes()`` (pairs once, slowest first)."""
    out = []
    for m in model.modes():
        i = int(np.argmin(np.abs(lam - m.eigenvalue)))
        out.append({k: float(v) for k, v in ind[i].items()})
    return out



def era_step_deficit(est: MarkovEstimate, deficit: NDArray[np.float64], *, order: int | str = "auto",
                     svd: str = "auto", max_order: int | None = None,
                     provenance: Mapping[str, Any] | None = None, svd_cache: SvdCache | None = None) -> EraResult:
    """ERA on the step-response deficit ``g[k] = C A^k (I - A)^-1 B`` (see :func:`~erakit.markov.step_deficit`).

    ERA realizes ``g[k] = C A^(k-1) B_g`` for ``k >= 1`` with ``B_g = A (I - A)^-1 B``, so the
    model is ``(A, (I - A) A^-1 B_g, C, 0)``. Noise on measured step outputs enters ``g`` as it is,
    while differencing would double it and make it high-pass.
    """
    g = np.array(deficit, dtype=float)
    g[0] = 0.0
    # a step response's rounding is the differenced one's over sqrt 2 (uniform over a step, not a difference)
    rounding = None if est.rounding_std is None else est.rounding_std / np.sqrt(2)
    res = era(g, order=order, svd=svd, max_order=max_order, dt=est.dt, inputs=est.inputs, outputs=est.outputs,
              provenance={**(provenance or {}), "markov": "step deficit"}, svd_cache=svd_cache, rounding_std=rounding)
    m = res.model
    n = m.n_states
    try:
        B = (np.eye(n) - m.A) @ np.linalg.solve(m.A, m.B)
    except np.linalg.LinAlgError:
        raise RealizationError("the step-deficit realization has a pole at z = 0; use the Markov path") from None
    model = m.replace(B=B, D=np.zeros_like(m.D), u0=est.u0, y0=est.y0)
    return EraResult(model, res.singular_values, res.order, res.rows, res.cols, res.svd_method,
                     res.svd_residual, g)


@dataclass(frozen=True, eq=False)
class Stabilization:
    """Poles of ERA models of increasing order on one Hankel matrix (a stabilization diagram).

    Attributes
    ----------
    orders : ndarray of int
    poles : list of ndarray
        Discrete poles of each order's model.
    stable : list of ndarray of bool
        Per pole: whether a pole of the previous order lies within 1 % in natural
        frequency (or time constant) and 5 % in damping, i.e. the pole has settled.
    dt : float
    """

    orders: NDArray[np.int64]
    poles: list[NDArray[np.complex128]]
    stable: list[NDArray[np.bool_]]
    dt: float


def era_family(markov: MarkovEstimate | NDArray[np.float64], rows: int, cols: int, *, max_order: int = 20,
               svd: str = "auto", dt: float = 1.0) -> list[StateSpaceModel]:
    """ERA models of orders 1..max_order from one SVD and one product ``H(1) V``.

    The order-n model uses the leading n triplets, so the family costs one
    realization; orders stop where the singular values reach rounding level.
    """
    if isinstance(markov, MarkovEstimate):
        h, dt, names = markov.h, markov.dt, dict(inputs=markov.inputs, outputs=markov.outputs,
                                                  u0=markov.u0, y0=markov.y0)
    else:
        h, names = np.asarray(markov, dtype=float), {}
    L, p, q = h.shape
    max_order = min(max_order, rows * p, cols * q)
    d, (sy, su) = h[0], _channel_scales(h)   # the channels scaled as era scales them
    h = h / sy[None, :, None] * su[None, None, :]
    sv = hankel_svd(h, rows, cols, max_order, method=svd)
    U, s, V = sv.U, sv.s, sv.V
    H1V = (block_hankel(h, rows, cols, 1) @ V) if sv.method == "dense" else HankelOperator(h, rows, cols, 1).matmat(V)
    UtH1V = U.T @ H1V
    out = []
    for n in range(1, max_order + 1):
        if s[n - 1] <= 1e-14 * s[0]:
            break
        sq = np.sqrt(s[:n])
        A = UtH1V[:n, :n] / sq[:, None] / sq[None, :]
        out.append(StateSpaceModel(A, sq[:, None] * V[:q, :n].T / su[None, :], sy[:, None] * U[:p, :n] * sq[None, :],
                                   d, dt=dt, hankel_singular_values=sv.spectrum, **names))
    return out


def stabilization_diagram(markov: MarkovEstimate | NDArray[np.float64], rows: int, cols: int, *,
                          max_order: int = 20, svd: str = "auto", dt: float = 1.0,
                          freq_tol: float = 0.01, damping_tol: float = 0.05) -> Stabilization:
    """ERA poles for orders 1..max_order from one SVD (see :func:`era_family`).

    Examples
    --------
    >>> import numpy as np
    >>> from erakit.era import stabilization_diagram
    >>> h = np.zeros((80, 1, 1)); h[1:, 0, 0] = 0.9 ** np.arange(79) + 0.5 ** np.arange(79)
    >>> st = stabilization_diagram(h, 30, 30, max_order=5)
    >>> st.orders.tolist()          # the data have rank 2: higher orders stop
    [1, 2]
    >>> np.round(np.sort(st.poles[1].real), 10).tolist()
    [0.5, 0.9]
    """
    family = era_family(markov, rows, cols, max_order=max_order, svd=svd, dt=dt)
    dt = family[0].dt if family else dt
    orders, poles, stable = [], [], []
    prev = None
    for n, m in enumerate(family, 1):
        z = m.poles()
        sc = np.log(z.astype(complex)) / dt
        wn = np.abs(sc)
        zeta = np.where(wn > 0, -sc.real / np.maximum(wn, 1e-300), 0)
        if prev is None:
            ok = np.zeros(z.size, bool)
        else:
            pw, pz = prev
            ok = np.array([np.any((np.abs(pw - w) <= freq_tol * max(w, 1e-300)) &
                                  (np.abs(pz - zt) <= damping_tol * max(abs(zt), 1e-3))) for w, zt in zip(wn, zeta)])
        prev = (wn, zeta)
        orders.append(n)
        poles.append(z)
        stable.append(ok)
    return Stabilization(np.array(orders), poles, stable, dt)


def era_dc(markov: MarkovEstimate, order: int, rows: int, cols: int, *, xi: int = 2, spacing: int = 1,
           provenance: Mapping[str, Any] | None = None) -> StateSpaceModel:
    """ERA with data correlations (ERA/DC, Juang, Cooper & Wright 1988).

    With ``R(k) = H(k) H(0)^T``, the block correlation matrix ``CR(k)`` holds
    ``R(k + (i + j) spacing)`` for ``i, j = 0..xi``. Its SVD ``CR(0) = R S Q^T`` gives
    ``A = S^-1/2 R_n^T CR(1) Q_n S^-1/2``, ``C`` = first p rows of ``R_n S^1/2`` and
    ``B`` = first q columns of ``O^+ H(0)`` (O = the first ``rows`` block rows of
    ``R_n S^1/2``). Correlating averages out noise uncorrelated with ``H(0)``.
    """
    h = markov.h
    L, p, q = h.shape
    need = rows + cols + 1 + 2 * xi * spacing
    if need > L:
        raise RealizationError(f"ERA/DC with {rows} x {cols} blocks and xi={xi} needs {need} Markov parameters; "
                               f"the record gives {L}")
    H0 = block_hankel(h, rows, cols)
    Hs = {k: block_hankel(h, rows, cols, k) for k in range(2 * xi * spacing + 2)}
    Rhh = {k: Hk @ H0.T for k, Hk in Hs.items()}

    def corr(k):
        return np.block([[Rhh[k + (i + j) * spacing] for j in range(xi + 1)] for i in range(xi + 1)])
    R0, R1 = corr(0), corr(1)
    U, sv, Vt = np.linalg.svd(R0)  # CR(0) is not symmetric once xi > 0: left and right differ
    if order > np.sum(sv > 1e-12 * sv[0]):
        raise RealizationError(f"ERA/DC: order {order} exceeds the rank of the correlation matrix")
    Un, sn, Vn = U[:, :order], sv[:order], Vt[:order].T
    isq = 1 / np.sqrt(sn)
    A = isq[:, None] * (Un.T @ R1 @ Vn) * isq[None, :]
    O = Un * np.sqrt(sn)[None, :]
    C = O[:p]
    B = (np.linalg.pinv(O[: rows * p]) @ H0)[:, :q]
    prov = dict(provenance or {})
    prov.update({"method": "era-dc", "hankel_rows": rows, "hankel_cols": cols, "xi": xi, "spacing": spacing})
    return StateSpaceModel(A, B, C, h[0], dt=markov.dt, inputs=markov.inputs, outputs=markov.outputs,
                           u0=markov.u0, y0=markov.y0, provenance=prov)
