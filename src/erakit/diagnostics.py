"""What in the data or the model deserves attention, each said with what to do about it.

:func:`identification_warnings` are the sentences an identification ends with (the summary's and
the report's warnings): an unstable or non-minimum-phase model, records too short or too coarse for
the modes, weak steps, drift, saturation, residuals that are not white, and records that look
taken with a loop closed (:func:`feedback_inputs`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ._numerics import coarse_resolution, measurement_std, resolution
from .data import Experiment, Records, TestInfo, rest_moving
from .era import EraResult
from .markov import MarkovEstimate
from .models import StateSpaceModel
from .refine import noise_colour
from .validation import ResidualTests

__all__ = ["EXACT_FIT", "FEEDBACK_DETERMINED", "FEEDBACK_LAGS", "FEEDBACK_SHARE", "feedback_inputs",
           "identification_warnings"]

#: Fits (%) above this on every record and output: the model reproduces the records to rounding, and its
#: residuals are rounding errors, not noise (their whiteness says nothing: no warning, no verdict in the report).
EXACT_FIT = 99.9999


def identification_warnings(model: StateSpaceModel, res: EraResult, est: MarkovEstimate, records: Records,
              resid: ResidualTests, fits: NDArray[np.float64],
              feedback: list[tuple[int, float]] | None = None, slowest_mode: float | None = None) -> list[str]:
    """Plain sentences on what in the data or the model deserves attention, each with what to do.

    ``fits`` are the model's fits (%) on the records, per record and output; ``feedback`` the records'
    :func:`feedback_inputs` where the caller has them; ``slowest_mode`` (general records) the slowest mode,
    in record lengths, the records resolve (:class:`~erakit.search.SearchPolicy`): a slower one the
    searches kept integrates the inputs.
    """
    general = all(i.kind == "general" for i in records.tests)
    out = _model_warnings(model, res, est, records.longest * model.dt if general else None, slowest_mode)
    coarse = _coarse_resolution(records)
    for k, step in coarse.items():
        out.append(f"{model.outputs[k]} reads in steps of {step:.3g} (the logger's or sensor's resolution), coarser "
                   f"than its noise: its rounding, up to {step / 2:.3g}, is in the residuals, and a settled reading "
                   "holds one value; log it with more digits where the logger allows")
    for e, i in records:
        out += _record_warnings(model, e, i, coarse)
    out += _gain_warnings(model, records)
    for j, share in feedback_inputs(records) if feedback is None else feedback:
        head = (f"{model.inputs[j]} follows the past outputs ({100 * share:.0f} % of its variance beyond what "
                "its own past explains): the record looks taken with a loop closed")
        if str(model.provenance.get("refinement", "")).startswith("prediction-error"):
            out.append(f"{head}; the model was fitted with a noise model by prediction error, which stays "
                       "consistent there, but what the loop leaves unexcited stays uncertain (see the intervals); "
                       "a dither the controller does not see, or set-point steps, make it informative")
        else:
            out.append(f"{head}, where an output-error model is biased by the noise the loop feeds back; identify "
                       "with noise_model='innovations' (--noise-model innovations), open the loop for the test, or "
                       "add a dither the controller does not see")
    # an output no mode and no feedthrough reaches: the records show no response of it at all
    still = [k for k in range(model.n_outputs) if not np.any(model.C[k]) and not np.any(model.D[k])]
    for k in still:
        out.append(f"the records show no response of {model.outputs[k]} to any input (the model holds it at its "
                   "level); leave it out of --outputs if it is not the plant's, else check its sensor or step "
                   "harder")
    for (e, i), row in zip(records, fits):
        for k, name in enumerate(model.outputs):
            if row[k] < POOR_FIT and k not in still:
                out.append(_poor_fit(model, e, i, name, float(row[k]), resid.white[k]))
    exact = bool(np.all(fits > EXACT_FIT))
    for k, name in enumerate(model.outputs):
        if not resid.white[k] and not exact:  # rounding-level residuals of exact data are not noise
            out.append(f"the residuals of {name} are not white (Ljung-Box p = {resid.whiteness_p[k]:.2g}): "
                       "unmodelled dynamics or coloured noise; try a higher order or check the sensor")
    return out


#: A DC gain whose 95 % interval is wider than this fraction of it gets a warning (where the channel
#: matters: its steady effect is at least a tenth of the largest on that output).
GAIN_SPREAD = 0.25


def _gain_warnings(model: StateSpaceModel, records: Records) -> list[str]:
    """DC gains the tests leave uncertain, with the test that should have pinned them."""
    unc = model.uncertainty
    if "dc_gain" not in unc or "dc_gain_ci95" not in unc:
        return []
    g, half = np.asarray(unc["dc_gain"], float), np.asarray(unc["dc_gain_ci95"], float)
    kinds: dict[int, str] = {}
    for _, i in records:
        for j in i.moving_inputs:
            kinds.setdefault(j, i.kind)
    out = []
    effect = np.abs(g) * np.max([np.abs(i.amplitude) for _, i in records], axis=0)[None, :]
    for r, yo in enumerate(model.outputs):
        for c, ui in enumerate(model.inputs):
            if not (np.isfinite(half[r, c]) and half[r, c] > GAIN_SPREAD * abs(g[r, c])
                    and effect[r, c] >= 0.1 * effect[r].max() > 0):
                continue
            fix = {"impulse": "the pulse is too short or too weak for the noise: a longer or larger pulse, or a "
                              "step test, pins it",
                   "step": "the step is too small for the noise, or the record too short for the slow modes"}.get(
                kinds.get(c, ""), "the record excites it too little at low frequency: longer or slower excitation "
                                  "pins it")
            out.append(f"the DC gain {ui} -> {yo} is {g[r, c]:.4g} +- {half[r, c]:.2g} (95 %, "
                       f"+-{100 * half[r, c] / abs(g[r, c]):.0f} %): {fix}")
    return out


#: A model that explains less than this share (%) of an output on a record it was built from gets a warning.
POOR_FIT = 50.0


def _poor_fit(model: StateSpaceModel, e: Experiment, i: TestInfo, name: str, fit: float, white: bool) -> str:
    """The warning for a poor fit on an identification record, with the causes that fit what was seen."""
    causes = []
    if i.kind == "general" and not i.at_rest:
        causes.append("a drift or a disturbance the inputs do not explain (try --detrend linear or "
                      "--noise-model innovations)")
    if not white:
        causes.append("dynamics the order leaves out (try a higher --order)")
    causes.append("an output that hardly responds to these inputs (its response buried in the noise), a "
                  "nonlinearity, or a damaged record (look at the plot)")
    return (f"the model explains only {fit:.1f} % of {name} on {e.source}, a record it was built from: likely "
            + "; or ".join(causes))


def _model_warnings(model: StateSpaceModel, res: EraResult, est: MarkovEstimate, general_s: float | None,
                    slowest_mode: float | None) -> list[str]:
    """``general_s``: the longest record's duration where every record is a general one (None: tests)."""
    out = []
    if not model.is_stable():
        out.append("the identified model is unstable; check the data for drift or choose a lower order")
    if not model.is_minimum_phase():
        out.append("the model has right-half-plane zeros (non-minimum phase: its response starts the wrong way): "
                   "this limits the control bandwidth; if the plant is not known to be so, suspect the order or the "
                   "dead times")
    dt = model.dt
    modes = model.modes()
    taus = [m.time_constant_s for m in modes if m.kind == "real" and m.stable]
    record_s = est.n_samples * dt
    integrating = [t for t in taus if general_s is not None and slowest_mode is not None
                   and t > slowest_mode * general_s]
    if integrating:
        out.append(f"{len(integrating)} mode(s) slower than the records resolve ({max(integrating):.3g} s; the records "
                   f"last {general_s:.4g} s) integrate the inputs: the plant integrates (a level, a position) or "
                   "settles too slowly for these records to tell; the model is right over the records' time "
                   "scale, but its time constants and DC gains through those modes are not determined (treat "
                   "them as integrators, or record a step test until it settles, if it does)")
    elif general_s is not None and taus and max(taus) * 5 > general_s:
        out.append(f"the records ({general_s:.4g} s) are shorter than 5 x the slowest time constant "
                   f"({max(taus):.4g} s): the DC gains extrapolate beyond what they show; record longer")
    elif taus and max(taus) * 5 > record_s:
        out.append(f"the record after the test ({record_s:.4g} s) is shorter than 5 x the slowest time constant "
                   f"({max(taus):.4g} s): the steady state is not reached; record longer")
    fast = modes.near_nyquist(dt)
    if fast:
        out.append(f"{len(fast)} mode(s) are within a factor 2.5 of the Nyquist limit or aliased (sampling "
                   f"{1 / dt:.4g} Hz): sample faster (at least 10 samples per fastest time constant or period) "
                   "and low-pass filter before sampling")
    s, n = res.singular_values, res.order.order
    if res.order.rule == "noise-floor" and res.order.noise_floor > 0 and n <= s.size and \
            s[n - 1] < 2 * res.order.noise_floor:
        out.append(f"the last kept singular value s_{n} = {s[n - 1]:.3g} is within 2x the noise floor "
                   f"{res.order.noise_floor:.3g}: that mode is weakly supported; a larger step or longer test helps")
    return out


