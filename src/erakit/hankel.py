"""Block Hankel matrices of Markov parameters and their truncated SVD.

Block ``(i, j)`` of ``H(s)`` (``rows`` x ``cols`` blocks of size p x q) holds
``h[s + 1 + i + j]``, so ``H(0)`` uses ``h[1] .. h[rows + cols - 1]`` and ``H(1)``
uses ``h[2] .. h[rows + cols]``.

The SVD step is one replaceable piece, :func:`hankel_svd`, with two engines:

* ``"dense"``: the matrix is formed and LAPACK's ``gesdd`` computes its thin SVD;
  exact, O(M^3) time and O(M^2) memory; used for small Hankel matrices.
* ``"randomized"``: the matrix is never formed. :class:`HankelOperator` multiplies
  by ``H(s)`` and ``H(s)^T`` through FFT convolution of the Markov sequence
  (O(L log L) per vector), and a randomized range finder with subspace
  (power) iterations (Halko, Martinsson & Tropp 2011) computes the leading
  singular triplets, iterating until their residuals pass an accuracy check.

``"auto"`` picks dense when the smaller Hankel dimension is at most
:data:`DENSE_MAX`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
from numpy.typing import NDArray
from scipy import fft as sfft

from ._validation import check_choice, check_int
from .exceptions import RealizationError

__all__ = ["DENSE_MAX", "HankelOperator", "HankelSVD", "block_hankel", "hankel_svd"]

#: Largest smaller-dimension of a Hankel matrix the ``"auto"`` engine factors densely.
DENSE_MAX = 400


def block_hankel(h: NDArray[np.float64], rows: int, cols: int, shift: int = 0) -> NDArray[np.float64]:
    """The dense block Hankel matrix ``H(shift)``, shape (rows p, cols q)."""
    L, p, q = h.shape
    if shift + rows + cols > L:
        raise RealizationError(f"a {rows} x {cols} block Hankel matrix H({shift}) needs "
                               f"{shift + rows + cols} Markov parameters; only {L} are available")
    seq = h[shift + 1: shift + rows + cols]  # (rows+cols-1, p, q)
    idx = np.arange(rows)[:, None] + np.arange(cols)[None, :]
    return seq[idx].transpose(0, 2, 1, 3).reshape(rows * p, cols * q)


class HankelOperator:
    """Matrix-free block Hankel matrix ``H(shift)`` with FFT products.

    Parameters
    ----------
    h : ndarray, shape (L, p, q)
        Markov parameters.
    rows, cols : int
        Numbers of block rows and block columns.
    shift : int
        0 for ``H(0)``, 1 for ``H(1)``.

    Notes
    -----
    Row block ``i`` of ``H x`` is ``sum_j g[i + j] x_j`` with ``g[m] = h[shift+1+m]``,
    a correlation; reversing ``x`` turns it into a convolution computed by one
    real FFT of length >= rows + 2 cols - 2. Memory is O(L (p q + k (p + q))) for a
    block of k vectors, linear in the record length.

    Examples
    --------
    >>> import numpy as np
    >>> from erakit.hankel import HankelOperator, block_hankel
    >>> h = np.random.default_rng(0).normal(size=(12, 2, 3))
    >>> op = HankelOperator(h, 5, 6)
    >>> x = np.ones((18, 2))
    >>> bool(np.allclose(op.matmat(x), block_hankel(h, 5, 6) @ x))
    True
    """

    def __init__(self, h: NDArray[np.float64], rows: int, cols: int, shift: int = 0) -> None:
        L, p, q = h.shape
        if shift + rows + cols > L:
            raise RealizationError(f"a {rows} x {cols} block Hankel matrix H({shift}) needs "
                                   f"{shift + rows + cols} Markov parameters; only {L} are available")
        self.rows, self.cols, self.p, self.q = rows, cols, p, q
        self.shape = (rows * p, cols * q)
        g = h[shift + 1: shift + rows + cols]  # length rows+cols-1
        # linear (not circular) convolution of g with a reversed block of either side's length
        self._n_fft = n_fft = sfft.next_fast_len(rows + cols - 2 + max(rows, cols), real=True)
        self._G = sfft.rfft(g, n=n_fft, axis=0)  # (F, p, q)
        self._Gt: NDArray[np.complex128] | None = None  # (F, q, p), made on first use

    def _apply(self, X: NDArray[np.float64], G: NDArray[np.complex128], n_in: int, n_out: int,
               d_in: int, d_out: int) -> NDArray[np.float64]:
        k = X.shape[1]
        out = np.empty((n_out * d_out, k))
        # vectors in chunks so the frequency-domain product (F, d_out, chunk) stays ~64 MiB
        chunk = max(1, int(4e6 // max(1, G.shape[0] * d_out)))
        for a in range(0, k, chunk):
            b = min(k, a + chunk)
            Xb = X[:, a:b].reshape(n_in, d_in, b - a)[::-1]
            Xf = sfft.rfft(Xb, n=self._n_fft, axis=0)
            Y = sfft.irfft(np.matmul(G, Xf), n=self._n_fft, axis=0)
            out[:, a:b] = Y[n_in - 1: n_in - 1 + n_out].reshape(n_out * d_out, b - a)
        return out

    def matmat(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """``H @ X`` for X of shape (cols q, k)."""
        return self._apply(X, self._G, self.cols, self.rows, self.q, self.p)

    def rmatmat(self, Y: NDArray[np.float64]) -> NDArray[np.float64]:
        """``H.T @ Y`` for Y of shape (rows p, k)."""
        if self._Gt is None:
            self._Gt = np.ascontiguousarray(self._G.transpose(0, 2, 1))
        return self._apply(Y, self._Gt, self.rows, self.cols, self.p, self.q)


@dataclass(frozen=True, eq=False)
class HankelSVD:
    """Leading singular triplets of ``H(0)``.

    Attributes
    ----------
    U : ndarray, shape (rows p, k)
    s : ndarray, shape (k,)
        Leading singular values, descending.
    V : ndarray, shape (cols q, k)
    spectrum : ndarray
        All singular values that were computed (``s`` or more), for order selection
        and plots.
    method : str
        ``"dense"`` or ``"randomized"``.
    residual : float
        Largest relative residual ``||H^T u_i - s_i v_i|| / s_1`` over the checked triplets
        (the accuracy check; ``H v_i = s_i u_i`` holds by construction).
    """

    U: NDArray[np.float64]
    s: NDArray[np.float64]
    V: NDArray[np.float64]
    spectrum: NDArray[np.float64]
    method: str
    residual: float


def hankel_svd(h: NDArray[np.float64], rows: int, cols: int, rank: int, *, method: str = "auto",
               tol: float = 1e-12, seed: int = 0) -> HankelSVD:
    """Leading ``rank`` singular triplets of the block Hankel matrix ``H(0)``.

    Parameters
    ----------
    h : ndarray, shape (L, p, q)
        Markov parameters, ``L >= rows + cols``.
    rows, cols : int
        Block rows and block columns.
    rank : int
        Number of triplets wanted (the largest order that may be kept).
    method : {"auto", "dense", "randomized"}
        The SVD engine (see the module notes).
    tol : float
        Target relative residual of the randomized engine; it iterates until
        ``||H^T u_i - s_i v_i|| <= tol * s_1`` holds for every triplet whose singular value
        is above ``1e-9 s_1`` and twice the smallest computed one (values inside a flat noise
        spectrum need not converge), or 60 iterations.
    seed : int
        Seed of the random test matrix (results are reproducible).

    Returns
    -------
    HankelSVD
    """
    check_choice(method, "svd method", ("auto", "dense", "randomized"))
    rank = check_int(rank, "rank", minimum=1)
    L, p, q = h.shape
    M1, M2 = rows * p, cols * q
    rank = min(rank, M1, M2)
    if method == "auto":
        method = "dense" if min(M1, M2) <= DENSE_MAX else "randomized"
    if method == "dense":
        H = block_hankel(h, rows, cols)
        try:
            U, s, Vt = la.svd(H, full_matrices=False, lapack_driver="gesdd", check_finite=False)
        except la.LinAlgError:
            U, s, Vt = la.svd(H, full_matrices=False, lapack_driver="gesvd", check_finite=False)
        U, V = U[:, :rank], Vt[:rank].T
        res = _residual(lambda X: H @ X, U, s[:rank], V)
        return HankelSVD(U, s[:rank], V, s, "dense", res)
    op = HankelOperator(h, rows, cols)
    return _randomized_svd(op, rank, tol=tol, seed=seed)


def _residual(matmat, U, s, V) -> float:
    if not s.size or s[0] == 0:
        return 0.0
    R = matmat(V) - U * s
    return float(np.max(np.linalg.norm(R, axis=0)) / s[0])


def _randomized_svd(op: HankelOperator, rank: int, *, tol: float, seed: int,
                    max_iter: int = 60) -> HankelSVD:
    M1, M2 = op.shape
    ell = min(rank + max(10, rank // 2), M1, M2)
    rng = np.random.default_rng(seed)
    Q, _ = la.qr(op.matmat(rng.standard_normal((M2, ell))), mode="economic")
    res = np.inf
    for it in range(max_iter):
        Z, _ = la.qr(op.rmatmat(Q), mode="economic")  # basis of the row space
        Y = op.matmat(Z)
        Q, R = la.qr(Y, mode="economic")
        # H Z = Q R  =>  the SVD of R gives the Ritz triplets of H on span(Z)
        Ur, s, Vrt = la.svd(R)
        U, V = Q @ Ur[:, :rank], Z @ Vrt[:rank].T
        s_k = s[:rank]
        if s_k[0] == 0:
            raise RealizationError("the Hankel matrix is zero: the Markov parameters carry no response "
                                   "(is the test data all zero?)")
        # left residual ||H^T u_i - s_i v_i|| measures convergence (H v_i = s_i u_i holds by construction)
        R2 = op.rmatmat(U) - V * s_k
        err = np.linalg.norm(R2, axis=0) / s_k[0]
        # Triplets inside a flat (noise) part of the spectrum converge arbitrarily slowly and
        # need not be accurate; those well above the smallest Ritz value converge at rate
        # (s_ell / s_i)^2 per iteration and must pass the check.
        significant = s_k > max(1e-9 * s_k[0], 2.0 * s[-1])
        res = float(np.max(err[significant])) if significant.any() else 0.0
        if res <= tol:
            break
    return HankelSVD(U, s_k, V, s, "randomized", res)
