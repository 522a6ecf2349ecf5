"""Simulation of the modal model on the records, with its Jacobian (private to :mod:`erakit.refine`).

:class:`Simulator` gives the outputs on all records and their derivatives from each
mode's scalar responses to each input, so one evaluation costs O(N) per mode and input;
:func:`project` solves every output's linear parameters at given poles (variable projection).
The rest are the fit's pieces on the simulator's rows: the weights of records and outputs
(:func:`row_weights`, :func:`weigh`), the initial states to start from (:func:`rest_states`,
:func:`start_states`) and the asymptotic covariance (:func:`parameter_covariance`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import linalg, signal

from ._modal import Layout, modes
from ._numerics import inverse_normal, least_squares_rows, levenberg_marquardt, measurement_std, reached

__all__ = ["Response", "SETTLE_TOL", "Simulator", "alike", "ar_covariance", "ar_start", "fir", "input_changes",
           "linear_columns", "parameter_covariance", "pooled_weights", "project", "projected_normal", "record_rms",
           "rest_states", "row_weights", "settled_tails", "solve", "start_states", "weigh"]

#: A record's tail counts as settled once every mode has decayed to this fraction of its amplitude.
SETTLE_TOL = 1e-6


class Response:
    """Zero-state responses of one record's input deviations through the modes' filters.

    A mode's state responds to input j through ``1 / (q - z)`` and its pole derivative through
    ``1 / (q - z)^2``, whose impulse responses are the sequences ``z^(k-1)`` and ``(k-1) z^(k-2)``.
    Piecewise-constant inputs with few changes (step tests, staircases) are a sum of shifted,
    scaled step responses: ``x[k] = sum_c S[k - k_c] du_c`` with ``S`` the cumulative sequence,
    O(N) per change and exact. Anything else runs the first-order recursion of each mode
    (``scipy.signal.lfilter``, the derivative the same filter applied twice): O(N) per mode, where
    a convolution by FFT costs O(N log N) per sequence and input.
    """

    # a change costs about one pass over the sequences; a recursion about one pass per mode
    MAX_CHANGES = 12

    def __init__(self, du: NDArray[np.float64]):
        self.N, self.q = du.shape
        at, jumps = input_changes(du)
        self.changes = [(int(k), jumps[k]) for k in at] if at.size <= self.MAX_CHANGES else None
        self.moving = [j for j in range(self.q) if np.any(du[:, j])]
        # the moving inputs as rows (each sequence contiguous, as the responses are laid out), and complex
        # for the pairs' recursions: made once, not at every evaluation
        self.du = np.ascontiguousarray(du[:, self.moving].T) if self.changes is None else None
        self.du_complex = self.du.astype(complex) if self.du is not None else None

    def __call__(self, g: NDArray[np.float64], zr: NDArray[np.float64], r_seq: NDArray[np.int64],
                 zp: NDArray[np.complex128], p_seq: NDArray[np.int64], which: str = "values",
                 rows: NDArray[np.int64] | None = None, out: NDArray[np.float64] | None = None,
                 have_values: bool = False, ins: tuple[NDArray[np.bool_], NDArray[np.bool_]] | None = None
                 ) -> NDArray[np.float64]:
        """Each input's responses, (len(rows), q, N), to the sequences ``g`` (S, n >= N) that the real
        poles ``zr`` (rows ``r_seq``, and ``r_seq + 1``: value and derivative) and the pairs' poles
        ``zp`` (rows ``p_seq``, ``p_seq + 1``: real and imaginary part of the value; ``p_seq + 2``,
        ``p_seq + 3``: of the derivative) generate; ``rows`` those of ``which`` ("values",
        "derivatives" or "all"), ascending (:func:`sequence_rows`, which the caller may pass).
        ``out`` (recursions only): an array (S, q, N) whose rows ``rows`` are written instead, in place
        (its other rows untouched), and returned; ``have_values``: ``out`` holds these poles' values rows
        already (the derivatives are filtered from them). ``ins`` (recursions only): the inputs each real
        mode and each pair connects, (R, q) and (P, q); the responses to the others are left zero (a mode of
        one channel is driven by one input: its input vector is zero elsewhere, and those entries are no
        parameters)."""
        rows = sequence_rows(r_seq, p_seq, which) if rows is None else rows
        N = self.N
        if out is not None and self.changes is None:
            x, at = out, {int(r): int(r) for r in rows}
        else:
            x, at = np.zeros((rows.size, self.q, N)), {int(r): i for i, r in enumerate(rows)}
        if not self.moving or not rows.size:
            return x
        if self.changes is not None:
            S = np.cumsum(g[rows, :N], axis=1)
            for k, jump in self.changes:
                for j in self.moving:
                    if jump[j]:
                        x[:, j, k:] += jump[j] * S[:, : N - k]
            return x
        mv = self.moving
        values, derivatives = which in ("values", "all"), which in ("derivatives", "all")
        # the derivatives of values already in ``out`` (the same poles' values pass): filtered from them, the
        # same numbers as filtering the inputs again, one recursion fewer per mode
        held = have_values and out is not None and not values

        def driving(kind: int, m: int) -> tuple[list[int], Any]:
            """The moving inputs real mode (``kind`` 0) or pair (1) ``m`` connects, and their rows of ``self.du``
            (a slice of all of them where it connects every one: the arrays as they are)."""
            if ins is None or ins[kind][m][mv].all():
                return mv, slice(None)
            sel = ins[kind][m][mv]
            return [j for j, s in zip(mv, sel) if s], sel

        for m, (i, z) in enumerate(zip(r_seq, zr)):
            cols, sel = driving(0, m)
            if not cols:
                continue
            # through 1 / (q - z)
            f = x[int(i)][cols] if held else signal.lfilter([0.0, 1.0], [1.0, -z], self.du[sel], axis=-1)
            if values:
                x[at[int(i)]][cols] = f
            if derivatives:
                x[at[int(i) + 1]][cols] = signal.lfilter([0.0, 1.0], [1.0, -z], f, axis=-1)
        for m, (i, z) in enumerate(zip(p_seq, zp)):
            cols, sel = driving(1, m)
            if not cols:
                continue
            if held:
                f = np.empty((len(cols), N), complex)
                f.real, f.imag = x[int(i)][cols], x[int(i) + 1][cols]
            else:
                f = signal.lfilter([0.0, 1.0], [1.0, -z], self.du_complex[sel], axis=-1)
            if values:
                x[at[int(i)]][cols], x[at[int(i) + 1]][cols] = f.real, f.imag
            if derivatives:
                f = signal.lfilter([0.0, 1.0], [1.0, -z], f, axis=-1)
                x[at[int(i) + 2]][cols], x[at[int(i) + 3]][cols] = f.real, f.imag
        return x


def fir(c: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``x`` (..., N) through the filter ``c[0] + c[1] q^-1 + ...`` from zero history along its last axis:
    ``scipy.signal.lfilter(c, [1.0], x, axis=-1)`` in shifted products (for an FIR filter lfilter runs a
    Python-level convolution per row, and the whitening filters have a few taps on many rows)."""
    out = c[0] * x
    for i in range(1, min(len(c), x.shape[-1] + 1)):
        out[..., i:] += c[i] * x[..., :-i]
    return out


