"""One-step predictions of the innovations form on the records, and their Jacobian (private to
:mod:`erakit.refine`).

The innovations form ``x+ = A x + B u + K e, y = C x + D u + e`` has the predictor

    x^+ = (A - K C) x^ + (B - K D) u + K y,     y^ = C x^ + D u,

and the prediction errors ``e = y - y^`` are white where the model is right: their weighted sum
of squares is the prediction-error (maximum-likelihood) criterion, consistent where the noise is
coloured and where the inputs were taken with a loop closed. ``A, B, C, D`` are the modal
parameters of :mod:`erakit._modal` (so ``A`` stays stable); ``K`` is free, in the same real block
basis; every record has its own offset (and drift) per output and its own initial state.

One evaluation diagonalizes the predictor's ``A - K C`` once and runs one first-order recursion
per mode (``scipy.signal.lfilter``). The Jacobian is exact up to the small matrices' derivatives:
every parameter's sensitivity obeys the same predictor recursion driven by its own forcing, so all
of them go through the same per-mode recursions at once.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from ._modal import Layout, matrices

__all__ = ["Predictor"]

#: An eigenvector basis worse conditioned than this cannot carry the recursion accurately.
MAX_CONDITION = 1e10
#: Parameters whose sensitivities are computed together (memory: this x samples x states).
CHUNK = 24


class Predictor:
    """The innovations form's prediction errors on the records, for the parameter vector

    ``[modal parameters, free D entries, K (n x p, row-major), offsets (record-major),
    drifts (record-major, with ``trend``), initial states (record-major, n each)]``.

    Dead times shift each record: input j by ``din[j]`` samples, output a is compared ``dout[a]``
    samples late; rows are the samples every output has (``N - max(dout)`` per record).

    ``measured`` (records with a bridged gap): per record which samples' outputs were measured. The
    prediction errors of the others count zero (in the criterion and the Jacobian); the predictor
    runs through them on the records' fill-ins (the straight line across the gap), an
    approximation of skipping its correction there that a short gap hardly shows.
    """

    def __init__(self, lay: Layout, dus, ys, din, dout, trend: bool, measured=None):
        self.lay, self.trend = lay, trend
        p, q = lay.p, lay.q
        self.n = sum(1 if k == "real" else 2 for k in lay.kinds)
        n_exp = len(dus)
        din, dout = np.asarray(din, dtype=np.int64), np.asarray(dout, dtype=np.int64)
        self.v, self.y, self.tau = [], [], []
        for du, y in zip(dus, ys):
            N = du.shape[0]
            T = N - int(dout.max(initial=0))
            v = np.zeros((T, q))
            for j in range(q):
                v[din[j]:, j] = du[: max(T - din[j], 0), j]
            self.v.append(v)
            self.y.append(np.column_stack([y[dout[a]: dout[a] + T, a] for a in range(p)]))
            # a drift's time from the record's middle, in record lengths (as the output-error fit's)
            self.tau.append(np.column_stack([(np.arange(T) + dout[a] - (N - 1) / 2) / N for a in range(p)]))
        self.sizes = [v.shape[0] for v in self.v]
        # per record the weight of every prediction error (p, T): output a's row t is its sample dout[a] + t
        self.mask = None if measured is None else [
            np.ones((p, T)) if m is None else np.array([m[dout[a]: dout[a] + T] for a in range(p)], float)
            for m, T in zip(measured, self.sizes)]
        # the prediction errors each record counts per output (p,), and all records together
        self.record_counts = [np.full(p, float(T)) for T in self.sizes] if self.mask is None else \
            [m.sum(axis=1) for m in self.mask]
        self.counts = np.sum(self.record_counts, axis=0)
        self.n_d = int(lay.d_mask.sum())
        self.i_k = lay.n_modal + self.n_d
        self.i_off = self.i_k + self.n * p
        self.i_drift = self.i_off + n_exp * p
        self.i_x0 = self.i_drift + (n_exp * p if trend else 0)
        self.n_params = self.i_x0 + n_exp * self.n

    # ---------------------------------------------------------------- pieces
    def unpack(self, th):
        """``A, B, C, D, K``, the levels (records, p, T) and initial states (records, n) of ``th``."""
        p, n = self.lay.p, self.n
        A, B, C, D = matrices(th, self.lay)
        K = th[self.i_k: self.i_off].reshape(n, p)
        n_exp = len(self.v)
        off = th[self.i_off: self.i_drift].reshape(n_exp, p)
        drift = th[self.i_drift: self.i_x0].reshape(n_exp, p) if self.trend else np.zeros((n_exp, p))
        x0 = th[self.i_x0:].reshape(n_exp, n)
        return A, B, C, D, K, off, drift, x0

    def _modes(self, Ab):
        """How to run the recursion ``x+ = Ab x + g``: ``("modal", lam, V, Vi, w)`` with the eigenvalues
        of the real modes and of one of each complex pair, their eigenvectors ``V`` (n, m), the rows of
        the inverse ``Vi`` (m, n) and weights ``w`` (1 for a real mode, 2 for a pair: ``x = Re(V (w
        xi))``); ``("direct", Ab)`` where the eigenvectors are too ill-conditioned (repeated poles, a
        pair at the origin) to carry it; None where the recursion is unstable."""
        if not np.all(np.isfinite(Ab)):
            return None       # a trial step that overflowed: no decrease, the solver rejects it
        # a mode at z = 1 (a drift the model holds) leaves the predictor marginal: allow it to grow
        # by at most e over the longest record, which the recursion carries without harm
        limit = 1.0 + 1.0 / max(self.sizes)
        try:
            lam, V = np.linalg.eig(Ab)
        except np.linalg.LinAlgError:
            return None
        if np.max(np.abs(lam), initial=0.0) > limit:
            return None
        if np.linalg.cond(V) > MAX_CONDITION:
            return ("direct", Ab)
        Vi = np.linalg.inv(V)
        # a pair's partner carries the conjugate state (real forcing, real initial state): run the member
        # with the positive imaginary part, twice; a real eigenvalue (exactly real from LAPACK) once
        keep = lam.imag >= 0
        w = np.where(lam.imag[keep] > 0, 2.0, 1.0)
        return ("modal", lam[keep], V[:, keep], Vi[keep], w)

    @staticmethod
    def _filter(m, G, x0, C=None):
        """The states of ``x+ = Ab x + g`` for forcings G (S, n, T) from x0 (S, n): (S, n, T); with ``C``
        (r, n), ``C x`` (S, r, T) instead (cheaper than the states where r < n)."""
        if m[0] == "direct":
            Ab = m[1]
            out = np.empty(G.shape)
            x = x0.astype(float)
            for t in range(G.shape[2]):
                out[:, :, t] = x
                x = x @ Ab.T + G[:, :, t]
            return out if C is None else C @ out
        _, lam, V, Vi, w = m
        xi = np.empty((G.shape[0], lam.size, G.shape[2]), dtype=complex)
        Gm, x0m = Vi @ G, x0 @ Vi.T
        for i, l in enumerate(lam):
            if l.imag == 0:
                xi[:, i] = signal.lfilter([0.0, 1.0], [1.0, -l.real], Gm[:, i].real, axis=-1,
                                          zi=x0m[:, i: i + 1].real)[0]
            else:
                xi[:, i] = signal.lfilter([0.0, 1.0], [1.0, -l], Gm[:, i], axis=-1, zi=x0m[:, i: i + 1])[0]
        return ((V * w if C is None else (C @ V) * w) @ xi).real

    def predict(self, th, m=None):
        """Per record: the states ``x^`` (n, T), the prediction errors (p, T; also where an output was not
        measured: the recursion's own); None for an unstable predictor.
        ``m``: the predictor's :meth:`_modes` where the caller has them already."""
        A, B, C, D, K, off, drift, x0 = self.unpack(th)
        m = self._modes(A - K @ C) if m is None else m
        if m is None:
            return None
        Bb = B - K @ D
        out = []
        for e, (v, y, tau) in enumerate(zip(self.v, self.y, self.tau)):
            z = y - off[e] - drift[e] * tau                      # (T, p)
            x = self._filter(m, (Bb @ v.T + K @ z.T)[None], x0[e][None])[0]
            out.append((x, z.T - C @ x - D @ v.T))
        return out

    def gain_start(self, th) -> NDArray[np.float64]:
        """A first gain ``K`` (n, p) for ``th`` with ``K = 0``: the least-squares fit of the simulation
        errors ``r`` by ``C sum_k A^(k-1) K r(t - k)`` (the innovations form driven by the errors
        instead of the innovations, which is linear in ``K``: the first step of Hannan and
        Rissanen's regression), halved until the predictor ``A - K C`` is stable."""
        p, n = self.lay.p, self.n
        A, B, C, D, K, off, drift, x0 = self.unpack(th)
        pred = self.predict(th)
        m = self._modes(A)
        if pred is None or m is None or not n:
            return np.zeros((n, p))
        w = 1.0 / np.maximum(np.sqrt(np.mean(np.concatenate([r for _, r in pred], axis=1) ** 2, axis=1)), 1e-300)
        rows, target = [], []
        for e, (_, r) in enumerate(pred):
            if self.mask is not None:      # an error not measured drives nothing and is no target
                r = r * self.mask[e]
            T = r.shape[1]
            # the state response to e_i r_a for every state i and output a: (n p, n, T)
            G = np.zeros((n * p, n, T))
            for i in range(n):
                for a in range(p):
                    G[i * p + a, i] = r[a]
            # regressor of K[i, a] on output b: (C z_ia)_b, each output in its error's units
            CZ = self._filter(m, G, np.zeros((n * p, n)), C * w[:, None])           # (n p, p, T)
            reg = CZ.transpose(1, 2, 0).reshape(p * T, n * p)
            rows.append(reg)
            target.append((r * w[:, None]).reshape(-1))
        X, z = np.vstack(rows), np.concatenate(target)
        scale = np.maximum(np.linalg.norm(X, axis=0), 1e-300)
        K = (np.linalg.lstsq(X / scale, z, rcond=1e-10)[0] / scale).reshape(n, p)
        for _ in range(30):
            if np.all(np.isfinite(K)) and self._modes(A - K @ C) is not None:
                return K
            K = K / 2
        return np.zeros((n, p))

    def residuals(self, th) -> NDArray[np.float64]:
        """Prediction errors (p, rows), stacked over records; infinite for an unstable predictor."""
        pred = self.predict(th)
        if pred is None:
            return np.full((self.lay.p, sum(self.sizes)), np.inf)
        if self.mask is not None:   # the errors of outputs not measured count zero (the predictor ran through)
            return np.concatenate([err * m for (_, err), m in zip(pred, self.mask)], axis=1)
        return np.concatenate([err for _, err in pred], axis=1)

    def split(self, r: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """Stacked rows (last axis) -> one array per record."""
        return np.split(r, np.cumsum(self.sizes)[:-1], axis=-1)

    # ---------------------------------------------------------------- Jacobian
    def _matrix_derivatives(self, th, cols):
        """d(A, B, C, D)/d theta for the modal and D columns among ``cols`` (central differences on the
        small matrices: exact to rounding for the linear entries, to ~1e-10 for the poles)."""
        out = []
        for k in cols:
            h = 1e-6 * max(1.0, abs(th[k]))
            tp, tm = th.copy(), th.copy()
            tp[k] += h
            tm[k] -= h
            Mp, Mm = matrices(tp, self.lay), matrices(tm, self.lay)
            out.append([(a - b) / (2 * h) for a, b in zip(Mp, Mm)])
        return out

    def jacobian(self, th, cols: NDArray[np.int64]) -> NDArray[np.float64]:
        """``d residual / d theta[cols]``, (p, rows, len(cols)); None for an unstable predictor.

        Every sensitivity obeys the predictor's recursion, ``dx+ = (A - K C) dx + f``, with the
        direct part ``delta`` of the error's derivative: ``d err = delta - C dx``, ``delta = -dC x -
        dD u - d level``, ``f = dA x + dB u + dK err + K delta`` (and ``dx(0) = d x0``).
        """
        p, n = self.lay.p, self.n
        A, B, C, D, K, off, drift, x0 = self.unpack(th)
        m = self._modes(A - K @ C)
        if m is None:
            return None
        pred = self.predict(th, m)
        cols = np.asarray(cols, dtype=np.int64)
        mat = cols[cols < self.i_k]
        dM = self._matrix_derivatives(th, mat)
        dA, dB, dC, dD = (np.array([d[i] for d in dM]).reshape(len(mat), *shape)
                          for i, shape in enumerate([(n, n), (n, self.lay.q), (p, n), (p, self.lay.q)]))
        J = np.zeros((p, sum(self.sizes), cols.size))
        starts = np.cumsum([0] + self.sizes)
        # the gain's columns, in the modal basis: K_ia forces e_i err_a, so its output sensitivity is
        # sum_m (C V)_bm Vi_mi phi_m(err_a), the n p columns from p recursions per mode
        is_k = (cols >= self.i_k) & (cols < self.i_off) if m[0] == "modal" else np.zeros(cols.size, bool)
        at_k, at_rest = np.flatnonzero(is_k), np.flatnonzero(~is_k)
        rest = cols[at_rest]
        for e, ((x, err), v, tau) in enumerate(zip(pred, self.v, self.tau)):
            T = v.shape[0]
            rows = slice(starts[e], starts[e + 1])
            if at_k.size:
                J[:, rows, at_k] = self._gain_columns(m, C, err, cols[at_k] - self.i_k)
            for c0 in range(0, rest.size, CHUNK):
                chunk = rest[c0: c0 + CHUNK]
                S = chunk.size
                delta = np.zeros((S, p, T))
                force = np.zeros((S, n, T))
                dx0 = np.zeros((S, n))
                sel = np.flatnonzero(chunk < self.i_k)
                if sel.size:
                    at = c0 + sel          # positions of these columns among ``mat`` (mat comes first)
                    delta[sel] = -(dC[at] @ x) - dD[at] @ v.T
                    force[sel] = dA[at] @ x + dB[at] @ v.T
                for s_, k in zip(range(S), chunk.tolist()):
                    if k < self.i_k:
                        continue
                    if k < self.i_off:
                        i, a = divmod(k - self.i_k, p)
                        force[s_, i] = err[a]
                    elif k < self.i_drift:
                        f, a = divmod(k - self.i_off, p)
                        if f == e:
                            delta[s_, a] = -1.0
                    elif k < self.i_x0:
                        f, a = divmod(k - self.i_drift, p)
                        if f == e:
                            delta[s_, a] = -tau[:, a]
                    else:
                        f, i = divmod(k - self.i_x0, n)
                        if f == e:
                            dx0[s_, i] = 1.0
                force += K @ delta
                J[:, rows, at_rest[c0: c0 + S]] = (delta - self._filter(m, force, dx0, C)).transpose(1, 2, 0)
            if self.mask is not None:
                J[:, rows] *= self.mask[e][:, :, None]
        return J

    def _gain_columns(self, m, C, err, flat) -> NDArray[np.float64]:
        """``d err / d K`` (p, T, len(flat)) for the gain entries ``flat`` (row-major in (n, p)) of a
        record with prediction errors ``err`` (p, T), the predictor's recursion in modes ``m``."""
        _, lam, V, Vi, w = m
        phi = np.empty((lam.size, *err.shape), dtype=complex)        # (modes, p, T): err_a filtered
        for i, l in enumerate(lam):
            if l.imag == 0:
                phi[i] = signal.lfilter([0.0, 1.0], [1.0, -l.real], err, axis=-1)
            else:
                phi[i] = signal.lfilter([0.0, 1.0], [1.0, -l], err.astype(complex), axis=-1)
        p = err.shape[0]
        state, out = np.divmod(flat, p)
        P = ((C @ V) * w)[:, :, None] * Vi[None, :, state]              # (p, modes, columns)
        J = np.empty((p, err.shape[1], flat.size))
        for a in range(p):       # column c of output a's error: -Re sum_m P[b, m, c] phi[m, a, t]
            sel = np.flatnonzero(out == a)
            if sel.size:
                J[:, :, sel] = -(P[:, :, sel].transpose(0, 2, 1) @ phi[:, a]).real.transpose(0, 2, 1)
        return J
