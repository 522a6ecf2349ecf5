"""Markov parameters (impulse-response samples) from step and impulse tests.

Layout: ``h`` has shape ``(L, p, q)``; ``h[0] = D`` and ``h[k] = C A^(k-1) B``.
Column ``j`` of ``h[k]`` is the response at sample ``k`` to a unit pulse on input
``j`` at ``k = 0``.

* A **step test** on input ``j`` of amplitude ``a`` starting at sample ``k0`` gives
  ``s_k = y[k0 + k] - y0`` and ``h[0] = s_0 / a``, ``h[k] = (s_k - s_(k-1)) / a``
  (exact for a zero-order-held input).
* An **impulse test** (pulse or hammer hit) of area ``a`` (input units x samples)
  gives ``h[k] = (y[k0 + k] - y0) / a`` (exact for a one-sample pulse).

Several tests of the same input are combined by least squares (weights ``a^2``),
the minimum-variance average for equal noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from ._numerics import coarse_resolution, diff_noise_std, measurement_std, robust_std
from .data import Experiment, TestInfo, analyze_experiment
from .exceptions import DataError, ExcitationError

__all__ = ["DeadTimes", "MarkovEstimate", "OkidEstimate", "estimate_dead_times", "fit_domain", "markov_from_experiments",
           "markov_noise_std", "noise_domain", "okid", "remove_dead_times", "step_deficit", "tail_residual"]


@dataclass(frozen=True, eq=False)
class MarkovEstimate:
    """Markov parameters estimated from one or more tests.

    Attributes
    ----------
    h : ndarray, shape (L, p, q)
        Markov parameters, ``h[0] = D``.
    dt : float
        Sample time in seconds.
    inputs, outputs : tuple of str
        Signal names.
    u0, y0 : ndarray
        Operating point (averaged over the experiments' rest periods).
    noise_std : ndarray, shape (p, q)
        Estimated standard deviation of the noise on each channel's Markov
        parameters (robust, from the tail of the sequence).
    method : str
        ``"step"``, ``"impulse"`` or ``"step+impulse"``.
    tests : tuple of (source, TestInfo)
        The tests used, in input order.
    rounding_std : ndarray, shape (p, q), or None
        Where an output reads in steps (a logger's resolution) coarser than its noise: the
        standard deviation its rounding adds to each Markov parameter (None where no output
        is quantized so). A settled tail then reads one value, and the noise measured there
        misses it.
    """

    h: NDArray[np.float64]
    dt: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    u0: NDArray[np.float64]
    y0: NDArray[np.float64]
    noise_std: NDArray[np.float64]
    method: str
    tests: tuple[tuple[str, TestInfo], ...]
    rounding_std: NDArray[np.float64] | None = None

    @property
    def n_samples(self) -> int:
        """Number of Markov parameters L (including ``h[0]``)."""
        return self.h.shape[0]


def markov_from_experiments(experiments: Sequence[Experiment],
                            infos: Sequence[TestInfo] | None = None) -> MarkovEstimate:
    """Markov parameters from step and/or impulse tests, one input moving per test.

    Parameters
    ----------
    experiments : sequence of Experiment
        Records sharing dt, input names and output names. Every input must be
        moved by at least one of them.
    infos : sequence of TestInfo, optional
        Results of :func:`~erakit.analyze_experiment`, if already computed.

    Returns
    -------
    MarkovEstimate
        The sequence is as long as the shortest post-rest part of the tests.

    Raises
    ------
    DataError
        Records with different dt or signal names.
    ExcitationError
        A general record (several inputs, or not a step or pulse), or an input
        that no test moves.

    Examples
    --------
    >>> import numpy as np
    >>> from erakit import Experiment, markov_from_experiments
    >>> t = np.arange(60.0)
    >>> u = np.where(t >= 10, 2.0, 0.0)
    >>> y = np.r_[np.zeros(11), 2 * (1 - 0.5 ** np.arange(1, 50))]   # G(z) = 0.5 / (z - 0.5), ZOH
    >>> est = markov_from_experiments([Experiment(t, u, y)])
    >>> np.round(est.h[:4, 0, 0], 6).tolist()
    [0.0, 0.5, 0.25, 0.125]
    """
    experiments = list(experiments)
    if not experiments:
        raise DataError("no experiment given")
    ref = experiments[0]
    for e in experiments[1:]:
        if e.inputs != ref.inputs or e.outputs != ref.outputs:
            raise DataError(f"{e.source}: signals {list(e.inputs)} -> {list(e.outputs)} differ from "
                            f"{ref.source}: {list(ref.inputs)} -> {list(ref.outputs)}")
        if not math.isclose(e.dt, ref.dt, rel_tol=1e-6):
            fine, coarse = sorted((e, ref), key=lambda x: x.dt)
            ratio = coarse.dt / fine.dt
            how = (f"bring {fine.source} to dt={coarse.dt:g} s (one sample in {round(ratio)}: "
                   f"Experiment(e.time[::{round(ratio)}], e.u[::{round(ratio)}], e.y[::{round(ratio)}]), its outputs "
                   "low-pass filtered first where they move faster than that)"
                   if abs(ratio - round(ratio)) < 1e-6 else
                   f"resample {fine.source} onto a {coarse.dt:g} s grid (its outputs low-pass filtered first)")
            raise DataError(f"{e.source} is sampled at dt={e.dt:g} s but {ref.source} at dt={ref.dt:g} s; "
                            f"all experiments of one identification need the same sample time: log them at one rate, "
                            f"or {how}")
    infos = [analyze_experiment(e) for e in experiments] if infos is None else list(infos)
    q, p = len(ref.inputs), len(ref.outputs)
    per_input: list[list[tuple[NDArray[np.float64], float]]] = [[] for _ in range(q)]
    kinds = set()
    for e, info in zip(experiments, infos):
        if info.kind == "general":
            raise ExcitationError(f"{e.source}: {info.describe(e)}; the step/impulse path needs one test per "
                                  "input, each a single step or a single pulse (use method 'okid' for "
                                  "general records)")
        j = info.moving_inputs[0]
        s = e.y[info.start:] - info.y0
        if info.kind == "step":
            d = np.diff(s, axis=0, prepend=0.0)
        else:
            d = s
        # an output read in steps coarser than its noise (its changes spread less than a uniform rounding over
        # one step): its rounding in each d, differenced for a step; the tail of h reads exact zeros there, no
        # noise at all. Finer steps leave the noise measurable, and its measure as it is
        rounding = coarse_resolution(e.y, axis=0) / math.sqrt(6 if info.kind == "step" else 12)
        per_input[j].append((d, info.amplitude[j], rounding))
        kinds.add(info.kind)
    missing = [ref.inputs[j] for j in range(q) if not per_input[j]]
    if missing:
        raise ExcitationError(f"no test moves input(s) {', '.join(missing)}; add a step or impulse test "
                              "for each input, or identify without it (leave it out of --inputs; in Python, of "
                              "the records' inputs), its channels then unknown")
    L = min(d.shape[0] for col in per_input for d, _, _ in col)
    h = np.zeros((L, p, q))
    floor = np.zeros((p, q))
    for j, col in enumerate(per_input):
        # least squares over repeated tests: sum a_i d_i / sum a_i^2 (d_i = a_i h + noise)
        num = sum(a * d[:L] for d, a, _ in col)
        total = sum(a * a for _, a, _ in col)
        h[:, :, j] = num / total
        floor[:, j] = np.sqrt(sum(a * a * r ** 2 for _, a, r in col)) / total
    u0 = np.mean([i.u0 for i in infos], axis=0)
    y0 = np.mean([i.y0 for i in infos], axis=0)
    method = "+".join(k for k in ("step", "impulse") if k in kinds)
    return MarkovEstimate(h, ref.dt, ref.inputs, ref.outputs, u0, y0, np.maximum(markov_noise_std(h), floor), method,
                          tuple((e.source, i) for e, i in zip(experiments, infos)), floor if floor.any() else None)


def step_deficit(est: MarkovEstimate, experiments: Sequence[Experiment]) -> NDArray[np.float64]:
    """The step-response deficit ``g[k] = s_inf - s[k]`` per unit step, shape (L, p, q).

    For a stable system ``g[k] = C A^k (I - A)^-1 B``: a Markov-like sequence with
    the same ``A`` and ``C`` whose noise is the raw measurement noise (white),
    not its differences. ERA on it is the robust start when noise sits on the
    measured outputs. ``s_inf`` is the mean of the last 10 % of each step response.
    """
    L, p, q = est.h.shape
    g = np.zeros((L, p, q))
    count = np.zeros(q)
    for e, (_, info) in zip(experiments, est.tests):
        if info.kind != "step":
            raise ExcitationError(f"{e.source}: the step-deficit sequence needs step tests")
        j = info.moving_inputs[0]
        a = info.amplitude[j]
        s = (e.y[info.start: info.start + L] - info.y0) / a
        tail = max(5, L // 10)
        g[:, :, j] += (s[-tail:].mean(axis=0) - s)
        count[j] += 1
    return g / np.maximum(count, 1)[None, None, :]


#: Markov parameters (OKID's, or a pulse test's) date a channel's dead time only where they rise this many
#: times their noise (for OKID: three standard errors).
MARKOV_DATED = 10.0 / 3


@dataclass(frozen=True)
class DeadTimes:
    """Dead times estimated from step or pulse tests or OKID's Markov parameters, in samples.

    Attributes
    ----------
    input_delay : ndarray of int, shape (q,)
    output_delay : ndarray of int, shape (p,)
    channel : ndarray, shape (p, q)
        Per-channel estimates (NaN where the channel's response is too weak to tell).
    """

    input_delay: NDArray[np.int64]
    output_delay: NDArray[np.int64]
    channel: NDArray[np.float64]


def _fopdt_delay(s: NDArray[np.float64], max_delay: int, noise: float | None = None) -> float:
    """Dead time of one step response by a first-order-plus-dead-time fit of its early rise.

    The grid is over the delay (whole samples) and the time constant; the gain is
    linear and solved in closed form. Only the rise (to about 2x the 63 % point) is
    fitted, so higher-order shapes later in the response do not bias the delay.
    ``noise``: the error of a sample of ``s`` (by default from its sample-to-sample changes,
    as on a measured step response).
    """
    L = s.size
    tail = max(5, L // 10)
    s_inf = s[-tail:].mean()
    noise = float(measurement_std(s)) if noise is None else float(noise)
    if abs(s_inf) < 8 * noise / math.sqrt(tail) + 1e-300 or abs(s_inf) < 4 * noise:
        return float("nan")
    frac = s / s_inf
    k63 = int(np.argmax(frac >= 0.63)) if np.any(frac >= 0.63) else L - 1
    # the response leaves zero (in either direction: an inverse response dips first) no later
    # than here, so a dead time cannot be longer
    moved = np.nonzero(np.abs(s) > max(4 * noise, 1e-9 * abs(s_inf)))[0]
    max_delay = min(max_delay, int(moved[0]) - 1 if moved.size else max_delay)
    W = min(L, max(2 * k63 + 2, 10))
    k = np.arange(W)
    seg = s[:W]
    thetas = np.arange(0, min(max_delay, W - 2) + 1)
    if not thetas.size:          # the response moves at once: no room for a dead time
        return 0.0
    lag = np.maximum(k[None, :] - thetas[:, None], 0)                    # (delays, W)
    cost = np.empty((40, thetas.size))
    # all delays of one time constant at once (memory: delays x W, not the whole grid)
    for i, tau in enumerate(np.geomspace(0.3, max(2.0, 3.0 * k63), 40)):
        basis = np.where(lag > 0, 1.0 - math.exp(-1.0 / tau) ** lag, 0.0)
        bb = np.sum(basis ** 2, axis=-1)
        K = np.divide(basis @ seg, bb, out=np.zeros_like(bb), where=bb > 0)
        cost[i] = np.where(bb > 0, np.sum((seg - K[:, None] * basis) ** 2, axis=-1), np.inf)
    best = np.unravel_index(int(np.argmin(cost)), cost.shape)
    # a dead time must earn its place: the fit must improve by more than noise alone
    # would allow for one extra parameter (about 3 standard deviations of chi-square(1))
    if cost[:, 0].min() - cost[best] < 9.0 * noise ** 2:
        return 0.0
    return float(thetas[best[1]])


def estimate_dead_times(est: MarkovEstimate | OkidEstimate, experiments: Sequence[Experiment], *,
                        max_delay: int | None = None) -> DeadTimes:
    """Input and output dead times from step or pulse tests, or from OKID's Markov parameters of general records.

    Each channel's delay ``d_ij`` comes from a first-order-plus-dead-time fit of
    its step response's early rise: the measured one of step tests, else the sum of the
    Markov parameters (a pulse test's, with their noise; OKID's, whose leading ones carry the
    regression's standard error, ``OkidEstimate.leading_std``). A sensor dead time delays every channel of
    its output, an actuator's every channel of its input, so the channel delays
    are split as ``output_delay_i = min_j d_ij`` and ``input_delay_j =
    min_i (d_ij - output_delay_i)`` (kept only from 2 samples on, below the
    scatter of the estimate): a non-minimum-phase or slow channel can only
    over-estimate, and the minimum keeps the part all channels share.

    Parameters
    ----------
    est : MarkovEstimate or OkidEstimate
        Built from ``experiments``: step or pulse tests, or (OKID) any records.
    max_delay : int, optional
        Largest delay considered (default: a tenth of the record, at most 200).
    """
    okid_est = est if isinstance(est, OkidEstimate) else None
    est = est.markov if okid_est is not None else est
    L, p, q = est.h.shape
    max_delay = min(200, L // 10) if max_delay is None else int(max_delay)
    per = [[[] for _ in range(q)] for _ in range(p)]
    steps = okid_est is None and all(info.kind == "step" for _, info in est.tests)
    if not steps:
        # pulse tests and OKID: the step responses the Markov parameters add up to. The regression's
        # white-noise standard error understates OKID's leading parameters' error where disturbances are
        # coloured (a finite ARX is biased there): three times it is their noise
        s = np.cumsum(est.h, axis=0)
        if okid_est is None:
            sig = np.asarray(est.noise_std, dtype=float)
        else:   # an estimate without the standard errors (not from okid()) dates nothing
            sig = 3 * okid_est.leading_std if okid_est.leading_std is not None else np.full((p, q), np.inf)
        peak = np.abs(est.h[1: max_delay + 1]).max(axis=0, initial=0.0)
        for i in range(p):
            for j in range(q):
                # a channel whose Markov parameters stay near zero is too uncertain to date (weakly exciting
                # records: a noisy or inverse start reads as a dead time)
                per[i][j].append(_fopdt_delay(s[:, i, j], max_delay, sig[i, j])
                                 if peak[i, j] >= MARKOV_DATED * sig[i, j] else float("nan"))
    for e, (_, info) in zip(experiments, est.tests if steps else ()):
        j = info.moving_inputs[0]
        s = (e.y[info.start: info.start + L] - info.y0) / info.amplitude[j]
        for i in range(p):
            per[i][j].append(_fopdt_delay(s[:, i], max_delay))
    channel = np.array([[np.nanmedian(v) if np.any(np.isfinite(v)) else np.nan for v in row] for row in per])
    out = np.zeros(p, dtype=np.int64)
    for i in range(p):
        row = channel[i][np.isfinite(channel[i])]
        out[i] = int(row.min()) if row.size else 0
    inp = np.zeros(q, dtype=np.int64)
    for j in range(q):
        col = (channel[:, j] - out)[np.isfinite(channel[:, j])]
        # an actuator delay shows in every output; one sample is within the estimate's scatter
        lag = int(col.min()) if col.size else 0
        inp[j] = lag if lag >= 2 else 0
    return DeadTimes(inp, out, channel)


def remove_dead_times(h: NDArray[np.float64], input_delay: NDArray[np.int64],
                      output_delay: NDArray[np.int64]) -> NDArray[np.float64]:
    """Shift each channel of ``h`` (L, p, q) left by its dead time, shortening to the common length."""
    L, p, q = h.shape
    d = output_delay[:, None] + input_delay[None, :]
    n = L - int(d.max())
    out = np.empty((n, p, q))
    for i in range(p):
        for j in range(q):
            out[:, i, j] = h[d[i, j]: d[i, j] + n, i, j]
    return out


@dataclass(frozen=True, eq=False)
class OkidEstimate:
    """System and observer Markov parameters identified by OKID from arbitrary records.

    Attributes
    ----------
    markov : MarkovEstimate
        System Markov parameters (``method = "okid"``), with the operating point
        estimated from the regression's offsets.
    observer_markov : ndarray, shape (L, p, p)
        ``h_o[k] = C A^(k-1) G`` for k >= 1 (``h_o[0] = 0``), where ``A + G C`` is the
        identified (deadbeat-like) observer: ``-G`` is a Kalman-type gain.
    observer_order : int
        The number of past samples ``l`` in the regression, chosen by BIC.
    residual_std : ndarray, shape (p,)
        One-step prediction error per output.
    trend : bool
        The regression carries a linear drift per record (chosen by BIC where not given): the
        records drift beside what the inputs explain.
    leading_std : ndarray, shape (p, q), or None
        Standard error of the leading Markov parameters (the regression's coefficient of the
        current input): the noise against which a dead time's zeros are told from a slow rise.
    """

    markov: MarkovEstimate
    observer_markov: NDArray[np.float64]
    observer_order: int
    residual_std: NDArray[np.float64]
    trend: bool = False
    leading_std: NDArray[np.float64] | None = None


def _okid_regression(exps, u0s, ell, trend=False):
    """Rows [u_k, v_(k-1) .. v_(k-l), one-hot offset(, one-hot drift)] and targets y_k, v = [u; y]
    (deviations); a drift is the time from the record's middle, in record lengths."""
    q, p = exps[0].u.shape[1], exps[0].y.shape[1]
    blocks, targets = [], []
    n_exp = len(exps)
    for e_idx, (e, u0) in enumerate(zip(exps, u0s)):
        du = e.u - u0
        y = e.y
        N = y.shape[0]
        if N <= ell:
            continue
        rows = N - ell
        cols = [du[ell:]]
        v = np.hstack([du, y])
        for i in range(1, ell + 1):
            cols.append(v[ell - i: N - i])
        one = np.zeros((rows, n_exp))
        one[:, e_idx] = 1.0
        cols.append(one)
        if trend:
            ramp = np.zeros((rows, n_exp))
            ramp[:, e_idx] = (np.arange(ell, N) - (N - 1) / 2) / N
            cols.append(ramp)
        block, target = np.hstack(cols), y[ell:]
        if e.missing is not None:
            # a row whose target or lagged outputs were not measured (a bridged gap's fill-in) is left out
            ok = e.measured
            valid = ok[ell:].copy()
            for i in range(1, ell + 1):
                valid &= ok[ell - i: N - i]
            block, target = block[valid], target[valid]
        blocks.append(block)
        targets.append(target)
    return np.vstack(blocks), np.vstack(targets), q, p


def okid(experiments: Sequence[Experiment], infos: Sequence[TestInfo], *, observer_order: int | None = None,
         n_markov: int | None = None, trend: bool | None = False) -> OkidEstimate:
    """Observer/Kalman filter identification (Juang, Phan, Horta & Longman 1993).

    The outputs are regressed on the current input and ``l`` past inputs and
    outputs, ``y_k = c_e + D u_k + sum_i Ybar_i [u_(k-i); y_(k-i)]``, with one offset
    ``c_e`` per experiment (so no rest period is needed: the operating point is
    estimated), then the system Markov parameters are recovered recursively::

        Y_0 = D,  Y_k = Ybar1_k + sum_(i=1..k) M_i Y_(k-i)   (M_i: coefficients of y_(k-i))

    (``Ybar1_k = 0`` beyond ``l``). ``l`` is chosen by BIC among 2, 4, 8, ... unless given (1 where
    the records are too short for 2), and a smaller one where BIC's Markov parameters cannot simulate
    the records (:func:`_simulating_observer`). With ``trend`` each record also gets a linear drift;
    ``trend=None`` lets BIC decide at the chosen ``l`` (a drift the inputs do not explain would
    otherwise bend the Markov parameters).

    Raises
    ------
    ExcitationError
        An input that moves in no record, too few samples for the smallest
        observer order, or a regression the inputs do not make well-posed.
    """
    exps = list(experiments)
    q, p = exps[0].u.shape[1], exps[0].y.shape[1]
    u0s = [i.u0 for i in infos]
    moved = np.zeros(q, bool)
    for i in infos:
        moved[list(i.moving_inputs)] = True
    if not moved.all():
        names = ", ".join(exps[0].inputs[j] for j in np.nonzero(~moved)[0])
        raise ExcitationError(f"input(s) {names} never move in any record: OKID cannot tell their effect; "
                              "add a record that excites them, or leave them out of the inputs (--inputs; a "
                              "constant input is part of the operating point)")
    n_total = sum(e.n_samples for e in exps)
    if observer_order is None:
        candidates = [2 ** k for k in range(1, 9)]
    else:
        candidates = [int(observer_order)]
    results = []

    def size(ell: int) -> tuple[int, int]:
        """The regression's coefficients (per output) and rows for an observer of order ``ell``."""
        return q + ell * (q + p) + len(exps), sum(max(e.n_samples - ell, 0) for e in exps)

    for ell in candidates:
        (n_par, n_rows), need = size(ell), 3
        if n_rows < need * n_par and not results and observer_order is None and ell == 2:
            # a short record of many inputs (a few dozen samples: an environmental or economic series): the
            # smallest observer, where its regression still has twice the rows it has coefficients
            ell, need = 1, 2
            n_par, n_rows = size(ell)
        if n_rows < need * n_par:
            if not results:
                raise ExcitationError(f"too few samples ({n_total} in all) for an observer of order {ell}: it "
                                      f"needs at least {need * n_par + ell} ({need} x its {n_par} coefficients); "
                                      "record longer" + (" or give a smaller observer order" if observer_order else ""))
            break
        Phi, Y, _, _ = _okid_regression(exps, u0s, ell)
        scale = np.linalg.norm(Phi, axis=0)
        scale[scale == 0] = 1.0
        # persistent excitation: the input lags alone must be full rank (the output lags of
        # noise-free data are collinear once l exceeds the minimal observer order; that is fine)
        ucols = np.r_[np.arange(q), (q + np.arange(ell)[:, None] * (q + p) + np.arange(q)[None, :]).ravel()]
        sv = np.linalg.svd((Phi / scale)[:, ucols], compute_uv=False)
        coef, *_ = np.linalg.lstsq(Phi / scale, Y, rcond=1e-12)
        if sv[-1] < 1e-8 * sv[0]:
            if not results:
                # how many directions the inputs and their lags span of those the regression needs: inputs
                # that move together, or multisines on the same few lines for every input, span too few
                rank = int(np.sum(sv > 1e-8 * sv[0]))
                raise ExcitationError(f"the records do not excite the system enough for an observer of order "
                                      f"{ell}: the inputs and their lags span {rank} of the {ucols.size} "
                                      "directions its regression needs (inputs that move together, or that "
                                      "share the same few frequencies, cannot be told apart); give each input "
                                      "moves of its own (steps at different times, a random binary sequence "
                                      "per input, or frequencies of its own) or longer records")
            break
        coef = coef / scale[:, None]
        R = Y - Phi @ coef
        Sig = R.T @ R / R.shape[0]
        sign, logdet = np.linalg.slogdet(Sig)
        bic = R.shape[0] * logdet + p * n_par * math.log(R.shape[0])
        results.append((bic, ell, coef, np.sqrt(np.diag(Sig))))
        # BIC above its best twice in a row: a dead time makes a rise and then a fall (lags that stop short
        # of it help the regression little; a 5-state plant behind 8 samples: 8 lags rose, 16 fell far)
        best_bic = min(r[0] for r in results)
        if len(results) >= 3 and min(results[-1][0], results[-2][0]) > best_bic and observer_order is None:
            break
    bic, ell, coef, rstd = min(results, key=lambda r: r[0])
    if observer_order is None:
        bic, ell, coef, rstd = _simulating_observer(results, (bic, ell, coef, rstd), exps, u0s, q, p)
    use_trend = bool(trend)
    if trend is None or trend:
        with_trend = _okid_fit(exps, u0s, ell, True)
        if trend or with_trend[0] < bic:
            use_trend = True
            bic, coef, rstd = with_trend
    coef = coef.T  # (p, n_par)
    D = coef[:, :q].copy()
    # a direct feedthrough only where the regression tells it from zero (3 standard errors): a sampled
    # plant behind a zero-order hold has none, and a free D fits noise at every input change
    # (standard error of a coefficient: the residual std over the part of its column the other
    # columns do not explain, which stays defined where the output lags are collinear)
    Phi, _, _, _ = _okid_regression(exps, u0s, ell, use_trend)
    scale = np.linalg.norm(Phi, axis=0)
    scale[scale == 0] = 1.0
    A = Phi / scale
    own = np.empty(q)
    for j in range(q):
        rest = np.delete(A, j, axis=1)
        fit, *_ = np.linalg.lstsq(rest, A[:, j], rcond=1e-12)
        own[j] = np.linalg.norm(A[:, j] - rest @ fit) * scale[j]
    d_std = rstd[:, None] / np.maximum(own, 1e-300)[None, :]
    D[np.abs(D) < 3 * d_std] = 0.0
    Ybar1, M = _observer_blocks(coef, ell, q, p)
    offsets = coef[:, q + ell * (q + p): q + ell * (q + p) + len(exps)].T  # (n_exp, p)
    N_max = max(e.n_samples for e in exps)
    L = int(n_markov) if n_markov is not None else N_max
    h, ho = _markov_recursion(D, Ybar1, M, L, observer=True)
    # operating point: y0 from the offsets at steady state, (I - sum M) y0 = c + (D + sum Ybar1) * 0
    IminusM = np.eye(p) - M[1:].sum(axis=0)
    y0s = np.array([np.linalg.solve(IminusM, c) for c in offsets])
    u0 = np.mean(u0s, axis=0)
    y0 = y0s.mean(axis=0)
    tests = tuple((e.source, replace(i, y0=y0e)) for e, i, y0e in zip(exps, infos, y0s))
    est = MarkovEstimate(h, exps[0].dt, exps[0].inputs, exps[0].outputs, u0, y0, np.zeros((p, q)), "okid", tests)
    return OkidEstimate(est, ho, ell, rstd, use_trend, d_std)


def _observer_blocks(coef, ell, q, p):
    """The regression's lag coefficients (``coef``: (p, n_par), columns as :func:`_okid_regression` lays them
    out) as ``Ybar1`` (l + 1, p, q) and ``M`` (l + 1, p, p), index 0 unused."""
    Ybar1, M = np.zeros((ell + 1, p, q)), np.zeros((ell + 1, p, p))
    for i in range(1, ell + 1):
        blk = coef[:, q + (i - 1) * (q + p): q + i * (q + p)]
        Ybar1[i], M[i] = blk[:, :q], blk[:, q:]
    return Ybar1, M


def _markov_recursion(D, Ybar1, M, L, *, observer=False):
    """The system Markov parameters (L, p, q) of the observer's coefficients (``Ybar1``, ``M``: (l + 1, p, q)
    and (l + 1, p, p), index 0 unused), and with ``observer`` the observer gain's (L, p, p), else None."""
    ell, p, q = Ybar1.shape[0] - 1, D.shape[0], D.shape[1]
    h = np.zeros((L, p, q))
    h[0] = D
    ho = np.zeros((L, p, p)) if observer else None
    for k in range(1, L):
        acc = Ybar1[k].copy() if k <= ell else np.zeros((p, q))
        acc_o = (-M[k].copy() if k <= ell else np.zeros((p, p))) if observer else None
        for i in range(1, min(k, ell) + 1):
            acc += M[i] @ h[k - i]
            if observer and i < k:
                acc_o += M[i] @ ho[k - i]
        h[k] = acc
        if observer:
            ho[k] = acc_o
        if k > 4 * ell and np.abs(h[k]).max() < 1e-12 * np.abs(h[:k]).max():
            break
    return h, ho


def _simulated_fit(coef, ell, exps, u0s, q, p) -> float:
    """The fit (%) of the records by the system Markov parameters of the regression's coefficients
    (n_par, p) simulated from rest as a convolution, each record's mean error removed: min over
    records and outputs."""
    c = coef.T
    Ybar1, M = _observer_blocks(c, ell, q, p)
    N_max = max(e.n_samples for e in exps)
    worst = np.inf
    with np.errstate(over="ignore", invalid="ignore"):      # an unstable observer's parameters overflow
        h, _ = _markov_recursion(c[:, :q], Ybar1, M, N_max)
        for e, u0 in zip(exps, u0s):
            du, N = e.u - u0, e.n_samples
            for a in range(p):
                y = sum(signal.fftconvolve(du[:, j], h[:N, a, j])[:N] for j in range(q))
                r = e.y[:, a] - y
                ref = e.y[:, a] - e.y[:, a].mean()
                fit = 100.0 * (1.0 - np.linalg.norm(r - r.mean()) / max(np.linalg.norm(ref), 1e-300))
                worst = min(worst, fit if np.isfinite(fit) else -np.inf)
    return float(worst)


#: The observer BIC chose is replaced by a smaller one where its Markov parameters simulate the records
#: worse than this (%), a smaller one's at least ``OBSERVER_SANE`` (:func:`_simulating_observer`).
OBSERVER_BROKEN = -100.0
OBSERVER_SANE = 0.0


def _simulating_observer(results, chosen, exps, u0s, q, p):
    """BIC's observer (``chosen``, one of ``results``: (BIC, l, coefficients, residual std)), unless its
    system Markov parameters, simulated from rest, fit the records worse than ``OBSERVER_BROKEN`` while
    a smaller observer's fit them at least ``OBSERVER_SANE``: then the best-simulating smaller one.

    BIC judges the regression as a one-step predictor. Where the inputs excite few directions of its
    lags (a multisine's lines seen through many lags, a nonlinearity's harmonics between them), the extra
    lags fit those the inputs leave nearly collinear with coefficients the predictions hardly show, and
    the Markov parameters the recursion makes of them are thousands of times the plant's (a 3x3 multisine
    record of 2,666 samples: a simulation fit of -2601 % at l = 16, 66 % at l = 8; identified from
    l = 16, 3 % on validation, from l = 8, 85 %)."""
    ell = chosen[1]
    if _simulated_fit(chosen[2], ell, exps, u0s, q, p) >= OBSERVER_BROKEN:
        return chosen
    smaller = [(r, _simulated_fit(r[2], r[1], exps, u0s, q, p)) for r in results if r[1] < ell]
    sane = [(f, r) for r, f in smaller if f >= OBSERVER_SANE]
    return max(sane, key=lambda fr: fr[0])[1] if sane else chosen


def _okid_fit(exps, u0s, ell, trend):
    """(BIC, coefficients (n_par, p), residual std) of the OKID regression of order ``ell``."""
    Phi, Y, q, p = _okid_regression(exps, u0s, ell, trend)
    scale = np.linalg.norm(Phi, axis=0)
    scale[scale == 0] = 1.0
    coef = np.linalg.lstsq(Phi / scale, Y, rcond=1e-12)[0] / scale[:, None]
    R = Y - Phi @ coef
    Sig = R.T @ R / R.shape[0]
    return (R.shape[0] * np.linalg.slogdet(Sig)[1] + p * Phi.shape[1] * math.log(R.shape[0]), coef,
            np.sqrt(np.diag(Sig)))


def tail_residual(h: NDArray[np.float64], *, tail: float = 0.25) -> NDArray[np.float64]:
    """The last ``tail`` fraction of ``h`` (at least 16 samples) less a cubic trend, shape (m, p q).

    Where the response has died out this is the noise; the cubic removes a slowly
    decaying remainder of the response so it is not mistaken for noise.
    """
    L = h.shape[0]
    m = min(L, max(16, int(tail * L)))
    seg = h[L - m:].reshape(m, -1)
    t = np.linspace(-1.0, 1.0, m)
    deg = min(3, m - 1)
    basis = np.vander(t, deg + 1)
    coef, *_ = np.linalg.lstsq(basis, seg, rcond=None)
    return seg - basis @ coef


def markov_noise_std(h: NDArray[np.float64], *, tail: float = 0.25) -> NDArray[np.float64]:
    """Robust noise standard deviation per channel from the tail of ``h``, shape (p, q).

    The smaller of the median-absolute-deviation estimates of :func:`tail_residual`
    and of its first differences (/ sqrt 2), so what remains of a response is not
    mistaken for noise.
    """
    if h.shape[0] < 8:
        return np.zeros(h.shape[1:])
    res = tail_residual(h, tail=tail)
    return np.minimum(robust_std(res), diff_noise_std(res)).reshape(h.shape[1:])


def noise_domain(h: NDArray[np.float64]) -> Literal["raw", "differenced"]:
    """Where the noise of ``h`` entered: ``"raw"`` if its tail looks differenced, else ``"differenced"``.

    Differencing white noise on a measured step output makes MA(1) noise on the Markov
    parameters, with lag-1 autocorrelation -0.5; noise on the Markov parameters themselves
    (the founding paper's setting) is white. The median over the channels of the tail's
    lag-1 correlation decides, at -0.25.
    """
    res = tail_residual(h)
    num = np.sum(res[1:] * res[:-1], axis=0)
    den = np.sum(res * res, axis=0)
    ok = den > 0
    if not ok.any():
        return "raw"
    rho = float(np.median(num[ok] / den[ok]))
    return "raw" if rho < -0.25 else "differenced"


def fit_domain(h: NDArray[np.float64], tests: Sequence[TestInfo]) -> Literal["raw", "differenced"]:
    """Which records to fit so that the fitted errors are white.

    The Markov parameters of a step test are the differenced record, those of an
    impulse test the record itself. If their noise is white (noise on the Markov
    parameters, the paper's setting), step records are fitted differenced;
    if it looks differenced (noise on the measured outputs), or for impulse and
    general records, the records are fitted as measured.
    """
    if all(i.kind == "step" for i in tests) and noise_domain(h) == "differenced":
        return "differenced"
    return "raw"