def input_changes(du: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The samples where a record's input deviations ``du`` (N, q) change (from zero before the record),
    and the changes (N, q)."""
    jumps = np.diff(du, axis=0, prepend=np.zeros((1, du.shape[1])))
    return np.flatnonzero(np.any(jumps != 0, axis=1)), jumps


def sequence_rows(r_seq: NDArray[np.int64], p_seq: NDArray[np.int64], which: str) -> NDArray[np.int64]:
    """The rows of the modes' sequences that hold their values (``which="values"``: a real mode's
    first row, a pair's first two), their pole derivatives (the others) or "all", ascending."""
    if which == "all":
        return np.sort(np.concatenate([sequence_rows(r_seq, p_seq, w) for w in ("values", "derivatives")]))
    d = 0 if which == "values" else 1
    return np.sort(np.concatenate([np.asarray(r_seq, np.int64) + d, np.asarray(p_seq, np.int64) + 2 * d,
                                   np.asarray(p_seq, np.int64) + 2 * d + 1]))


class Simulator:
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
    With initial states (raw records), a mode's state in record e also has the free part
    ``x0 z^k`` from the record's first sample: the sequence ``z^(k-1)`` one sample on (no
    convolution), its pole derivative ``k z^(k-1)`` the derivative sequence one sample on.

    ``tails`` (raw records, :func:`settled_tails`): per record the multiplicity ``m`` of its last row
    and the outputs' sum of squares about their mean over the samples that row stands for. Where
    the model is constant over a settled tail, the tail's squared residuals are
    ``sum (y_k - mean)^2 + m (mean - model)^2``: one row, scaled by ``sqrt(m)`` in the data and in
    every regressor (:meth:`fitted`), plus a constant (:meth:`tail_cost`), exactly, while every mode
    decays within ``window`` samples (:meth:`settled`).

    ``white`` (coloured noise): per output the coefficients ``[1, -a_1, .., -a_k]`` of a stationary
    autoregression ``A_a(q) v_a = e_a`` of its noise. Every fitted row of output a, data and regressors
    alike, is then whitened within each record (:meth:`whiten`): from row k on by the filter
    ``A_a(q)``, the first k rows by the inverse Cholesky factor of their stationary covariance
    (:func:`ar_start`). The residuals are then the innovations, and the least squares plus each
    record's ``log det`` of that covariance (``ar_start``'s, which BIC adds) is the exact Gaussian
    likelihood of an output-error plant with that noise. Not with compressed tails (a filtered tail
    is no longer one row).

    ``measured`` (records with a bridged gap, :attr:`~erakit.data.Experiment.missing`): per record
    which samples' outputs were measured. Every fitted row that involves an output not measured
    (a difference across it, a whitening filter's window over it) has weight zero in data and
    regressors alike, and the rows each record stands for are those left; the simulation runs
    through the gap on the inputs, so the state carries across it. Not with compressed tails.
    """

    def __init__(self, lay: Layout, dus, ys, din, dout, raw: bool,
                 tails: Sequence[tuple[int, NDArray[np.float64]]] | None = None, window: int | None = None,
                 white: Sequence[NDArray[np.float64]] | None = None,
                 measured: Sequence[NDArray[np.bool_] | None] | None = None):
        self.lay, self.raw, self.window = lay, raw, window if tails is not None else None
        p, q = lay.p, lay.q
        self.responses = [Response(du) for du in dus]
        sizes = [du.shape[0] for du in dus]
        if tails is not None and not raw:
            raise ValueError("settled tails are compressed in the raw records only")
        if tails is not None and white is not None:
            raise ValueError("settled tails are not compressed where the noise is whitened")
        if measured is not None and all(m is None or m.all() for m in measured):
            measured = None
        if tails is not None and measured is not None:
            raise ValueError("settled tails are not compressed in records with outputs not measured")
        # only filters that do something (an empty autoregression leaves its output as it is)
        self.white = None if white is None or all(len(c) <= 1 for c in white) else [np.asarray(c, float) for c in white]
        mult = [1 if tails is None else int(tails[e][0]) for e in range(len(dus))]
        self.tail_ss = np.array([np.zeros(p) if tails is None else np.asarray(tails[e][1], float)
                                 for e in range(len(dus))]).reshape(len(dus), p)
        # the rows each record stands for (its last one may stand for a settled tail)
        self.full_sizes = [n - 1 + m for n, m in zip(sizes, mult)]
        self.n_full = int(sum(self.full_sizes))
        self.row_scale = None
        if any(m > 1 for m in mult):
            self.row_scale = np.ones(int(sum(sizes)))
            self.row_scale[np.cumsum(sizes) - 1] = np.sqrt(mult)
        self.n_seq = max(sizes) + 1
        start = np.cumsum([0] + sizes)
        self.n_rows = int(start[-1])
        n_d = int(lay.d_mask.sum())
        if lay.initial_states and not raw:
            raise ValueError("initial states are fitted with the raw records only")
        n_off = len(dus) * p if raw else 0
        self.n_params = lay.n_modal + n_d + n_off + lay.n_trend + lay.n_x0
        self.starts = start
        # initial states: record e's block of theta starts at x0_base + e * x0_width
        self.x0_base, self.x0_width = lay.n_modal + n_d + n_off + lay.n_trend, lay.n_x0 // max(len(dus), 1)
        x0_off = lay.x0_offsets()
        # dead times: output a sees input j's response d = din[j] + dout[a] samples late, within
        # each record (zero before): one slice copy per (output, input, record)
        d = np.asarray(din, dtype=np.int64)[None, :] + np.asarray(dout, dtype=np.int64)[:, None]   # (p, q)
        self.shifts, self.delays = None, d
        if d.any():
            # an input that does not move in a record has no response there: nothing to copy
            self.shifts = [[(j, int(s0), int(s1), int(min(d[a, j], s1 - s0))) for j in range(q)
                            for s0, s1, resp in zip(start[:-1], start[1:], self.responses) if j in resp.moving]
                           for a in range(p)]
        # differencing within records: the difference across a record boundary is dropped
        self.keep = None if raw else np.setdiff1d(np.arange(self.n_rows - 1), start[1:-1] - 1)
        self.sizes = [n if raw else n - 1 for n in sizes]
        # whitening: each record's fitted rows, its first k through their covariance's factor
        self.fit_starts = np.cumsum([0] + self.sizes)
        self._white_start = None if self.white is None else [ar_start(c) for c in self.white]
        if self.white is not None and min(self.sizes) <= max(len(c) for c in self.white):
            raise ValueError("a record is shorter than its whitening filter")
        self.Y = self.fitted(np.concatenate(ys, axis=0).T)              # (p, fitted rows)
        if self.white is not None:
            self.Y = np.array([self.whiten(self.Y[a], a) for a in range(p)])
        if not raw:
            self.full_sizes, self.n_full = self.sizes, int(sum(self.sizes))
        self.mask = None
        if measured is not None:
            ok = self._measured(measured, sizes)
            self.mask = self._whitened_mask(ok)
            self.Y = self.Y * self.mask
            # the rows each record stands for: those its measured outputs leave (before a whitening filter's
            # window, which drops a few more per gap)
            self.full_sizes = [int(x.sum()) for x in self.split(ok)]
            self.n_full = int(sum(self.full_sizes))
        self.lin_cols = linear_columns(lay, len(dus) if raw else 0)
        self.lin = np.zeros(self.n_params, bool)
        for cols in self.lin_cols:
            self.lin[cols] = True
        # the constant columns of each output: its D entries (the delayed input) and offsets
        du_seen = self.seen(np.concatenate(dus, axis=0).T[None])[:, 0]    # (p or 1, q, rows)
        self.const = []
        for a in range(p):
            cols = [du_seen[min(a, du_seen.shape[0] - 1), j] for a_, j in np.argwhere(lay.d_mask) if a_ == a]
            if raw:
                cols += [np.repeat(np.eye(len(dus))[e], sizes) for e in range(len(dus))]
            if lay.trend:   # a drift per record: its time from the record's middle, in record lengths
                cols += [np.concatenate([(np.arange(n) - (n - 1) / 2) / n if e == f else np.zeros(n)
                                         for f, n in enumerate(sizes)]) for e in range(len(dus))]
            const = self.whiten(self.fitted(np.array(cols).reshape(-1, self.n_rows)), a)
            self.const.append(const if self.mask is None else const * self.mask[a])
        real = [i for i, k in enumerate(lay.kinds) if k == "real"]
        pair = [i for i, k in enumerate(lay.kinds) if k == "pair"]
        seq = np.cumsum([0] + [2 if k == "real" else 4 for k in lay.kinds])[:-1]
        pos = np.cumsum([0] + [1 if k == "real" else 2 for k in lay.kinds])
        self.n_lin_modal = int(pos[-1])
        self.r_off = np.array([lay.offsets[i] for i in real], dtype=np.int64)
        self.p_off = np.array([lay.offsets[i] for i in pair], dtype=np.int64)
        self.r_seq, self.p_seq = seq[real], seq[pair]
        self.r_pos, self.p_pos = pos[:-1][real], pos[:-1][pair]
        self.r_x0, self.p_x0 = x0_off[real], x0_off[pair]
        # the inputs each real mode and pair connects (a channel's mode one): the others' responses are not run
        self.mode_ins = (lay.ins[real], lay.ins[pair])
        # the rows of the modal block each output sees (a single-channel mode drives one output)
        width = np.diff(pos)
        self.lin_rows = [np.concatenate([pos[m] + np.arange(width[m]) for m in range(len(lay.kinds))
                                         if lay.outs[m, a]] + [np.zeros(0, np.int64)]) for a in range(p)]
        self.rows = {w: sequence_rows(self.r_seq, self.p_seq, w) for w in ("values", "derivatives", "all")}
        # outputs regressed on the same rows (shared modes, no dead times, whitening or gaps, the same
        # constant columns: a D entry free on one output only sets it apart): one factorization serves each
        # group's linear solves and projections
        self.row_groups = [[a] for a in range(p)]
        if self.shifts is None and self.white is None and self.mask is None:
            self.row_groups = []
            for a in range(p):
                same = [g for g in self.row_groups if np.array_equal(self.lin_rows[g[0]], self.lin_rows[a])
                        and self.const[g[0]].shape == self.const[a].shape
                        and np.array_equal(self.const[g[0]], self.const[a])]
                if same:
                    same[0].append(a)
                else:
                    self.row_groups.append([a])
        # where the modes' output and input vectors sit in theta (real modes; a pair's real and imaginary parts)
        ro, po = self.r_off[:, None], self.p_off[:, None]
        self._vector_index = (ro + 1 + np.arange(p), ro + 1 + p + np.arange(q),
                              (po + 2 + np.arange(p), po + 2 + p + np.arange(p)),
                              (po + 2 + 2 * p + np.arange(q), po + 2 + 2 * p + q + np.arange(q)))
        # the parameters that are free entries of an input vector (a single-channel mode has none)
        self._real_b, self._pair_b = np.zeros(self.n_params, bool), np.zeros(self.n_params, bool)
        self._real_b[self._vector_index[1]] = True
        self._pair_b[self._vector_index[3][0]] = self._pair_b[self._vector_index[3][1]] = True
        # every record a step or staircase: its responses are cumulative sums, all rows in one pass
        self.piecewise = all(resp.changes is not None for resp in self.responses)
        self._key: tuple | None = None
        self._cache = np.zeros(0)

    def _measured(self, measured, sizes) -> NDArray[np.bool_]:
        """The fitted rows whose samples were all measured (a difference needs both of its own)."""
        ok = np.concatenate([np.ones(n, bool) if m is None else np.asarray(m, bool) for m, n in zip(measured, sizes)])
        return ok if self.raw else (ok[1:] & ok[:-1])[self.keep]

    def _whitened_mask(self, ok: NDArray[np.bool_]) -> NDArray[np.float64]:
        """Per output the fitted rows' weights (p, fitted rows): 1 where the row and, through the output's
        whitening filter, the rows it takes in within the record were measured, else 0."""
        out = np.repeat(ok[None].astype(float), self.lay.p, axis=0)
        for a, c in enumerate(self.white or []):
            for s0, s1 in zip(self.fit_starts[:-1], self.fit_starts[1:]):
                out[a, s0:s1] = ~reached(~ok[s0:s1], c.size - 1)
        return out

    def fitted(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Stacked raw rows (last axis) -> the fitted rows (a settled tail's row scaled by its sqrt(m))."""
        if self.row_scale is not None:
            return x * self.row_scale
        return x if self.keep is None else np.diff(x, axis=-1)[..., self.keep]

    def whiten(self, x: NDArray[np.float64], a: int) -> NDArray[np.float64]:
        """Fitted rows (last axis) of output ``a``'s data or regressors whitened within each record
        (unchanged without a filter)."""
        if self.white is None or self.white[a].size <= 1:
            return x
        c, (start, _) = self.white[a], self._white_start[a]
        k = c.size - 1
        out = np.empty_like(x)
        for s0, s1 in zip(self.fit_starts[:-1], self.fit_starts[1:]):
            out[..., s0:s1] = fir(c, x[..., s0:s1])
            out[..., s0: s0 + k] = x[..., s0: s0 + k] @ start.T
        return out

    def whiten_in_place(self, x: NDArray[np.float64], a: int) -> None:
        """:meth:`whiten` written into ``x`` itself (a fresh array of the caller's, or a view of one):
        the same numbers, without the copies."""
        if self.white is None or self.white[a].size <= 1:
            return
        c, (start, _) = self.white[a], self._white_start[a]
        k = c.size - 1
        for s0, s1 in zip(self.fit_starts[:-1], self.fit_starts[1:]):
            head = x[..., s0: s0 + k] @ start.T        # from the unfiltered rows, before they are overwritten
            x[..., s0:s1] = fir(c, x[..., s0:s1])
            x[..., s0: s0 + k] = head

    def tail_cost(self, scale: NDArray[np.float64]) -> float:
        """The settled tails' sum of squares about their means, weighted by ``scale`` (n_exp, p): the
        constant the compressed rows leave out of a weighted cost."""
        return float(np.sum(self.tail_ss / np.asarray(scale, float) ** 2))

    def settled(self, th: NDArray[np.float64]) -> bool:
        """Whether every mode at ``th`` decays to ``SETTLE_TOL`` within the window the tails were
        compressed with (always, where none was)."""
        return self.window is None or self.lay.slowest_rate(th) * self.window >= math.log(1 / SETTLE_TOL)

    def seen(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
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

    def _basis(self, th, derivatives: bool = True) -> NDArray[np.float64]:
        """The responses of the modes' sequences as the outputs see them, (p or 1, S, q, rows) as
        :meth:`seen` gives them; cached on the poles. Without ``derivatives`` the rows of the pole
        derivatives may be left zero (the residuals need only the values; a Jacobian at the same
        poles fills them in)."""
        ro, po = self.r_off, self.p_off
        key = (th[ro].tobytes(), th[po].tobytes(), th[po + 1].tobytes())
        if key != self._key:
            n = self.n_seq
            k = np.arange(n - 1)
            seqs = np.zeros((2 * ro.size + 4 * po.size, n))
            zr, zp = np.zeros(0), np.zeros(0, complex)
            if ro.size:
                rate = -np.exp(self.lay.clamp(th[ro]))
                zr = np.exp(rate)
                zk = np.exp(rate[:, None] * k)                                      # z^(k-1), k >= 1
                seqs[self.r_seq, 1:] = zk
                seqs[self.r_seq + 1, 2:] = k[1:] * zk[:, :-1]                        # (k-1) z^(k-2)
            if po.size:
                log_z = -np.exp(self.lay.clamp(th[po])) + 1j * th[po + 1]
                zp = np.exp(log_z)
                zk = np.exp(log_z[:, None] * k)
                seqs[self.p_seq, 1:], seqs[self.p_seq + 1, 1:] = zk.real, zk.imag
                dz = k[1:] * zk[:, :-1]
                seqs[self.p_seq + 2, 2:], seqs[self.p_seq + 3, 2:] = dz.real, dz.imag
            # steps: one cumulative sum gives every row at once; recursions: the derivatives when asked
            if self.piecewise:
                cache = self._piecewise_responses(seqs)
            elif self.shifts is None:
                # every output sees the same: each record's recursions straight into the cache's rows
                cache = np.zeros((1, seqs.shape[0], self.lay.q, self.n_rows))
                self._record_responses(cache, seqs, zr, zp, "values")
            else:
                values = self._responses(seqs, zr, zp, "values")
                cache = np.zeros((values.shape[0], seqs.shape[0], *values.shape[2:]))
                cache[:, self.rows["values"]] = values
            self._key, self._cache, self._seqs, self._poles, self._derived = key, cache, seqs, (zr, zp), self.piecewise
        if derivatives and not self._derived:
            if self.shifts is None:
                self._record_responses(self._cache, self._seqs, *self._poles, "derivatives")
            else:
                self._cache[:, self.rows["derivatives"]] = self._responses(self._seqs, *self._poles, "derivatives")
            self._derived = True
        return self._cache

    def _piecewise_responses(self, seqs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Every row's responses on records whose inputs change a few times (all step or staircase
        records), as the outputs see them (p or 1, S, q, rows): a change ``jump`` at sample k adds
        ``jump * S[m - k - d]`` from sample ``k + d`` on, with ``S`` the sequences' cumulative sums (once
        for every record) and d the channel's dead time. The same sums as :class:`Response` and
        :meth:`seen` in turn, without the undelayed responses in between."""
        S = np.cumsum(seqs[:, : max(r.N for r in self.responses)], axis=1)
        n_out = 1 if self.shifts is None else self.lay.p
        out = np.zeros((n_out, seqs.shape[0], self.lay.q, self.n_rows))
        for resp, s0, s1 in zip(self.responses, self.starts[:-1], self.starts[1:]):
            n = int(s1 - s0)
            for a in range(n_out):
                for j in resp.moving:
                    d = int(self.delays[a, j]) if self.shifts is not None else 0
                    first = True
                    for k, jump in resp.changes:
                        k0 = k + d
                        if not jump[j] or k0 >= n:
                            continue
                        view = out[a, :, j, s0 + k0: s1]
                        if first:   # the zeros before a first change: written, not added to
                            np.multiply(S[:, : n - k0], jump[j], out=view)
                            first = False
                        else:
                            view += jump[j] * S[:, : n - k0]
        return out

    def _record_responses(self, cache, seqs, zr, zp, which: str) -> None:
        """Every record's responses of ``which`` rows written into ``cache`` (1, S, q, rows) in place."""
        for resp, s0, s1 in zip(self.responses, self.starts[:-1], self.starts[1:]):
            view = cache[0, :, :, s0:s1]
            got = resp(seqs, zr, self.r_seq, zp, self.p_seq, which, self.rows[which], out=view,
                       have_values=which == "derivatives", ins=self.mode_ins)
            if got is not view:          # a step record among general ones: its cumulative sums, copied in
                view[self.rows[which]] = got

    def _responses(self, seqs, zr, zp, which: str) -> NDArray[np.float64]:
        """Every record's responses of ``which`` rows (:class:`Response`), stacked in time and as the
        outputs see them (:meth:`seen`)."""
        return self.seen(np.concatenate([resp(seqs, zr, self.r_seq, zp, self.p_seq, which, self.rows[which],
                                              ins=self.mode_ins)
                                         for resp in self.responses], axis=-1))

    def _free(self, rows: NDArray[np.int64], x0: NDArray | None = None) -> NDArray:
        """Free responses ``seqs[rows]`` one sample on, from each record's first sample: with ``x0``
        (records, len(rows)) their weighted sum (len(rows), n_rows); without, one block per record
        (records, len(rows), n_rows), zero outside the record."""
        S = self._seqs[rows]
        n_rec = len(self.responses)
        out = np.zeros((len(rows), self.n_rows) if x0 is not None else (n_rec, len(rows), self.n_rows),
                       dtype=S.dtype if x0 is None else np.result_type(S, x0))
        for e, (s0, s1) in enumerate(zip(self.starts[:-1], self.starts[1:])):
            if x0 is not None:
                out[:, s0:s1] = x0[e][:, None] * S[:, 1: s1 - s0 + 1]
            else:
                out[e, :, s0:s1] = S[:, 1: s1 - s0 + 1]
        return out

    def _x0(self, th, off: NDArray[np.int64], pair: bool) -> NDArray:
        """Initial states (records, modes) of the real modes at ``off`` or (complex) the pairs."""
        idx = self.x0_base + np.arange(len(self.responses))[:, None] * self.x0_width + off[None, :]
        return th[idx] + 1j * th[idx + 1] if pair else th[idx]

    def candidate_responses(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Every record's input responses through ``1 / (q - z)`` for real poles ``z`` (C,), stacked
        in time and as the outputs see them: (p or 1, C, q, rows)."""
        seqs = np.zeros((2 * z.size, self.n_seq))
        seqs[0::2, 1:] = np.exp(np.outer(np.log(z), np.arange(self.n_seq - 1)))     # z^(k-1), k >= 1
        rows = np.arange(z.size) * 2
        return self.seen(np.concatenate([resp(seqs, z, rows, np.zeros(0, complex), np.zeros(0, np.int64))
                                         for resp in self.responses], axis=-1))

    def candidate_pair_responses(self, z: NDArray[np.complex128]) -> NDArray[np.float64]:
        """Every record's input responses through ``1 / (q - z)`` for complex poles ``z`` (C,), their
        real and imaginary parts, stacked in time and as the outputs see them: (p or 1, C, 2, q, rows)."""
        seqs = np.zeros((4 * z.size, self.n_seq))
        zk = np.exp(np.outer(np.log(z), np.arange(self.n_seq - 1)))                # z^(k-1), k >= 1
        seqs[0::4, 1:], seqs[1::4, 1:] = zk.real, zk.imag
        rows = np.arange(z.size) * 4
        X = self.seen(np.concatenate([resp(seqs, np.zeros(0), np.zeros(0, np.int64), z, rows)
                                      for resp in self.responses], axis=-1))
        return X.reshape(X.shape[0], z.size, 2, *X.shape[2:])

    def _vectors(self, th):
        cr_i, br_i, cp_i, bp_i = self._vector_index
        cr = th[cr_i].T                                                              # (p, R)
        br = th[br_i]                                                                # (R, q)
        cp = (th[cp_i[0]] + 1j * th[cp_i[1]]).T
        bp = th[bp_i[0]] + 1j * th[bp_i[1]]
        return cr, br, cp, bp

    def linear(self, th) -> list[NDArray[np.float64]]:
        """Per output a, ``d model_a / d theta[lin_cols[a]]`` transposed: (len(lin_cols[a]), fitted rows)."""
        X = self._basis(th, derivatives=False)
        _, br, _, bp = self._vectors(th)
        M = np.empty((X.shape[0], self.n_lin_modal, self.n_rows))
        x0 = self.lay.initial_states
        if self.r_off.size:
            M[:, self.r_pos] = np.einsum("rj,arjn->arn", br, X[:, self.r_seq])
            if x0:
                M[:, self.r_pos] += self._free(self.r_seq, self._x0(th, self.r_x0, False))[None]
        if self.p_off.size:
            w = np.einsum("rj,arjn->arn", bp, X[:, self.p_seq] + 1j * X[:, self.p_seq + 1])
            if x0:
                zk = self._free(self.p_seq).astype(complex) + 1j * self._free(self.p_seq + 1)
                w = w + np.einsum("er,ern->rn", self._x0(th, self.p_x0, True), zk)[None]
            M[:, self.p_pos] = 2 * w.real
            M[:, self.p_pos + 1] = -2 * w.imag
        M = self.fitted(M)
        out = []
        first = {a: g[0] for g in self.row_groups for a in g}
        for a, rows in enumerate(self.lin_rows):
            if first[a] < a:             # the regressors of an output before it: the same array, not a copy
                out.append(out[first[a]])
                continue
            # each output's rows of the modal block, whitened and masked in place, above its constant columns
            Phi = np.empty((rows.size + self.const[a].shape[0], M.shape[-1]))
            modal = Phi[: rows.size]
            np.take(M[min(a, M.shape[0] - 1)], rows, axis=0, out=modal)
            self.whiten_in_place(modal, a)
            if self.mask is not None:
                modal *= self.mask[a]
            Phi[rows.size:] = self.const[a]
            out.append(Phi)
        return out

    def nonlinear(self, th, cols: NDArray[np.int64]) -> NDArray[np.float64]:
        """``d model / d theta[cols]`` for modal columns ``cols`` (poles, input vectors): (len(cols), p, rows)."""
        lay, p = self.lay, self.lay.p
        X = self._basis(th)
        cr, br, cp, bp = self._vectors(th)
        x0 = lay.initial_states
        G = _Rows(cols, self.n_params, (p, self.n_rows))
        ro, po = self.r_off, self.p_off
        if ro.size:
            rate = -np.exp(lay.clamp(th[ro]))
            forced = np.einsum("rj,arjn->ran", br, X[:, self.r_seq + 1])
            if x0:
                forced = forced + self._free(self.r_seq + 1, self._x0(th, self.r_x0, False))[:, None]
            # z' = rate z in the parameter; flat (zero) where the clamp holds it
            G[ro] = (cr.T * (rate * np.exp(rate) * lay.inside(th[ro]))[:, None])[:, :, None] * forced
            if x0:
                self._x0_columns(G, cr.T, self.r_seq, self.r_x0, None)
            if self._real_b[cols].any():  # single-channel modes have no free input-vector entry
                for r, jb in enumerate(self._vector_index[1]):        # a mode's entries are consecutive rows
                    G.multiply(jb, cr.T[r][None, :, None], X[:, self.r_seq[r]].transpose(1, 0, 2))
        if po.size:
            rate = -np.exp(lay.clamp(th[po]))
            zp = np.exp(rate + 1j * th[po + 1])
            Xp = X[:, self.p_seq + 2] + 1j * X[:, self.p_seq + 3]
            forced = np.einsum("rj,arjn->ran", bp, Xp)
            if x0:
                kz = self._free(self.p_seq + 2).astype(complex) + 1j * self._free(self.p_seq + 3)
                forced = forced + np.einsum("er,ern->rn", self._x0(th, self.p_x0, True), kz)[:, None]
                self._x0_columns(G, cp.T, self.p_seq, self.p_x0, True)
            dp = (cp.T * zp[:, None])[:, :, None] * forced
            G[po] = 2 * ((rate * lay.inside(th[po]))[:, None, None] * dp).real
            G[po + 1] = -2 * dp.imag
            if self._pair_b[cols].any():
                for r, (jr, ji) in enumerate(zip(*self._vector_index[3])):
                    cx = cp.T[r][None, :, None] * (X[:, self.p_seq[r]] + 1j * X[:, self.p_seq[r] + 1]).transpose(1, 0, 2)
                    G.multiply(jr, 2, cx.real)
                    G.multiply(ji, -2, cx.imag)
        out = self.fitted(G.rows)                      # a fresh array: whitened in place
        if self.white is not None:
            for a in range(p):
                self.whiten_in_place(out[:, a], a)
        return out if self.mask is None else out * self.mask[None]

    def _x0_columns(self, G, c, seq, off, pair) -> None:
        """``d model / d x0`` into ``G``: the mode's output vector ``c`` (modes, p) times its free response
        in the record (for a pair, ``2 Re(c z^k)`` and ``-2 Im(c z^k)`` for the real and imaginary part)."""
        free = self._free(seq).astype(complex) + 1j * self._free(seq + 1) if pair else self._free(seq)
        for e in range(len(self.responses)):
            cols = self.x0_base + e * self.x0_width + off
            val = c[:, :, None] * free[e][:, None, :]                  # (modes, p, rows)
            if pair:
                G[cols], G[cols + 1] = 2 * val.real, -2 * val.imag
            else:
                G[cols] = val

    def residuals(self, th, phis: list[NDArray[np.float64]] | None = None) -> NDArray[np.float64]:
        """``Y - model``, (p, fitted rows); ``phis`` may be :meth:`linear` at ``th``."""
        phis = self.linear(th) if phis is None else phis
        return self.Y - np.array([th[c] @ P for P, c in zip(phis, self.lin_cols)])

    def jacobian(self, th) -> NDArray[np.float64]:
        """``d residual / d theta``, (p, fitted rows, n_params)."""
        J = np.zeros((self.lay.p, self.Y.shape[1], self.n_params))
        for a, (P, c) in enumerate(zip(self.linear(th), self.lin_cols)):
            J[a][:, c] = -P.T
        nonlin = np.flatnonzero(~self.lin)
        J[:, :, nonlin] = -self.nonlinear(th, nonlin).transpose(1, 2, 0)
        return J

    def split(self, r: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """Stacked rows (last axis) -> one array per record."""
        return np.split(r, np.cumsum(self.sizes)[:-1], axis=-1)

    def measured_rows(self, r: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """Fitted rows (p, rows) -> one array per record of the rows that count fully: neither a settled
        tail's row nor one that involves an output not measured (for noise estimates from them)."""
        parts = self.split(r)
        if self.mask is not None:
            return [x[:, m[0] > 0] for x, m in zip(parts, self.split(self.mask))]
        return parts if self.row_scale is None else [x[:, :-1] for x in parts]


def ar_covariance(c: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For the stationary autoregression ``[1, -a_1, .., -a_k]`` (k >= 1) with unit innovations, its
    companion matrix ``F`` (state: the last k samples, newest first) and the state's stationary
    covariance ``P = F P F^T + e_1 e_1^T``: ``P[0, 0]`` is the variance, ``(F P)[0, 0]`` the lag-1
    autocovariance, and ``P`` the covariance of any k consecutive samples."""
    k = len(c) - 1
    F = np.zeros((k, k))
    F[0] = -np.asarray(c[1:], float)
    F[1:, :-1] = np.eye(k - 1)
    E = np.zeros((k, k))
    E[0, 0] = 1.0
    P = linalg.solve_discrete_lyapunov(F, E)
    return F, (P + P.T) / 2


def ar_start(c: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """For the stationary autoregression ``[1, -a_1, .., -a_k]`` with unit innovations, the inverse
    Cholesky factor of the covariance of k consecutive samples (whitens a record's first k rows,
    which lack the history the filter needs) and its covariance's ``log det``."""
    k = len(c) - 1
    if k == 0:
        return np.zeros((0, 0)), 0.0
    L = np.linalg.cholesky(ar_covariance(c)[1])
    return linalg.solve_triangular(L, np.eye(k), lower=True), float(2 * np.sum(np.log(np.diag(L))))


class _Rows:
    """The rows ``cols`` of an array indexed by parameter (``rows[i]`` is parameter ``cols[i]``'s):
    assignments to other parameters are dropped, so a Jacobian is built only where it is asked for."""

    def __init__(self, cols: NDArray[np.int64], n_params: int, shape: tuple[int, ...]):
        self.pos = np.full(n_params, -1, dtype=np.int64)
        self.pos[cols] = np.arange(len(cols))
        self.rows = np.zeros((len(cols), *shape))

    def multiply(self, idx: NDArray[np.int64], x: NDArray | float, y: NDArray) -> None:
        """``self[idx] = x * y`` for parameters ``idx`` (1-D) along the first axis of ``y`` (``x`` broadcasts
        against each of its rows): each run of them that holds consecutive rows is multiplied straight
        into those rows (a mode's input vector, less the entry that fixes its scale: one or two runs), with
        no temporary the size of the rows."""
        pos = self.pos[idx]
        keep = np.flatnonzero(pos >= 0)
        breaks = np.flatnonzero((np.diff(keep) != 1) | (np.diff(pos[keep]) != 1)) + 1
        for run in np.split(keep, breaks) if keep.size else []:
            k0, k1 = int(run[0]), int(run[-1]) + 1
            np.multiply(x, y[k0:k1], out=self.rows[pos[k0]: pos[k0] + k1 - k0])

    def __setitem__(self, idx, value) -> None:
        pos = self.pos[idx]
        keep = pos >= 0
        if keep.all():
            self.rows[pos] = value
        elif keep.any():
            self.rows[pos[keep]] = np.broadcast_to(value, pos.shape + self.rows.shape[1:])[keep]


def project(sim: Simulator, th: NDArray[np.float64], weights: NDArray[np.float64] | None = None):
    """Each output's linear parameters solved at ``th``'s nonlinear ones.

    ``weights`` (p, rows), optional, weigh the rows of each output's least squares (records with
    noise levels of their own). Returns the completed parameter vector, the outputs' ``Phi_a``
    (:meth:`Simulator.linear`), orthonormal bases of their (weighted) row spaces, and the residuals
    (unweighted).
    """
    th = th.copy()
    phis = sim.linear(th)
    if weights is None and len(sim.row_groups) < len(phis):
        # one factorization per group of outputs on the same regressors, their data its right-hand sides
        bases = [None] * len(phis)
        for g in sim.row_groups:
            sol, basis = least_squares_rows(phis[g[0]], sim.Y[g])
            for k, a in enumerate(g):
                th[sim.lin_cols[a]] = sol[:, k]
                bases[a] = basis
        return th, phis, bases, sim.residuals(th, phis)
    bases = []
    for a, (Phi, cols) in enumerate(zip(phis, sim.lin_cols)):
        if weights is None:
            th[cols], basis = least_squares_rows(Phi, sim.Y[a])
        else:
            th[cols], basis = least_squares_rows(Phi * weights[a], sim.Y[a] * weights[a])
        bases.append(basis)
    return th, phis, bases, sim.residuals(th, phis)


def linear_columns(lay: Layout, n_exp_offsets: int) -> list[NDArray[np.int64]]:
    """Per output, the parameters its response is linear in: output vectors, D row, offsets, drifts."""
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
        c += [lay.n_modal + n_d + n_exp_offsets * p + e * p + a for e in range(lay.n_exp if lay.trend else 0)]
        cols.append(np.array(c, dtype=np.int64))
    return cols


def rest_states(th: NDArray[np.float64], lay: Layout, dus: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """Each record at rest under its first input: ``x0 = b . du[0] / (1 - z)`` per mode (the state a
    held input leaves; a pair's complex state as its real and imaginary part). Exact for a record
    that starts at rest, whatever the operating point it is expressed about."""
    out = []
    for du in dus:
        for kind, z, c, b in modes(th, lay):
            # a mode ten records slow (an integrator, for the record) has no rest the record shows: its state
            # starts at zero (the offset takes its level), not at the huge b u / (1 - z) the start states
            # would then have to undo
            x = (b @ du[0]) / (1 - z) if abs(1 - z) * du.shape[0] * 10 > 1 else 0.0
            out += [float(x)] if kind == "real" else [x.real, x.imag]
    return np.array(out, dtype=float)


def start_states(sim: Simulator, theta: NDArray[np.float64], steps: int = 3) -> NDArray[np.float64]:
    """``theta`` with initial states that fit the records at its poles: from the rest states, Gauss-Newton
    steps in the initial states alone (the outputs are linear in them once the output vectors are
    solved), so that the solver starts where the records' starts are explained."""
    cols = sim.x0_base + np.flatnonzero(sim.lay.x0_free())
    w = 1.0 / np.maximum(measurement_std(np.concatenate(sim.measured_rows(sim.Y), axis=1), axis=1), 1e-300)
    for _ in range(steps):
        th, _, _, r = project(sim, theta)
        G = sim.nonlinear(th, cols) * w[None, :, None]                         # d model / d x0, (n_x0, p, rows)
        step = np.linalg.lstsq(G.reshape(cols.size, -1).T, (r * w[:, None]).ravel(), rcond=None)[0]
        theta = th.copy()
        theta[cols] += step
    return theta


def settled_tails(dus: Sequence[NDArray[np.float64]], ys: Sequence[NDArray[np.float64]], delay: int, window: int,
                  min_tail: int = 50) -> tuple[list, list, list[tuple[int, NDArray[np.float64]]] | None]:
    """Records whose tail has settled, that tail as one row (:class:`Simulator`'s ``tails``).

    A record whose input last changes at sample c (a step or staircase test: at most
    ``Response.MAX_CHANGES`` changes) holds a model that is constant from ``c + delay + window``
    on, once every mode decays within ``window`` samples (dead times of at most ``delay``): its
    samples from there count as one row at their mean, with their number and their sum of squares
    about the mean. A long step record then costs its transient, not its length. Records with
    fewer than ``min_tail`` such samples, or more changes, are kept whole. Returns the inputs, the
    outputs and the tails (None where no record was compressed).
    """
    out_du, out_y, tails = [], [], []
    for du, y in zip(dus, ys):
        n = du.shape[0]
        jumps = input_changes(du)[0]
        h = (int(jumps[-1]) if jumps.size else 0) + delay + window
        if jumps.size > Response.MAX_CHANGES or n - h < min_tail:
            out_du.append(du)
            out_y.append(y)
            tails.append((1, np.zeros(y.shape[1])))
            continue
        mean = y[h:].mean(axis=0)
        head = y[: h + 1].copy()
        head[h] = mean
        out_du.append(du[: h + 1])
        out_y.append(head)
        tails.append((n - h, np.sum((y[h:] - mean) ** 2, axis=0)))
    return out_du, out_y, tails if any(m > 1 for m, _ in tails) else None


def alike(per_record: NDArray[np.float64], factor: float) -> NDArray[np.bool_]:
    """Per output, whether the records' noise levels (n_exp, p) are alike (within ``factor``)."""
    lo, hi = per_record.min(axis=0), per_record.max(axis=0)
    return (hi <= factor * lo) | (hi <= 0)


def record_rms(sim: Simulator, R: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Residual rms per output (p,) and per record and output (n_exp, p), over every row a record
    stands for (its settled tail included)."""
    ss = np.array([np.sum(r ** 2, axis=1) for r in sim.split(R)]) + sim.tail_ss
    n = np.asarray(sim.full_sizes, dtype=float)[:, None]
    return np.sqrt((np.sum(R ** 2, axis=1) + sim.tail_ss.sum(axis=0)) / sim.n_full), np.sqrt(ss / n)


def pooled_weights(pooled: NDArray[np.bool_], rms: NDArray[np.float64], rec_rms: NDArray[np.float64]) -> NDArray[np.float64]:
    """The std to weigh by (n_exp, p): the pooled rms for outputs whose records are alike, else each record's."""
    w = np.where(pooled, rms, rec_rms)
    return np.where(w > 0, w, 1.0)


def row_weights(sim: Simulator, scale: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """1 / std for every fitted row, (p, rows); None where every record has the same weights (each
    output is then divided by its one std, and its linear solve needs no weights)."""
    if np.all(scale == scale[0]):
        return None
    return np.concatenate([np.repeat(1.0 / s[:, None], n, axis=1) for s, n in zip(scale, sim.sizes)], axis=1)


def weigh(x: NDArray[np.float64], scale: NDArray[np.float64], W: NDArray[np.float64] | None) -> NDArray[np.float64]:
    """``x`` (..., p, rows) in units of its noise: divided by the std of each output, or times the row
    weights ``W`` (:func:`row_weights` of ``scale``, computed once by the caller) where records differ."""
    return x / scale[0][:, None] if W is None else x * W


def parameter_covariance(sim: Simulator, theta: NDArray[np.float64], free: NDArray[np.bool_], scale: NDArray[np.float64],
                wanted: bool) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Covariance of theta for residuals normalised by their std at the optimum, ``(J^T J)^-1``
    over the free parameters (fixed entries get 0), its square root and the null directions.
    Not ``wanted``: NaN, and every direction unknown (infinite intervals)."""
    if wanted:
        J = weigh(sim.jacobian(theta).transpose(2, 0, 1), scale, row_weights(sim, scale))
        J = J.transpose(1, 2, 0).reshape(-1, theta.size)
        sqrt_free, null_free = inverse_normal(J[:, free])
    else:
        sqrt_free, null_free = np.zeros((int(free.sum()), 0)), np.eye(int(free.sum()))
    cov_sqrt = np.zeros((theta.size, sqrt_free.shape[1]))
    cov_sqrt[free] = sqrt_free
    cov = cov_sqrt @ cov_sqrt.T if wanted else np.full((theta.size, theta.size), np.nan)
    null = np.zeros((theta.size, null_free.shape[1]))
    null[free] = null_free
    return cov, cov_sqrt, null


def projected_normal(sim: Simulator, th: NDArray[np.float64], bases: list[NDArray[np.float64]],
                     nonlin: NDArray[np.int64], scale: NDArray[np.float64], W: NDArray[np.float64] | None,
                     r: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``J^T J`` and ``J^T r`` of the variable-projection Jacobian (Kaufman's approximation) in noise units at
    ``th`` (its linear parameters solved, ``bases`` their regressors' orthonormal rows per output), without
    forming J: per output ``J_a = -(I - V_a^T V_a) Jw_a^T``, with ``Jw_a`` the weighted model derivative in
    the nonlinear parameters, so ``J_a^T J_a = Jw_a Jw_a^T - T_a T_a^T`` with ``T_a = Jw_a V_a^T``, and
    ``J_a^T r_a = -(Jw_a r_a - T_a V_a r_a)``; ``r`` the weighted residuals (p * rows), ``W`` the row
    weights or None (each output divided by its std ``scale[0]``). Saves the projection's second product
    and a pass over the Jacobian at every iteration."""
    Jw = sim.nonlinear(th, nonlin)                       # (n_nonlin, p, rows), ours to overwrite
    Jw *= W[None] if W is not None else (1.0 / scale[0])[None, :, None]
    n, p = Jw.shape[0], Jw.shape[1]
    flat = Jw.reshape(n, -1)
    G, g = flat @ flat.T, -(flat @ r)
    rs = r.reshape(p, -1)
    if p > 1 and all(b is bases[0] for b in bases):
        # one basis for all outputs: one product for every output's T
        Vt = bases[0]
        T = (Jw.reshape(n * p, -1) @ Vt.T).reshape(n, -1)
        G -= T @ T.T
        g += T @ (rs @ Vt.T).ravel()
    else:
        for a, Vt in enumerate(bases):
            T = Jw[:, a] @ Vt.T
            G -= T @ T.T
            g += T @ (Vt @ rs[a])
    return G, g


def solve(sim: Simulator, theta: NDArray[np.float64], nonlin: NDArray[np.int64], scale: NDArray[np.float64],
          budget: int, ftol: float, xtol: float) -> tuple[NDArray[np.float64], NDArray[np.float64], int, bool]:
    """One weighted pass of the solver from ``theta``: the optimum, its residuals (p, rows), the
    evaluations spent and whether it converged within ``budget``."""
    # the linear solve at the latest nonlinear parameters, shared by fun and normal (a plain dict:
    # no class or cycle that would keep the simulator's arrays alive after the fit)
    cache: dict[str, Any] = {}
    W = row_weights(sim, scale)        # records weighed apart: the linear solves are weighted too

    def at(x):
        if cache.get("x") is None or not np.array_equal(cache["x"], x):
            th = (cache["th"] if "th" in cache else theta).copy()
            th[nonlin] = x
            cache["th"], cache["phis"], cache["bases"], cache["r"] = project(sim, th, W)
            cache["x"] = x.copy()
        return cache

    def fun(x):
        return weigh(at(x)["r"], scale, W).ravel()

    def normal(x, r):
        proj = at(x)
        return projected_normal(sim, proj["th"], proj["bases"], nonlin, scale, W, r)

    if not nonlin.size:
        proj = at(np.zeros(0))
        return proj["th"], proj["r"], 0, True
    # a trial step along a direction the data barely see (a mode that lost its output) can
    # overflow; a non-finite cost is no decrease and the damping rejects the step
    with np.errstate(over="ignore", invalid="ignore"):
        x_opt, nfev = levenberg_marquardt(fun, None, theta[nonlin], max_nfev=budget, ftol=ftol, xtol=xtol,
                                          normal=normal)
    proj = at(x_opt)
    return proj["th"], proj["r"], nfev, nfev < budget
