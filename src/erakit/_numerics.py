"""Numerical helpers shared by the estimators: robust noise levels, least squares, the solver.

- :func:`robust_std` and :func:`diff_noise_std`: noise levels that outliers (a step, a
  pulse, what is left of a response) do not inflate; :func:`resolution`,
  :func:`coarse_resolution` and :func:`measurement_std`: a logger's reading step, where it is
  coarser than the noise, and the noise level it floors;
- :func:`least_squares_rows`: the linear solve of every refinement evaluation;
- :func:`levenberg_marquardt`: the compact solver of the refinement;
- :func:`inverse_normal`: the square root of the asymptotic covariance.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import scipy.linalg as la
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from ._progress import tick

__all__ = ["MAD_TO_STD", "coarse_resolution", "diff_noise_std", "inverse_normal", "least_squares_rows",
           "levenberg_marquardt", "measurement_std", "reached", "resolution", "robust_std"]

#: The median absolute deviation of Gaussian noise times this is its standard deviation.
MAD_TO_STD = 1.4826


def robust_std(x: ArrayLike, axis: int = 0) -> NDArray[np.float64]:
    """Standard deviation from the median absolute deviation along ``axis`` (Gaussian-consistent)."""
    x = np.asarray(x, dtype=float)
    return MAD_TO_STD * np.median(np.abs(x - np.median(x, axis=axis, keepdims=True)), axis=axis)


def diff_noise_std(x: ArrayLike, axis: int = 0) -> NDArray[np.float64]:
    """White-noise standard deviation from the sample-to-sample changes of ``x`` along ``axis``.

    A difference of white noise has twice its variance, hence the ``/ sqrt 2``; a smooth
    response barely changes from one sample to the next and a step is one outlier to the
    median, so neither counts as noise.
    """
    return robust_std(np.diff(np.asarray(x, dtype=float), axis=axis), axis=axis) / math.sqrt(2)


#: A signal reads on a grid where this share of its nonzero sample-to-sample changes are whole multiples
#: of the smallest (a few off it: a record's boundary in a concatenation, a sample filled in): unrounded
#: readings put about 0.2 % there by chance.
GRID_SHARE = 0.9


def resolution(x: ArrayLike, axis: int = 0) -> NDArray[np.float64]:
    """The step a quantized signal reads in along ``axis`` (a logger's resolution, a sensor's least count):
    the smallest of its nonzero sample-to-sample changes (of the three smallest, the first) of which
    ``GRID_SHARE`` of them are whole multiples (within 0.1 %); 0 where the readings are on no such grid or
    change fewer than 10 times."""
    a = np.moveaxis(np.asarray(x, dtype=float), axis, 0)
    flat = a.reshape(a.shape[0], -1)
    # the first changes decide unrounded readings at once (the noise level is asked for at every fit);
    # where they lie on a grid, all of them are checked
    head = np.diff(flat[: PREFIX + 1], axis=0)
    out = np.zeros(flat.shape[1])
    for c in range(flat.shape[1]):
        step = _grid_step(head[:, c])
        out[c] = step if step == 0 or flat.shape[0] <= PREFIX + 1 else _grid_step(np.diff(flat[:, c]))
    return out.reshape(a.shape[1:])


#: :func:`resolution` checks this many changes first.
PREFIX = 512


def _grid_step(d: NDArray[np.float64]) -> float:
    """The grid step of changes ``d`` (:func:`resolution`), 0 where none."""
    nz = np.abs(d[d != 0])
    if nz.size < 10:
        return 0.0
    # a change off the grid (a boundary between records, a filled-in sample) may be the smallest
    for q in np.unique(np.partition(nz, 2)[:3]):
        for part in (nz[:32], nz):          # a few first: unrounded readings fail there
            k = part / q
            if np.count_nonzero(np.abs(k - np.round(k)) <= 1e-3) < GRID_SHARE * part.size:
                break
        else:
            return float(q)
    return 0.0


def coarse_resolution(x: ArrayLike, axis: int = 0) -> NDArray[np.float64]:
    """The :func:`resolution` of a signal that reads in steps coarser than its noise (its changes spread
    less than a uniform rounding over one step, :func:`diff_noise_std` below the step over sqrt 12); 0
    elsewhere. There a slow response reads in single steps and mostly holds, and the noise level of its
    changes is zero or too small; finer steps leave the noise measurable as it is."""
    step = resolution(x, axis=axis)
    return np.where(diff_noise_std(x, axis=axis) < step / math.sqrt(12), step, 0.0)


def measurement_std(x: ArrayLike, axis: int = 0) -> NDArray[np.float64]:
    """The error of a reading along ``axis``: :func:`diff_noise_std`, at least the rounding error of a
    quantized signal (its :func:`resolution` over sqrt 12, a uniform error over one step), which it is below
    only where the steps are coarser than the noise (:func:`coarse_resolution`)."""
    return np.maximum(diff_noise_std(x, axis=axis), resolution(x, axis=axis) / math.sqrt(12))


def reached(flags: NDArray[np.bool_], k: int) -> NDArray[np.bool_]:
    """The samples a causal filter over each sample and the ``k`` before it takes a flagged one into:
    ``flags`` spread ``k`` samples on (a residual whitened across a sample not measured is no measurement)."""
    flags = np.asarray(flags, bool)
    return np.convolve(flags, np.ones(k + 1))[: flags.size] > 0 if k > 0 else flags.copy()


def least_squares_rows(Phi: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[NDArray[np.float64],
                                                                                  NDArray[np.float64]]:
    """``argmin ||y - x @ Phi||`` for a wide ``Phi`` (k, N), and an orthonormal basis (rows) of its row space;
    ``y`` (N,) or several right-hand sides (m, N), solved as ``x`` (k,) or (k, m).

    Householder QR of ``Phi^T`` (backward stable, no squared condition number); an SVD with
    a rank cut where the QR shows a (nearly) dependent column, e.g. a mode without response.
    """
    k = Phi.shape[0]
    if k == 0:
        return np.zeros((0, *y.shape[:-1])), np.zeros((0, Phi.shape[1]))
    # finite: a product with zeros is 0 unless an entry is inf or NaN (no boolean arrays, no overflow)
    if not (math.isfinite(float(Phi.ravel() @ np.zeros(Phi.size)))
            and math.isfinite(float(y.ravel() @ np.zeros(y.size)))):
        # a trial step that overflowed: no solution, and a non-finite cost the solver rejects
        basis = np.linalg.qr(np.nan_to_num(Phi.T, nan=0.0, posinf=0.0, neginf=0.0))[0].T
        return np.full((k, *y.shape[:-1]), np.nan), basis
    # LAPACK directly (geqrf on the Fortran-ordered Phi^T, orgqr): this runs at every evaluation,
    # and scipy.linalg.qr's checks and wrapping cost more than the factorization of k x N
    qr, tau, _, info = la.lapack.dgeqrf(Phi.T)
    R = qr[:k].copy()       # its upper triangle; the triangular solve reads nothing below
    d = np.abs(np.diag(R))
    if info == 0 and d.min() > 1e-10 * d.max():
        Q, _, info = la.lapack.dorgqr(qr, tau, overwrite_a=1)
        if info == 0:
            Qt = Q.T
            return la.lapack.dtrtrs(R, Qt @ y.T, lower=0)[0], Qt
    W, sv, Vt = np.linalg.svd(Phi, full_matrices=False)
    keep = sv > sv[0] * 1e-10 if sv[0] > 0 else np.zeros(sv.size, bool)
    W, sv, Vt = W[:, keep], sv[keep], Vt[keep]
    return W @ ((Vt @ y.T) / (sv if y.ndim == 1 else sv[:, None])), Vt


def levenberg_marquardt(fun: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                        jac: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None, x0: NDArray[np.float64], *,
                        max_nfev: int, ftol: float, xtol: float, patience: int = 1,
                        normal: Callable[[NDArray[np.float64], NDArray[np.float64]],
                                         tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None
                        ) -> tuple[NDArray[np.float64], int]:
    """Minimise ``||fun(x)||^2`` by Levenberg-Marquardt (Nielsen's damping, Marquardt's scaling).

    Few parameters against many residuals: each iteration forms the small normal matrix of the
    column-scaled Jacobian and solves the damped system by Cholesky, far cheaper than the SVD of
    the whole Jacobian a general trust-region solver takes. Stops when an accepted step lowers
    the cost by less than ``ftol`` of it, the step is below ``xtol`` of ``x``, or after
    ``max_nfev`` evaluations. ``normal(x, r)`` (instead of ``jac``): ``J^T J`` and ``J^T r`` at ``x`` and
    its residuals ``r``, where the caller forms them cheaper than from J. Returns the minimiser and the
    number of evaluations.
    """
    if normal is None:
        def normal(x, r):
            J = jac(x)
            return J.T @ J, J.T @ r
    x = np.array(x0, dtype=float)
    r = fun(x)
    f = float(r @ r)
    nfev = 1
    # the normal matrix of the unscaled Jacobian, scaled after: the column norms are its diagonal, and no
    # scaled copy of J (many residuals by the parameters) is made at every iteration. A normal matrix formed
    # by a difference may round a null column's norm below zero; the floor squared is still a number (a null
    # column scales to zero, not 0 / 0)
    G, Jr = normal(x, r)
    d = np.maximum(np.sqrt(np.maximum(np.diag(G), 0)), 1e-150)
    lam, nu = None, 2.0
    n_small = 0
    fresh = True
    while nfev < max_nfev:
        if fresh:                        # a rejected step keeps G, d and r: only the damping changes
            A = G / np.outer(d, d)       # scaled variables: unit-norm columns
            g = Jr / d
            fresh = False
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
            n_small = n_small + 1 if f - f_new <= ftol * f else 0
            x, r, f = x_new, r_new, f_new
            if n_small >= patience or tiny:
                break
            G, Jr = normal(x, r)
            d = np.maximum(d, np.sqrt(np.maximum(np.diag(G), 0)))
            fresh = True
            lam *= max(1 / 3, 1 - (2 * min(rho, 1.0) - 1) ** 3)  # rho >= 1 gives 1/3 (and never overflows)
            nu = 2.0
        elif tiny:
            break            # not even a tiny step lowers the cost: at the minimum to rounding
        else:
            lam, nu = lam * nu, nu * 2
    return x, nfev


def inverse_normal(J: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A square root S of (J^T J)^-1 = S S^T through the QR factors of J, and a null-space basis.

    The condition number is not squared and variances ``||S^T g||^2`` cannot come out
    negative by round-off. A nearly unidentifiable direction (two almost equal poles with
    large, opposite residues) then gets the large variance it has, where a truncated
    pseudo-inverse of J^T J would drop it and report a falsely narrow interval. A singular J
    gives the pseudo-inverse and a basis of its null space (empty otherwise).
    """
    P = J.shape[1]
    if P == 0:
        return np.zeros((0, 0)), np.zeros((0, 0))
    R = np.linalg.qr(J, mode="r")
    d = np.abs(np.diag(R))
    if d.min() > 1e-13 * d.max():
        return solve_triangular(R, np.eye(P)), np.zeros((P, 0))
    # singular: the data say nothing along the null directions (a mode with no output, a pole
    # at the origin); what depends on them gets no finite interval
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    keep = s > 1e-10 * s[0]
    return Vt[keep].T / s[keep], Vt[~keep].T
