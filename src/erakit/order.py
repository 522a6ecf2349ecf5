"""Model order from the Hankel singular values.

The rule (:func:`select_order`): the order is the number of singular values that
stand clearly above the **noise floor**, the largest singular value a block
Hankel matrix of the same size built from noise alone would have. The floor is
measured, not assumed (:func:`hankel_noise_floor`): the tail of the Markov
sequence, where the response has died out, is resampled in blocks (which keeps
its correlation, e.g. the MA(1) noise that differencing a step makes) into a
full-length noise surrogate, and the top singular value of its Hankel matrix is
found by power iteration. Noise-free data show a cliff instead (a drop of the
spectrum by more than 10^6 from one value to the next) and the order is the
last value before it.

The largest log-gap of the spectrum is reported beside it for comparison; on
noisy data it tends to stop at the first big drop (order 2-3 on the paper's
noise setting of the cooling benchmark, where 4 modes are above the noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .hankel import HankelOperator
from .markov import tail_residual

__all__ = ["OrderChoice", "hankel_noise_floor", "select_order"]

#: A singular value counts as signal when it exceeds the noise floor by this factor.
FLOOR_MARGIN = 1.3
#: Relative level below which singular values are rounding error.
NUMERICAL_FLOOR = 1e-8
#: A drop s_(i+1)/s_i below this is a cliff: what follows is rounding error, not noise.
CLIFF = 1e-6


@dataclass(frozen=True)
class OrderChoice:
    """The chosen model order and the evidence for it.

    Attributes
    ----------
    order : int
        The order used.
    rule : str
        ``"user"`` (given explicitly), ``"noise-floor"``, or ``"largest-gap"`` (outputs read in
        steps coarser than their noise, whose rounding stands above any white floor:
        :func:`~erakit.era.era`).
    reason : str
        A sentence a user can check against the singular-value plot.
    noise_floor : float
        Estimated largest singular value of the noise part of ``H(0)``.
    gap_order : int
        What the largest log-gap rule would choose, for comparison.
    noise_free : bool
        The automatic rule found the data noise-free (a cliff in the spectrum, or no
        noise above the numerical floor): ERA's realization is then exact. False for a
        given order (the spectrum is only described).
    """

    order: int
    rule: str
    reason: str
    noise_floor: float
    gap_order: int
    noise_free: bool = False


def hankel_noise_floor(h: NDArray[np.float64], rows: int, cols: int, *, tail: float = 0.25,
                       n_surrogates: int = 2, seed: int = 0) -> float:
    """Largest singular value of a noise-only block Hankel matrix of this size.

    Parameters
    ----------
    h : ndarray, shape (L, p, q)
        Markov parameters; the last ``tail`` fraction is taken as noise.
    rows, cols : int
        The Hankel size to measure the floor for.
    tail : float
        Fraction of the sequence treated as response-free.
    n_surrogates : int
        Number of block-bootstrap surrogates; the largest floor is returned.
    seed : int
        Seed of the resampling.
    """
    L, p, q = h.shape
    res = tail_residual(h, tail=tail)
    m = res.shape[0]
    if not np.any(res):
        return 0.0
    need = rows + cols + 1
    block = max(1, min(16, m // 4))
    rng = np.random.default_rng(seed)
    floors = []
    for _ in range(n_surrogates):
        starts = rng.integers(0, m, size=math.ceil(need / block))
        idx = (starts[:, None] + np.arange(block)[None, :]).ravel()[:need] % m
        op = HankelOperator(res[idx].reshape(need, p, q), rows, cols)
        floors.append(_top_singular_value(op, rng))
    return float(max(floors))


def _top_singular_value(op: HankelOperator, rng: np.random.Generator, iters: int = 40) -> float:
    # block power iteration: a few vectors converge faster on a flat noise spectrum
    X = rng.standard_normal((op.shape[1], 4))
    s_old = 0.0
    for _ in range(iters):
        Y = op.matmat(X)
        Qy, _ = np.linalg.qr(Y)
        X, R = np.linalg.qr(op.rmatmat(Qy))
        s = float(np.linalg.svd(R, compute_uv=False)[0])
        if abs(s - s_old) <= 1e-3 * s:
            break
        s_old = s
    return s


def select_order(singular_values: NDArray[np.float64], *, noise_floor: float,
                 max_order: int, order: int | None = None) -> OrderChoice:
    """Choose the order: the count of singular values clearly above the noise floor.

    Parameters
    ----------
    singular_values : ndarray
        Singular values of ``H(0)``, descending.
    noise_floor : float
        From :func:`hankel_noise_floor`.
    max_order : int
        Upper bound (Hankel size, or the user's).
    order : int, optional
        A user's explicit order; it is used as given and only described.

    Examples
    --------
    >>> import numpy as np
    >>> from erakit.order import select_order
    >>> choice = select_order(np.array([10, 5, 1, 0.02, 0.01]), noise_floor=0.05, max_order=5)
    >>> choice.order
    3
    """
    s = np.asarray(singular_values, dtype=float)
    s1 = s[0] if s.size else 0.0
    s_pos = np.maximum(s[: max_order + 1], 1e-300)
    gaps = np.log(s_pos[:-1] / s_pos[1:]) if s_pos.size > 1 else np.zeros(0)
    gap_order = int(np.argmax(gaps)) + 1 if gaps.size else 1
    level = max(FLOOR_MARGIN * noise_floor, NUMERICAL_FLOOR * s1)
    if order is not None:
        rel = s[order - 1] / s1 if order <= s.size and s1 else float("nan")
        reason = f"order {order} given by the user; s_{order}/s_1 = {rel:.3g}"
        if math.isfinite(noise_floor):
            reason += (f"; {int(np.sum(s > level))} singular value(s) lie above the estimated noise floor "
                       f"{noise_floor:.3g}")
        return OrderChoice(order, "user", reason, noise_floor, gap_order)
    count = int(np.sum(s > level))
    ratios = s_pos[1:] / s_pos[:-1]
    cliffs = np.nonzero(ratios[:max_order] < CLIFF)[0]
    if cliffs.size and s[0] > 0:
        # noise-free data: the spectrum falls off a cliff right after the true order
        n = int(cliffs[0]) + 1
        reason = (f"the singular values fall by {1 / ratios[n - 1]:.2g}x after s_{n} (noise-free data): order {n}"
                  f" (s_{n} = {s[n - 1]:.3g}, s_{n + 1} = {s[n]:.3g}); the largest log-gap rule would give {gap_order}")
        return OrderChoice(n, "noise-floor", reason, noise_floor, gap_order, noise_free=True)
    n = max(1, min(count, max_order))
    noise_free = not noise_floor > NUMERICAL_FLOOR * s1
    if not noise_free:
        floor_txt = f"the estimated noise floor {noise_floor:.3g} (x {FLOOR_MARGIN})"
    else:
        floor_txt = f"the numerical floor {NUMERICAL_FLOOR:g} s_1 (the data look noise-free)"
    nxt = f"; s_{n + 1} = {s[n]:.3g}" if n < s.size else ""
    reason = (f"{count} singular value(s) lie above {floor_txt}: order {n} (s_{n} = {s[n - 1]:.3g}{nxt})"
              f"; the largest log-gap rule would give {gap_order}")
    if count > max_order:
        reason += f"; capped at the largest order allowed, {max_order}"
    return OrderChoice(n, "noise-floor", reason, noise_floor, gap_order, noise_free=noise_free)