def _coarse_resolution(records: Records) -> dict[int, float]:
    """The outputs that read in steps coarser than their noise in some record (their sample-to-sample changes
    spread less than a uniform rounding over one step would): output index -> the step."""
    out: dict[int, float] = {}
    for e, _ in records:
        step = coarse_resolution(e.y, axis=0)
        for k in np.flatnonzero(step):
            out[int(k)] = max(out.get(int(k), 0.0), float(step[k]))
    return out


def _record_warnings(model: StateSpaceModel, e: Experiment, i: TestInfo, coarse: dict[int, float]) -> list[str]:
    out = []
    rested = i.at_rest and not i.at_first_sample   # otherwise the operating point is estimated
    if rested and i.start < 10:
        out.append(f"{e.source}: only {i.start} rest sample(s) before the test; the operating point is "
                   "uncertain (record at least a few time constants of rest)")
    if i.at_first_sample:
        out.append(f"{e.source}: the step acts from the first sample, so no rest was recorded; its level before "
                   "the step is taken as 0 for the input and as the first sample for the outputs")
    y = e.y
    noise = measurement_std(y, axis=0)
    # a fitted noise autoregression: a slow disturbance drifts further than its changes suggest
    colour = noise_colour(model.provenance.get("noise_autoregression"), y.shape[1])
    for k, name in enumerate(e.outputs):
        col = y[:, k]
        # read in steps, a noisy output settled near its extreme visits that level less often than the next
        # one in (the tail of its noise), where a clipped one piles up there
        step = float(resolution(col))
        at_edge = 0
        for edge, inward in ((col.max(), -step), (col.min(), step)):
            count = int(np.sum(col == edge))
            if not step or count > np.sum(np.abs(col - edge - inward) < step / 2):
                at_edge = max(at_edge, count)
        if at_edge >= max(5, 0.05 * col.size) and np.ptp(col) > 0:
            # read in coarse steps, a settled output holds its last one as a clipped one would
            settled = f", or a settled reading in steps of {coarse[k]:.3g}" if k in coarse else ""
            out.append(f"{e.source}: {name} sits at its extreme value for {at_edge} samples: saturation or "
                       f"clipping{settled}; keep the test inside the sensor's and the plant's range")
    if i.kind == "step":
        out += _step_warnings(model, e, i, noise, colour)
    if rested:
        moving, drift = rest_moving(y, i.start, colour)
        for k in np.flatnonzero(moving):
            out.append(f"{e.source}: {e.outputs[k]} drifts by {drift[k]:.3g} during the rest period: the plant "
                       "was not at rest (the fit weighs an initial state or a drift per record for it, see the "
                       "operating point); wait longer before the step next time")
    return out


