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
  Where they have not after :data:`LANCZOS_AFTER` sweeps (a flat, noisy
  spectrum, on which subspace iteration crawls), the same operator goes to
  PROPACK's Lanczos bidiagonalization (scipy's ``svds``), reported as
  ``"lanczos"``; exactly low-rank matrices, on which Lanczos breaks down, stay
  with the subspace iteration.

``"auto"`` picks dense when the smaller Hankel dimension is at most
:data:`DENSE_MAX`.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg as la
from numpy.typing import NDArray
from scipy import fft as sfft

from ._progress import tick
from ._validation import check_choice, check_int
from .exceptions import RealizationError

__all__ = ["DENSE_MAX", "HankelOperator", "HankelSVD", "SvdCache", "block_hankel", "hankel_svd"]

#: Largest smaller-dimension of a Hankel matrix the ``"auto"`` engine factors densely.
DENSE_MAX = 400

_WORKERS = os.cpu_count() or 1

try:  # FFTW (the "fast" extra) runs the long transforms several times faster than pocketfft
    import pyfftw
    import pyfftw.interfaces.scipy_fft as _FFTW

    pyfftw.interfaces.cache.enable()
except ImportError:  # pragma: no cover - depends on the install
    _FFTW = None


def _fft_backend():
    """scipy.fft's backend for a long one-off transform: FFTW where installed."""
    return sfft.set_backend(_FFTW) if _FFTW is not None else contextlib.nullcontext()