def _step_warnings(model: StateSpaceModel, e: Experiment, i: TestInfo, noise: NDArray[np.float64],
                   colour: NDArray[np.float64]) -> list[str]:
    """A step too small for the noise, or a record that ends before steady state (beyond what the
    noise, ``colour`` times as far-reaching where it is correlated, explains)."""
    out = []
    j = i.moving_inputs[0]
    resp = e.y[i.start:] - i.y0
    tail = min(max(5, resp.shape[0] // 10), resp.shape[0])  # a record may end a few samples after its step
    if tail < 3:
        return out
    steady = resp[-tail:].mean(axis=0)
    for k, name in enumerate(e.outputs):
        if noise[k] > 0 and abs(steady[k]) < 10 * noise[k] and abs(model.dc_gain()[k, j]) > 0:
            out.append(f"{e.source}: the step on {e.inputs[j]} moves {name} by {steady[k]:.3g}, only "
                       f"{abs(steady[k]) / noise[k]:.1f} x its noise; use a larger step if the plant allows")
        seg = resp[-tail:, k]
        t = np.arange(tail) - (tail - 1) / 2
        drift = abs(t @ seg / (t @ t)) * tail
        if drift > max(0.02 * abs(steady[k]), 4 * noise[k] * colour[k] / np.sqrt(tail / 12)):
            out.append(f"{e.source}: {name} still moves by {drift:.3g} over the last {tail} samples: the "
                       "record ends before steady state; record longer")
    return out


#: Past samples of the outputs and inputs the feedback test regresses an input on.
FEEDBACK_LAGS = 10
#: An input counts as fed back where the past outputs explain at least this share of what its own
#: past leaves of it (and BIC prefers them): a few percent is what a finite open-loop record shows.
FEEDBACK_SHARE = 0.05
#: An input whose own past explains at least this share of its variance is deterministic to the test
#: and is not tested (a multisine: 1 - 1e-6 and more; DaISy's CD player arm, closed-loop data made
#: open-loop equivalent by taking the inputs' part the reference explains: 0.9994 and 0.9997, where the
#: test read 87 % and 20 % of feedback; the closed-loop benchmark's PI outputs: 0.76-0.85).
FEEDBACK_DETERMINED = 0.999
#: The own past that judges whether an input is deterministic (a multisine of up to half as many lines).
FEEDBACK_DETERMINED_LAGS = 100


def feedback_inputs(records: Records) -> list[tuple[int, float]]:
    """The inputs of general records that follow the past outputs: ``(input, share of its variance the
    past outputs explain)``, for each input where BIC prefers the regression on past inputs and outputs
    to that on past inputs alone and the share is at least ``FEEDBACK_SHARE``.

    An input a controller computes from the measured outputs is correlated with their past; an
    open-loop excitation is not. On such records output-error and subspace fits are biased (the
    noise reaches the input through the loop).
    """
    if not all(i.kind == "general" for i in records.tests):
        return []
    q = records.experiments[0].u.shape[1]
    # one regression over all records (several of them where a logger's gaps split a record): its lags
    # set by the longest, the inputs' own past over their hold too: an open-loop excitation held for H
    # samples at a time (a random binary signal's clock) is predictable from its past only over more
    # than H samples, and the past outputs, which carry older inputs through the plant and its dead
    # times, would otherwise seem to predict its switches
    longest = max(e.n_samples for e in records.experiments)
    ell = min(FEEDBACK_LAGS, longest // 20)
    ell_u = min(FEEDBACK_LAGS + max(max(_hold(e.u) for e in records.experiments) - 1, 0), longest // 20)
    k0 = max(ell, ell_u)
    if ell < 1:
        return []
    out = []
    for j in range(q):
        rows, rows_y, target = [], [], []
        for e in records.experiments:
            N = e.n_samples
            if N <= 2 * k0:     # too short a piece to regress on that past
                continue
            u, y = e.u - e.u.mean(axis=0), e.y - e.y.mean(axis=0)
            rows.append(np.hstack([u[k0 - i: N - i] for i in range(1, ell_u + 1)] + [np.ones((N - k0, 1))]))
            rows_y.append(np.hstack([y[k0 - i: N - i] for i in range(1, ell + 1)]))
            target.append(u[k0:, j])
        if not rows:
            continue
        X, Xy, z = np.vstack(rows), np.vstack(rows_y), np.concatenate(target)
        n = z.size
        rss0 = _rss(X, z)
        rss1 = _rss(np.hstack([X, Xy]), z)
        if rss0 <= 0 or rss1 <= 0 or rss0 <= (1 - FEEDBACK_DETERMINED) * float(z @ z) \
                or _deterministic(records, j, longest):
            # an input its own past predicts all but entirely (a multisine, any periodic signal) carries no
            # noise a loop fed back, which is what biases open-loop fits; and the sliver its past leaves is
            # what the outputs' echo of its older values predicts best, so the test cannot tell there
            continue
        bic0, bic1 = n * math.log(rss0 / n) + X.shape[1] * math.log(n), \
            n * math.log(rss1 / n) + (X.shape[1] + Xy.shape[1]) * math.log(n)
        if bic1 < bic0 and 1 - rss1 / rss0 >= FEEDBACK_SHARE:
            out.append((j, float(1 - rss1 / rss0)))
    return out


def _deterministic(records: Records, j: int, longest: int) -> bool:
    """Whether input ``j``'s own long past (``FEEDBACK_DETERMINED_LAGS`` samples, at most a 20th of the longest
    record) predicts it to ``FEEDBACK_DETERMINED``: a multisine of F lines is an autoregression of order 2F,
    beyond the feedback test's lags from a few lines on (one of 25 lines read 6 % of feedback there)."""
    ell = min(FEEDBACK_DETERMINED_LAGS, longest // 20)
    rows, target = [], []
    for e in records.experiments:
        N = e.n_samples
        if N > 2 * ell >= 2:
            x = e.u[:, j] - e.u[:, j].mean()
            rows.append(np.column_stack([x[ell - i: N - i] for i in range(1, ell + 1)] + [np.ones(N - ell)]))
            target.append(x[ell:])
    if not rows:
        return False
    z = np.concatenate(target)
    return _rss(np.vstack(rows), z) <= (1 - FEEDBACK_DETERMINED) * float(z @ z)


def _hold(u: NDArray[np.float64]) -> int:
    """The longest of the inputs' median hold (samples between changes) in a record (N, q)."""
    holds = [0]
    for x in u.T:
        changes = np.flatnonzero(np.diff(x) != 0)
        if changes.size > 1:
            holds.append(int(np.median(np.diff(changes))))
    return max(holds)


def _rss(X: NDArray[np.float64], z: NDArray[np.float64]) -> float:
    scale = np.maximum(np.linalg.norm(X, axis=0), 1e-300)
    coef = np.linalg.lstsq(X / scale, z, rcond=1e-10)[0]
    r = z - (X / scale) @ coef
    return float(r @ r)