#: Subspace-iteration sweeps after which an unconverged randomized SVD hands over to Lanczos.
LANCZOS_AFTER = 1
#: Smaller Hankel dimension from which Lanczos is tried before any subspace iteration.
LANCZOS_FIRST = 20_000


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
        # a circular convolution of length >= len(g) leaves the outputs we keep (the "valid" part
        # of the correlation) free of wrap-around
        self._n_fft = n_fft = sfft.next_fast_len(rows + cols - 1, real=True)
        # transforms along the last axis (contiguous): (p, q, F) for H, (q, p, F) for H^T
        # FFTW's scipy interface costs ~1 ms a call: worth it only on a long transform
        with _fft_backend() if n_fft * p * q >= 2 ** 16 else contextlib.nullcontext():
            self._G = np.ascontiguousarray(sfft.rfft(g, n=n_fft, axis=0).transpose(1, 2, 0))
        self._Gt: NDArray[np.complex128] | None = None  # made on first use
        self._plans: dict[tuple[int, int, int], Any] = {}

    def _apply(self, X: NDArray[np.float64], G: NDArray[np.complex128], n_in: int, n_out: int,
               d_in: int, d_out: int) -> NDArray[np.float64]:
        k = X.shape[1]
        F = G.shape[-1]
        tick(k)
        out = np.empty((n_out * d_out, k))
        # vectors in chunks so the frequency-domain block (d_in + d_out, chunk, F) stays ~64 MiB
        chunk = max(1, int(4e6 // max(1, F * (d_in + d_out))))
        for a in range(0, k, chunk):
            b = min(k, a + chunk)
            Xb = X[:, a:b].reshape(n_in, d_in, b - a)[::-1].transpose(1, 2, 0)   # (d_in, m, n_in)
            # big blocks of transforms use every core; a single long vector (a Lanczos step) does
            # not: BLAS threads still spinning from the reorthogonalization would fight the FFT's
            # (measured: 200,000-point products ~2x slower inside PROPACK with two FFT threads)
            workers = _WORKERS if F * d_in * (b - a) > 2 ** 20 else 1
            plan = self._plan(d_in, d_out, b - a, workers) if _FFTW is not None else None
            if plan is not None:
                Y = self._planned(plan, Xb, G, n_in, n_out, d_in)
            else:
                Xf = sfft.rfft(Xb, n=self._n_fft, axis=-1, workers=workers)           # (d_in, m, F)
                if d_in * d_out <= 16:
                    Yf = G[:, 0, None, :] * Xf[None, 0]
                    for j in range(1, d_in):
                        Yf += G[:, j, None, :] * Xf[None, j]
                else:  # many signals: one batched product per frequency
                    Yf = np.matmul(G.transpose(2, 0, 1), Xf.transpose(2, 0, 1)).transpose(1, 2, 0)
                Y = sfft.irfft(Yf, n=self._n_fft, axis=-1, workers=workers)[..., n_in - 1: n_in - 1 + n_out]
            # one strided copy into the (block, signal, vector) layout of the result
            out.reshape(n_out, d_out, k)[:, :, a:b] = Y.transpose(2, 0, 1)
        return out

    def _plan(self, d_in: int, d_out: int, m: int, workers: int):
        """FFTW plans (and their aligned buffers) for blocks of m vectors, made once per shape.

        Only long transforms are planned: short ones cost less than the bookkeeping.
        """
        if self._n_fft * d_in * m < 2 ** 16:
            return None
        key = (d_in, d_out, m)
        if key not in self._plans:
            n, F = self._n_fft, self._n_fft // 2 + 1
            a_in = pyfftw.zeros_aligned((d_in, m, n), dtype="float64")
            a_out = pyfftw.empty_aligned((d_in, m, F), dtype="complex128")
            b_in = pyfftw.empty_aligned((d_out, m, F), dtype="complex128")
            b_out = pyfftw.empty_aligned((d_out, m, n), dtype="float64")
            fwd = pyfftw.FFTW(a_in, a_out, axes=(-1,), flags=("FFTW_ESTIMATE",), threads=workers)
            bwd = pyfftw.FFTW(b_in, b_out, axes=(-1,), direction="FFTW_BACKWARD",
                              flags=("FFTW_ESTIMATE", "FFTW_DESTROY_INPUT"), threads=workers)
            self._plans[key] = (fwd, bwd, np.empty((d_out, m, F), dtype=complex))
        return self._plans[key]

    @staticmethod
    def _planned(plan, Xb, G, n_in: int, n_out: int, d_in: int) -> NDArray[np.float64]:
        fwd, bwd, tmp = plan
        fwd.input_array[..., :n_in] = Xb          # the zero padding stays from the first call
        Xf = fwd()
        Yf = bwd.input_array
        np.multiply(G[:, 0, None, :], Xf[None, 0], out=Yf)
        for j in range(1, d_in):
            np.multiply(G[:, j, None, :], Xf[None, j], out=tmp)
            Yf += tmp
        return bwd()[..., n_in - 1: n_in - 1 + n_out]

    def matmat(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """``H @ X`` for X of shape (cols q, k)."""
        return self._apply(X, self._G, self.cols, self.rows, self.q, self.p)

    def rmatmat(self, Y: NDArray[np.float64]) -> NDArray[np.float64]:
        """``H.T @ Y`` for Y of shape (rows p, k)."""
        if self._Gt is None:
            self._Gt = np.ascontiguousarray(self._G.transpose(1, 0, 2))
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
               tol: float = 1e-12, seed: int = 0, cache: SvdCache | None = None) -> HankelSVD:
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
    cache : SvdCache, optional
        Answer from (and keep in) this cache: repeated requests on one matrix share one SVD.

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
    key = cache.key(h, rows, cols, method, tol, seed) if cache is not None else None
    hit = cache.get(key, rank) if key is not None else None
    if hit is not None:
        return hit
    out = _hankel_svd(h, rows, cols, rank, method, tol, seed)
    if key is not None:
        cache.put(key, out)
    return out


class SvdCache:
    """Leading singular triplets of Hankel matrices already factored, shared by later requests.

    An order scan realizes one Hankel matrix at several orders: given to
    :func:`hankel_svd` (or :func:`erakit.era`), the cache answers a request from an earlier,
    larger one on the same matrix (keyed on the Markov parameters' bytes, so never a wrong
    hit). Shared factors are read-only. Matrices with more than ``MAX_SIZE`` rows plus
    columns are not kept (their factors are large). A plain call without a cache never sees
    a cached factorization.
    """

    MAX_SIZE = 20_000

    def __init__(self) -> None:
        self._store: dict[tuple, HankelSVD] = {}

    def key(self, h: NDArray[np.float64], rows: int, cols: int, *options: Any) -> tuple | None:
        """The key of a request, or None for a matrix too large to keep."""
        L, p, q = h.shape
        if rows * p + cols * q > self.MAX_SIZE:
            return None
        return (np.ascontiguousarray(h).tobytes(), h.shape, rows, cols, *options)

    def get(self, key: tuple, rank: int) -> HankelSVD | None:
        """The leading ``rank`` triplets, if a request for at least as many was kept."""
        hit = self._store.get(key)
        if hit is None or hit.s.size < rank:
            return None
        return replace(hit, U=hit.U[:, :rank], s=hit.s[:rank], V=hit.V[:, :rank])

    def put(self, key: tuple, svd: HankelSVD) -> None:
        for a in (svd.U, svd.s, svd.V, svd.spectrum):
            a.setflags(write=False)      # shared with later callers: nobody may change it
        self._store[key] = svd


def _hankel_svd(h, rows, cols, rank, method, tol, seed) -> HankelSVD:
    L, p, q = h.shape
    M1, M2 = rows * p, cols * q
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
    if min(M1, M2) >= LANCZOS_FIRST:
        # at this size even one sweep of block products is seconds: Lanczos first, and the
        # subspace iteration only where it breaks down (exactly low-rank data)
        lz = _lanczos_svd(op, rank, None, seed)
        if lz is not None and lz.residual <= max(tol, 1e-10):
            return lz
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
    Y = op.matmat(rng.standard_normal((M2, ell)))
    res = np.inf
    for it in range(max_iter):
        # subspace iteration Q <- orth(H H^T Q), two products per sweep: with B = Q^T H = W^T,
        # the SVD of B gives the Ritz triplets, and H V (the next sweep's start) is also the
        # right residual H v_i - s_i u_i, so the accuracy check costs no extra product
        Q, _ = la.qr(Y, mode="economic", check_finite=False)
        W = op.rmatmat(Q)                                   # H^T Q, (M2, ell)
        Qw, Rw = la.qr(W, mode="economic", check_finite=False)
        Ub, s, Vrt = la.svd(Rw.T, check_finite=False)       # B = Rw^T Qw^T
        V_all = Qw @ Vrt.T
        Y = op.matmat(V_all)
        if s[0] == 0:
            raise RealizationError("the Hankel matrix is zero: the Markov parameters carry no response "
                                   "(is the test data all zero?)")
        U_all = Q @ Ub
        err = np.linalg.norm(Y[:, :rank] - U_all[:, :rank] * s[:rank], axis=0) / s[0]
        # Triplets inside a flat (noise) part of the spectrum converge arbitrarily slowly and
        # need not be accurate; those well above the smallest Ritz value converge at rate
        # (s_ell / s_i)^2 per iteration and must pass the check.
        s_k = s[:rank]
        # An empty set is no convergence: early sweeps of a large noisy matrix underestimate
        # every value alike (the dominant directions have not emerged yet).
        significant = s_k > max(1e-9 * s_k[0], 2.0 * s[-1])
        res = float(np.max(err[significant])) if significant.any() else float(np.max(err))
        if res <= tol and significant.any():
            break
        if it + 1 == LANCZOS_AFTER and min(M1, M2) > 2 * ell:
            # a flat (noisy) spectrum: subspace iteration would crawl at (s_ell / s_i)^2 per sweep;
            # Lanczos bidiagonalization converges far faster there
            lz = _lanczos_svd(op, rank, U_all[:, 0], seed)
            if lz is not None and lz.residual <= max(tol, float(np.max(err))):
                return replace(lz, spectrum=np.concatenate([lz.s, s[rank:]]))
    return HankelSVD(U_all[:, :rank], s_k, V_all[:, :rank], s, "randomized", res)


def _lanczos_svd(op: HankelOperator, rank: int, v0: NDArray[np.float64] | None, seed: int) -> HankelSVD | None:
    """PROPACK (Lanczos bidiagonalization with partial reorthogonalization) through scipy's svds.

    Returns None where it breaks down (an exactly low-rank matrix exhausts its Krylov space);
    the caller keeps its own triplets then.
    """
    from scipy.sparse.linalg import LinearOperator, svds

    lin = LinearOperator(op.shape, dtype=float, matvec=lambda x: op.matmat(x.reshape(-1, 1)).ravel(),
                         rmatvec=lambda y: op.rmatmat(y.reshape(-1, 1)).ravel(),
                         matmat=op.matmat, rmatmat=op.rmatmat)
    try:
        # PROPACK's own stopping test is on the singular values (1e-8 relative here); the
        # triplets' residual, checked below, is what is reported and judged
        U, s, Vt = svds(lin, k=rank, solver="propack", v0=v0, random_state=seed, tol=1e-4)
    except (np.linalg.LinAlgError, ValueError, RuntimeError):
        return None
    order = np.argsort(-s)
    U, s, V = U[:, order], s[order], Vt[order].T
    if not s.size or s[0] <= 0:
        return None
    res = _residual(op.matmat, U, s, V)
    return HankelSVD(U, s, V, s, "lanczos", res)
