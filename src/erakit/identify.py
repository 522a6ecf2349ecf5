"""The identification pipeline: experiments in, a validated model out.

:func:`identify` recognises each record's test kind, estimates the Markov
parameters (:mod:`erakit.markov`), realizes them by ERA (:mod:`erakit.era`),
chooses the order (:mod:`erakit.order`), refines it by maximum likelihood
(:mod:`erakit.refine`), letting shared-mode and per-channel models compete by BIC,
and scores the model against every record it was built from.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import __version__
from ._validation import check_choice
from .data import Experiment, TestInfo, analyze_experiment
from .era import EraResult, era, era_dc, era_step_deficit
from .exceptions import DataError, ErakitError, ExcitationError
from ._progress import stage
from .hankel import reused_svds
from .markov import (MarkovEstimate, OkidEstimate, estimate_dead_times, markov_from_experiments,
                     markov_noise_std, okid, remove_dead_times, step_deficit)
from .models import StateSpaceModel
from .refine import Refinement, channel_model, extend, extend_channels, noise_domain, refine as _refine_model
from .validation import ResidualTests, residual_tests, simulation_fit

__all__ = ["Identification", "identify", "METHODS"]

#: Values of ``method`` accepted by :func:`identify`.
METHODS = ("auto", "step", "impulse", "okid", "era-dc")
#: Values of ``structure`` accepted by :func:`identify`.
STRUCTURES = ("auto", "shared", "channels")
#: With ``structure="auto"``, per-channel models compete only up to this many channels (outputs x
#: inputs): beyond, a transfer-function matrix is not a model anyone designs on (and costs a pole each).
MAX_CHANNELS = 16


@dataclass(frozen=True, eq=False)
class Identification:
    """Everything an identification produced.

    Attributes
    ----------
    model : StateSpaceModel
        The identified discrete model (deviation variables about ``u0``/``y0``).
    era : EraResult
        Singular values, order choice, Hankel size and SVD details.
    markov : MarkovEstimate
        The Markov parameters ERA was given.
    experiments : tuple of Experiment
    tests : tuple of TestInfo
        The recognised test of each experiment.
    fits : ndarray, shape (n_experiments, p)
        Simulation fit in percent of the model on each experiment.
    method : str
        The path taken (``"step"``, ``"impulse"`` or ``"step+impulse"``).
    warnings : tuple of str
        Things a user should know about the data or the model.
    refinement : Refinement or None
        The maximum-likelihood refinement, with the uncertainty, if one was made.
    residuals : ResidualTests or None
        Whiteness and input cross-correlation of the residuals on the records used.
    validation : tuple of (Experiment, TestInfo, fits)
        Held-out records and the model's fit per output on each.
    observer_gain : ndarray, shape (n, p), or None
        For the OKID path: the identified observer gain ``G`` (``A + G C`` is the
        observer; ``-G`` is the Kalman-type predictor gain for the model).
    """

    model: StateSpaceModel
    era: EraResult
    markov: MarkovEstimate
    experiments: tuple[Experiment, ...]
    tests: tuple[TestInfo, ...]
    fits: NDArray[np.float64]
    method: str
    warnings: tuple[str, ...]
    refinement: Refinement | None = None
    residuals: ResidualTests | None = None
    validation: tuple[tuple[Experiment, TestInfo, NDArray[np.float64]], ...] = ()
    observer_gain: NDArray[np.float64] | None = None

    def summary(self) -> str:
        """A plain-text summary: tests, order and why, modes, fits."""
        lines = [f"erakit {__version__}: {self.method} identification, {len(self.experiments)} experiment(s)"]
        for e, t in zip(self.experiments, self.tests):
            lines.append(f"  {e.source}: {t.describe(e)}")
        lines.append(f"Hankel {self.era.rows} x {self.era.cols} blocks, SVD {self.era.svd_method}")
        lines.append(f"order {self.era.order.order}: {self.era.order.reason}")
        lines.append(str(self.model.modes()))
        unc = self.model.uncertainty
        chans = unc.get("time_constant_channels") or []
        if any(chans):
            by: dict[str, list[str]] = {}
            for c, t, h in zip(chans, unc["time_constants_s"], unc["time_constants_ci95_s"]):
                by.setdefault(c or "all channels", []).append(f"{t:.4g} +- {h:.2g} s")
            lines.append("time constants by channel (95 % intervals): "
                         + "; ".join(f"{c}: {', '.join(v)}" for c, v in sorted(by.items())))
        for e, f in zip(self.experiments, self.fits):
            fits = ", ".join(f"{n} {v:.2f} %" for n, v in zip(self.model.outputs, f))
            lines.append(f"fit on {e.source}: {fits}")
        for e, _, f in self.validation:
            fits = ", ".join(f"{n} {v:.2f} %" for n, v in zip(self.model.outputs, f))
            lines.append(f"validation on {e.source}: {fits}")
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


@reused_svds()  # the order scan realizes the same Hankel matrices at several orders
def identify(experiments: Experiment | Sequence[Experiment], *, method: str = "auto",
             order: int | str = "auto", rows: int | None = None, cols: int | None = None,
             svd: str = "auto", max_order: int | None = None, refine: bool = True,
             dead_times: bool = True, structure: str = "auto", validate: Sequence[Experiment] = (),
             provenance: Mapping[str, Any] | None = None) -> Identification:
    """Identify a MIMO state-space model from step and/or impulse tests.

    Parameters
    ----------
    experiments : Experiment or sequence of Experiment
        One test per input (or several: repeated tests of an input are averaged
        by least squares). All records share dt and signal names.
    method : {"auto", "step", "impulse"}
        ``"auto"`` recognises each record's test kind; ``"step"`` / ``"impulse"``
        insist on it and refuse records of another kind.
    order : int or "auto"
        Model order, or automatic from the Hankel singular values.
    rows, cols, svd, max_order
        Passed to :func:`~erakit.era`.
    refine : bool
        Refine the ERA model by maximum likelihood (:func:`~erakit.refine`) on
        noisy data (default); with an automatic order, the orders just above the
        noise-floor count compete by BIC. Noise-free data skip it (ERA is exact).
    dead_times : bool
        Estimate input and output dead times from step tests (default) and carry them
        in the model instead of spending states on them; on noisy data each output's
        dead time is then settled by likelihood among its neighbours.
    structure : {"auto", "shared", "channels"}
        Which model class the refinement fits (noisy data; noise-free data keep ERA's
        exact realization). ``"shared"``: every mode may drive every channel (ERA's
        realization, refined).
        ``"channels"``: every channel (output, input) gets poles of its own, a
        transfer-function matrix in state-space form (:func:`~erakit.refine.channel_model`),
        each channel's order grown by BIC. ``"auto"`` (default, with an automatic order
        and refinement, 2 to ``MAX_CHANNELS`` channels): both, and the better BIC wins;
        thermal plants whose paths have their own time constants get all of them, with
        intervals, from fewer parameters. Either way the dead times are settled on the
        shared-mode model first.
    validate : sequence of Experiment
        Held-out records (any excitation, same signals and dt): the model is scored
        on them, not fitted to them.
    provenance : mapping, optional
        Extra provenance entries (e.g. the input files).

    Returns
    -------
    Identification

    Raises
    ------
    ExcitationError
        A record that is neither a step nor a pulse on one input (with the
        supported test kinds named), or an input no test moves.
    DataError
        Records with different dt or signal names.

    Examples
    --------
    >>> from erakit import identify
    >>> from erakit.benchmark import simulate_step_tests
    >>> ident = identify(simulate_step_tests())
    >>> ident.model.n_states, ident.method
    (6, 'step')
    """
    check_choice(method, "method", METHODS)
    check_choice(structure, "structure", STRUCTURES)
    exps = [experiments] if isinstance(experiments, Experiment) else list(experiments)
    if not exps:
        raise DataError("no experiment given")
    stage("reading the tests")
    infos = [analyze_experiment(e) for e in exps]
    general = method == "okid" or (method == "auto" and any(i.kind == "general" for i in infos))
    for e, info in zip(exps, infos):
        if method in ("step", "impulse") and info.kind != method:
            raise ExcitationError(f"{e.source} is a{'n' if info.kind == 'impulse' else ''} {info.kind} test "
                                  f"({info.describe(e)}) but method={method!r} was asked for; use "
                                  "method='auto' or give only records of that kind")
        if method == "era-dc" and info.kind == "general":
            raise ExcitationError(f"{e.source}: {info.describe(e)}; ERA/DC needs step or impulse tests (one input "
                                  "moving once per record); use method='okid' or 'auto' for general records")
    okid_est = None
    if general:
        stage("OKID (Markov parameters of the records)")
        okid_est = okid(exps, infos)
        est = okid_est.markov
        infos = [t for _, t in est.tests]  # operating points estimated by the regression
    else:
        stage("Markov parameters")
        est = markov_from_experiments(exps, infos)
    prov: dict[str, Any] = {"erakit_version": __version__, "markov": est.method,
                            "input_files": [e.source for e in exps]}
    prov.update(provenance or {})
    all_steps = not general and all(i.kind == "step" for i in infos)
    din = np.zeros(est.h.shape[2], dtype=np.int64)
    dout = np.zeros(est.h.shape[1], dtype=np.int64)
    est_raw = est
    if dead_times and all_steps:
        stage("dead times")
        found = estimate_dead_times(est, exps)
        din, dout = found.input_delay, found.output_delay
        if din.any() or dout.any():
            # remove the dead times so ERA spends no states on them; the model carries them
            h = remove_dead_times(est.h, din, dout)
            est = replace(est, h=h, noise_std=markov_noise_std(h))
    if general:
        # OKID's Markov parameters carry no sample noise to measure a floor on: size the Hankel
        # matrix by the response's extent and let the records choose the order (BIC)
        if rows is None or cols is None:
            r_def = _extent(est.h) // 2
            rows, cols = rows or r_def, cols or r_def
        y_scale = max(float(np.max(np.std(np.vstack([e.y for e in exps]), axis=0))), 1e-300)
        exact = float(okid_est.residual_std.max()) < 1e-8 * y_scale
        # noise-free records: OKID is exact and the singular values show the order (a cliff);
        # otherwise the scan of refined models starts low and climbs while BIC falls
        first = era(est, order=order if (exact or order != "auto") else 1, rows=rows, cols=cols, svd=svd,
                    max_order=max_order, provenance=prov)
        if order == "auto" and not exact:
            first = replace(first, order=replace(first.order, rule="bic", reason=(
                f"OKID (observer order {okid_est.observer_order}) Markov parameters realized by ERA")))
    deficit = first_deficit = None
    if not general:
        first = None
        if refine and rows is None and cols is None and all_steps and noise_domain(est.h) == "raw":
            # noise on the measured outputs: differencing amplifies it, so ERA starts from the step
            # deficit; the differenced record's ERA is only asked whether the data are noise-free
            deficit = remove_dead_times(step_deficit(est_raw, exps), din, dout)
            first_deficit = era_step_deficit(est, deficit, order=order, svd=svd, max_order=max_order,
                                             provenance=prov)
            if "noise-free" in first_deficit.order.reason:
                first = era(est, order=order, rows=rows, cols=cols, svd=svd, max_order=max_order, provenance=prov)
                if "noise-free" in first.order.reason:
                    deficit = first_deficit = None
        if deficit is None:
            first = era(est, order=order, rows=rows, cols=cols, svd=svd, max_order=max_order,
                        provenance=prov) if first is None else first
    noise_free = deficit is None and "noise-free" in first.order.reason

    def realize(n: int | str, delays: tuple[NDArray[np.int64], NDArray[np.int64]] = (din, dout)) -> EraResult:
        if deficit is not None:
            r = first_deficit if n == order else era_step_deficit(est, deficit, order=n, svd=svd,
                                                                 max_order=max_order, provenance=prov)
        elif n == order or n == first.order.order:
            r = first
        else:
            r = era(est, order=n, rows=first.rows, cols=first.cols, svd=svd, provenance=prov)
        if method == "era-dc":
            r = replace(r, model=era_dc(est, r.order.order, r.rows, r.cols, provenance=r.model.provenance))
        return replace(r, model=r.model.replace(input_delay_s=delays[0] * est.dt,
                                                output_delay_s=delays[1] * est.dt))

    res = realize(order)
    model = res.model
    warnings_extra: list[str] = []
    refinement = None
    if refine and not noise_free:
        domain = "raw" if general else _fit_domain(est.h, infos)
        res, refinement, note = _refine_and_select(res, realize, exps, infos, auto=order == "auto", markov=est.h,
                                                   domain=domain, span=12 if general else 3,
                                                   patience=2 if general else 1)
        if note:
            warnings_extra.append(note)
        if refinement is not None:
            markov, weights = est.h, refinement.noise_std
            if dead_times and all_steps:
                stage("dead times by likelihood", "evaluations")
                searched = _search_delays(refinement, exps, infos, est_raw.h)
                # settled on other dead times: the weights are estimated again there
                markov, weights = est_raw.h, None if searched is not refinement else weights
                refinement = searched
            n_ch = model.n_outputs * model.n_inputs
            if structure == "channels" or (structure == "auto" and order == "auto" and 1 < n_ch <= MAX_CHANNELS):
                if weights is None:  # the dead-time search's screening fit: converged, to compare BICs fairly
                    refinement = _refine_model(refinement.model, exps, infos, markov=markov,
                                               domain=refinement.domain, covariance=False)
                    weights = refinement.noise_std
                stage("per-channel models (transfer-function matrix)", "evaluations")
                found_ch = _compete_channels(refinement, exps, infos, markov=markov, raw_markov=est_raw.h,
                                             domain=domain, forced=structure == "channels",
                                             recheck_delays=dead_times and all_steps, max_order=max_order)
                if found_ch is not None:
                    ch_ref, ch_orders, markov, how = found_ch
                    reason = (f"{res.order.reason}; poles of their own per channel (orders {ch_orders.tolist()}, "
                              f"outputs by rows) {how}")
                    res = replace(res, order=replace(res.order, order=ch_ref.model.n_states, rule="bic",
                                                     reason=reason))
                    refinement = replace(ch_ref, model=ch_ref.model.replace(provenance={
                        **ch_ref.model.provenance, "order_rule": "bic", "order_reason": reason}))
                    weights = ch_ref.noise_std
            # the searches compare fits without their covariances: the chosen one is fitted once more
            # with it (a warm start, a few evaluations)
            refinement = _refine_model(refinement.model, exps, infos, markov=markov, domain=refinement.domain,
                                       scale=weights)
            model = refinement.model.replace(uncertainty=refinement.uncertainty())
            refinement = replace(refinement, model=model)
    stage("fits and residual tests")
    fits = np.array([simulation_fit(model, e, u0=i.u0, y0=i.y0) for e, i in zip(exps, infos)])
    resid = residual_tests(model, exps, [(i.u0, i.y0) for i in infos],
                           domain=refinement.domain if refinement is not None else "raw")
    held = []
    for e in validate:
        if e.inputs != model.inputs or e.outputs != model.outputs or abs(e.dt - model.dt) > 1e-6 * model.dt:
            raise DataError(f"validation record {e.source} must have the signals {list(model.inputs)} -> "
                            f"{list(model.outputs)} and dt={model.dt:g} s of the identification records")
        vi = analyze_experiment(e)
        held.append((e, vi, simulation_fit(model, e, u0=vi.u0, y0=vi.y0)))
    warnings = tuple(_warnings(model, res, est_raw, exps, infos, resid, fits) + warnings_extra)
    gain = None
    if okid_est is not None and model.n_states:
        gain = _observer_gain(model, okid_est)
    return Identification(model, res, est, tuple(exps), tuple(infos), fits, est.method, warnings, refinement,
                          resid, tuple(held), gain)


def _extent(h: NDArray[np.float64], energy: float = 0.999) -> int:
    """Samples until ``energy`` of every channel's response energy has arrived, times two."""
    e = np.cumsum((h[1:] ** 2).reshape(h.shape[0] - 1, -1), axis=0)
    ends = [int(np.argmax(e[:, c] >= energy * e[-1, c])) + 1 for c in range(e.shape[1]) if e[-1, c] > 0]
    return int(min(h.shape[0] - 1, max(2 * max(ends, default=10), 40)))


def _observer_gain(model: StateSpaceModel, ok: OkidEstimate) -> NDArray[np.float64]:
    """G with ``h_o[k] = C A^(k-1) G`` (least squares over the observer Markov parameters)."""
    ell = max(ok.observer_order, model.n_states)
    rows = [model.C]
    for _ in range(ell - 1):
        rows.append(rows[-1] @ model.A)
    O = np.vstack(rows)
    Ho = ok.observer_markov[1: ell + 1].reshape(-1, model.n_outputs)
    return np.linalg.lstsq(O, Ho, rcond=None)[0]


def _refine_and_select(res: EraResult, realize, exps, infos, *, auto: bool, markov: NDArray[np.float64],
                       domain: str, span: int = 3, patience: int = 1):
    """Refine the ERA model; with an automatic order also try the next orders and keep the best BIC.

    Near the noise floor the singular values cannot tell a weak mode from noise;
    the likelihood can. BIC = sum_outputs N log(SSE/N) + k log(N_total), with
    k = n (p + q) + free D entries + p per experiment (identifiable parameters).
    Orders are tried upwards from the starting order (at most ``span`` more) until BIC
    has risen ``patience`` times in a row. Above the starting order two starts compete
    (ERA's realization and the best lower-order model grown by a mode): each gets
    ``RACE`` evaluations, and only the better is refined to convergence.
    """
    n0 = res.order.order
    p, q = res.model.n_outputs, res.model.n_inputs
    cap = min(res.rows * p, res.cols * q, n0 + span)
    candidates = list(range(n0, cap + 1)) if auto else [n0]
    best = None
    notes = []
    tried = []
    rises = 0
    for n in candidates:
        tried.append(n)
        r_n = res if n == n0 else realize(n)
        # after the realization, whose ERA reports its own stage (Hankel products)
        stage(f"maximum-likelihood refinement, order {n}", "evaluations")
        starts = [r_n.model]
        if best is not None and best[1] == n - 1:
            # also grow the best lower-order model by one mode: ERA's next state may sit on noise
            starts.append(extend(best[3], exps, infos).model
                          .replace(provenance=r_n.model.provenance))
        ref = None
        for start in starts:
            try:
                # two starts race on a budget; only the better one is refined to the end
                trial = _refine_model(start, exps, infos, markov=markov, domain=domain, covariance=False,
                                      max_nfev=RACE if len(starts) > 1 else 100)
            except ErakitError as exc:
                notes.append(f"order {n}: {exc}")
                continue
            if ref is None or np.sum(np.log(trial.noise_std)) < np.sum(np.log(ref.noise_std)):
                ref = trial
        if ref is None:
            continue
        if not ref.converged:
            try:
                ref = _refine_model(ref.model, exps, infos, markov=markov, domain=domain, covariance=False)
            except ErakitError as exc:
                notes.append(f"order {n}: {exc}")
                continue
        if ref.cost > ref.initial_cost:
            continue
        bic = _bic(ref)
        if best is not None and bic >= best[0]:
            rises += 1
            if rises >= patience:
                break  # BIC rose: higher orders only fit noise
            continue
        rises = 0
        best = (bic, n, r_n, ref)
    if best is None:
        return res, None, ("maximum-likelihood refinement did not improve on ERA; the ERA model is used"
                           + (f" ({'; '.join(notes)})" if notes else ""))
    bic, n, r_n, ref = best
    if auto and n != n0:
        reason = (f"{res.order.reason}; refined models of orders {', '.join(map(str, tried))} compared by "
                  f"BIC (maximum likelihood): order {n} is best")
        r_n = replace(r_n, order=replace(r_n.order, rule="bic", reason=reason, noise_floor=res.order.noise_floor))
        ref = replace(ref, model=ref.model.replace(provenance={**ref.model.provenance, "order_rule": "bic",
                                                               "order_reason": reason}))
    return r_n, ref, None


#: Evaluations each of two competing starting models gets before the better is refined on.
RACE = 10


def _fit_domain(markov: NDArray[np.float64], infos: Sequence[TestInfo]) -> str:
    """Which records to fit so that the fitted errors are white.

    The Markov parameters of a step test are the differenced record, those of an
    impulse test the record itself. If their noise is white (noise on the
    Markov parameters, the paper's setting), step records are fitted differenced;
    if it looks differenced (noise on the measured outputs), or for impulse and
    general records, the records are fitted as measured.
    """
    if all(i.kind == "step" for i in infos) and noise_domain(markov) == "differenced":
        return "differenced"
    return "raw"


def _search_delays(ref: Refinement, exps, infos, markov) -> Refinement:
    """Settle every dead time by likelihood, walking one sample at a time from the estimate.

    The step-response estimates are within a sample or two on noisy data and can
    be fooled by noise; the refined model, warm-started, tells which neighbour fits
    the records better. The parameter count does not change, so costs compare
    directly: reaching zero (no dead time) needs only not to fit worse by the 1 %
    likelihood-ratio margin, leaving it must beat that margin. No jump straight to
    zero from a longer dead time: the model without it has had the delay absorbed by
    a fast mode, and such a jump on measured data is wrong more often than right.

    Returns ``ref`` itself if no dead time moved, else the last accepted candidate fit
    (a screening fit: the caller refits it to convergence, with new weights).
    """
    model = ref.model
    # every trial is weighed with the incumbent's residual std, at which the incumbent's own
    # cost is exactly its number of residuals: costs then compare directly
    scale = ref.noise_std
    best, best_cost = ref, float(ref.n_residuals)

    def delays(m: StateSpaceModel) -> list[NDArray[np.int64]]:
        return [m.output_delay.copy(), m.input_delay.copy()]

    def attempt(d: list[NDArray[np.int64]], margin: float) -> bool:
        nonlocal best, best_cost
        if min(d[0].min(initial=0), d[1].min(initial=0)) < 0:
            return False
        trial_model = best.model.replace(output_delay_s=d[0] * model.dt, input_delay_s=d[1] * model.dt)
        try:
            # warm-started next to the optimum, a better dead time shows within a few Gauss-Newton
            # steps; the settled one is refined to convergence at the end
            trial = _refine_model(trial_model, exps, infos, markov=markov, domain=ref.domain, scale=scale,
                                  max_nfev=8, covariance=False)
        except ErakitError:
            return False
        if trial.cost < best_cost - margin:
            best, best_cost = trial, trial.cost
            return True
        return False

    # a likelihood-ratio test at 1 % (chi-square, 1 degree of freedom: 6.63 in these normalised
    # costs): a dead time must fit significantly better than none. A move between non-zero dead
    # times compares models of the same size: the better likelihood wins by a ratio of at least
    # e (2 in these costs), which keeps the walk off noise without holding on to the first guess
    lr, move = 6.63, 2.0
    for side, count in ((0, model.n_outputs), (1, model.n_inputs)):
        for i in range(count):
            for step in (-1, 1):
                while True:
                    d = delays(best.model)
                    d[side][i] += step
                    new = d[side][i]
                    if not attempt(d, -lr if new == 0 else (lr if new - step == 0 else move)):
                        break
    return best


def _compete_channels(shared: Refinement, exps, infos, *, markov, raw_markov, domain: str, forced: bool,
                      recheck_delays: bool, max_order: int | None):
    """The per-channel model if it beats the shared one by BIC (or is ``forced``), else None.

    Returns (refinement, orders, the Markov parameters its dead times go with, why). Where the
    per-channel model needs a pole faster than two samples in a channel with a dead time, the
    dead time (settled on the shared model, which can absorb it) took the start of that
    channel's response: the model is grown again without those dead times, and the better BIC
    stays.
    """
    p, q = shared.model.n_outputs, shared.model.n_inputs
    cap = max_order or max(3 * p * q, shared.model.n_states + p * q)
    found = _select_channels(shared, exps, infos, markov=markov, domain=domain, max_states=cap)
    absorbed = _delay_absorbed(found[0]) if found is not None and recheck_delays else []
    if absorbed:
        din, dout = found[0].model.input_delay.copy(), found[0].model.output_delay.copy()
        for a, j in absorbed:
            if dout[a] > 0:
                dout[a] = 0
            else:
                din[j] = 0
        dt = shared.model.dt
        try:
            again_shared = _refine_model(shared.model.replace(input_delay_s=din * dt, output_delay_s=dout * dt),
                                         exps, infos, markov=raw_markov, domain=shared.domain, covariance=False)
            again = _select_channels(again_shared, exps, infos, markov=raw_markov, domain=domain, max_states=cap)
        except ErakitError:
            again = None
        if again is not None and again[1] < found[1]:
            found, markov = again, raw_markov
    if found is None or not (forced or found[1] < _bic(shared)):
        return None
    ref, bic, orders = found
    how = "asked for" if forced else (f"fit better by BIC ({bic:.1f} against {_bic(shared):.1f} with "
                                      f"{shared.model.n_states} shared modes)")
    return ref, orders, markov, how


def _delay_absorbed(ref: Refinement) -> list[tuple[int, int]]:
    """The channels (output, input) with a dead time in which a single-channel real mode is
    faster than two samples."""
    lay, m = ref._layout, ref.model
    delay = m.input_delay[None, :] + m.output_delay[:, None]
    found = []
    for kind, o, outs, ins in zip(lay.kinds, lay.offsets, lay.outs, lay.ins):
        # tau = dt / exp(r) < 2 dt
        if kind == "real" and outs.sum() == 1 and ins.sum() == 1 and ref._theta[o] > math.log(0.5):
            a, j = int(np.argmax(outs)), int(np.argmax(ins))
            if delay[a, j] > 0:
                found.append((a, j))
    return found


def _bic_per_output(ref: Refinement) -> NDArray[np.float64]:
    """Each output's share of BIC = sum_outputs N log(SSE/N) + k log(N_total), with k the
    identifiable parameters (for shared modes n (p + q) + free D entries + p per experiment)."""
    lay = ref._layout
    per_out = ref.n_residuals / lay.p
    return per_out * _log_var(ref.residual_rms) + lay.free_per_output() * np.log(ref.n_residuals)


def _log_var(rms: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.log(np.maximum(np.asarray(rms, dtype=float) ** 2, 1e-300))


def _bic(ref: Refinement) -> float:
    return float(np.sum(_bic_per_output(ref)))


def _select_channels(shared: Refinement, exps, infos, *, markov, domain: str, max_states: int):
    """The best transfer-function-matrix model (poles of its own per channel), grown by BIC.

    Starts from one pole per channel (each channel of the refined shared-mode model reduced
    on its own). Each round offers every channel one more real pole
    (:func:`~erakit.refine.extend_channels`, which places it with the other poles held: an
    upper bound of the refined cost), takes for each output the channel whose offer lowers
    that output's BIC most, and refines the grown model; an output whose refined BIC did
    not fall keeps its former channels. The outputs share no parameters, so their choices are
    independent. Last, a channel whose single pole the data do not need is dropped.
    Returns the refinement (no covariance), its BIC and the orders, or None.
    """
    p, q = shared.model.n_outputs, shared.model.n_inputs
    log_n = np.log(shared.n_residuals)
    per_out = shared.n_residuals / p
    # every fit is weighed as the shared model's fit was (the outputs decouple, so the weights
    # do not move the optimum; they keep the solver's tolerances comparable)
    scale = shared.noise_std

    def fit(start, max_nfev=100):
        try:
            return _refine_model(start, exps, infos, markov=markov, domain=domain, scale=scale,
                                 covariance=False, max_nfev=max_nfev)
        except ErakitError:
            return None

    orders = np.ones((p, q), dtype=np.int64)
    best = fit(channel_model(shared.model, orders))
    if best is None:
        return None
    crit = _bic_per_output(best)
    while orders.sum() < max_states:
        offers: list[tuple[float, int, StateSpaceModel] | None] = [None] * p
        k_now = best._layout.free_per_output()
        for (a, j), grown in extend_channels(best, exps, infos).items():
            gain = crit[a] - (per_out * _log_var(grown.residual_rms[a]) + (k_now[a] + 2) * log_n)
            if gain > 0 and (offers[a] is None or gain > offers[a][0]):
                offers[a] = (gain, j, grown.model)
        if not any(offers):
            break
        new_orders = orders.copy()
        for a, o in enumerate(offers):
            if o is not None:
                new_orders[a, o[1]] += 1
        trial = fit(channel_model([o[2] if o else best.model for o in offers], new_orders))
        if trial is None:
            break
        offered = np.array([o is not None for o in offers])
        better = offered & (_bic_per_output(trial) < crit)
        if not better.any():
            break
        # outputs whose BIC did not fall keep their channels (and fit) from the incumbent; those
        # not offered anything were refitted from where they were
        orders = np.where(better[:, None], new_orders, orders)
        if np.array_equal(better, offered):
            best = trial
        else:
            # every output of the merged model is at its own optimum already: a short fit to settle it
            best = fit(channel_model([trial.model if b else best.model for b in better], orders), max_nfev=3)
            if best is None:
                return None
        crit = _bic_per_output(best)
    # a channel the data show no coupling in is better without its pole; on measured records, one
    # whose single pole moves its output by many noise levels within the record (a first-order
    # step response is largest at its end) cannot be, and is not tried
    swing = np.zeros((p, q))
    if best.domain == "raw":
        step = np.max([np.max(np.abs(e.u - i.u0), axis=0) for e, i in zip(exps, infos)], axis=0)
        n_max = max(e.n_samples for e in exps)
        swing = np.abs(best.model.step_response(n_max)[-1]) * step[None, :]
    for a, j in np.argwhere(orders == 1):
        fewer = orders.copy()
        fewer[a, j] = 0
        if not fewer[a].any() or swing[a, j] > 10 * best.residual_rms[a]:
            continue
        trial = fit(channel_model(best.model, fewer), max_nfev=5)
        if trial is not None and _bic_per_output(trial)[a] < crit[a]:
            best, crit, orders = trial, _bic_per_output(trial), fewer
    # its own residual std as the weights from here on (the dead-time search and the final fit
    # weigh by them), not the shared model's
    return replace(best, noise_std=best.residual_rms), float(crit.sum()), orders


def _warnings(model: StateSpaceModel, res: EraResult, est: MarkovEstimate, exps: list[Experiment],
              infos: list[TestInfo], resid: ResidualTests, fits: NDArray[np.float64]) -> list[str]:
    """Plain sentences on what in the data or the model deserves attention, each with what to do.

    ``fits`` are the model's fits (%) on the records, per record and output.
    """
    out = []
    if not model.is_stable():
        out.append("the identified model is unstable; check the data for drift or choose a lower order")
    if not model.is_minimum_phase():
        out.append("the model has invariant zeros outside the unit circle (non-minimum phase): this limits the "
                   "control bandwidth; if the plant is not known to be so, suspect the order or the dead times")
    dt = model.dt
    modes = model.modes()
    taus = [m.time_constant_s for m in modes if m.kind == "real" and m.stable]
    record_s = est.n_samples * dt
    if taus and max(taus) * 5 > record_s:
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
    for e, i in zip(exps, infos):
        if i.start < 10:
            out.append(f"{e.source}: only {i.start} rest sample(s) before the test; the operating point is "
                       "uncertain (record at least a few time constants of rest)")
        y = e.y
        noise = 1.4826 * np.median(np.abs(np.diff(y, axis=0) - np.median(np.diff(y, axis=0), axis=0)), axis=0) / np.sqrt(2)
        for k, name in enumerate(e.outputs):
            col = y[:, k]
            at_edge = max(np.sum(col == col.max()), np.sum(col == col.min()))
            if at_edge >= max(5, 0.05 * col.size) and np.ptp(col) > 0:
                out.append(f"{e.source}: {name} sits at its extreme value for {at_edge} samples: saturation or "
                           "clipping; keep the test inside the sensor's and the plant's range")
        if i.kind == "step":
            j = i.moving_inputs[0]
            resp = y[i.start:] - i.y0
            tail = max(5, resp.shape[0] // 10)
            steady = resp[-tail:].mean(axis=0)
            for k, name in enumerate(e.outputs):
                if noise[k] > 0 and abs(steady[k]) < 10 * noise[k] and abs(model.dc_gain()[k, j]) > 0:
                    out.append(f"{e.source}: the step on {e.inputs[j]} moves {name} by {steady[k]:.3g}, only "
                               f"{abs(steady[k]) / noise[k]:.1f} x its noise; use a larger step if the plant allows")
                seg = resp[-tail:, k]
                t = np.arange(tail) - (tail - 1) / 2
                drift = abs(t @ seg / (t @ t)) * tail
                if drift > max(0.02 * abs(steady[k]), 4 * noise[k] / np.sqrt(tail / 12)):
                    out.append(f"{e.source}: {name} still moves by {drift:.3g} over the last {tail} samples: the "
                               "record ends before steady state; record longer")
        if i.start >= 20:
            rest = y[: i.start]
            t = np.arange(i.start) - (i.start - 1) / 2
            slope = (t @ (rest - rest.mean(axis=0))) / (t @ t)
            drift = np.abs(slope) * i.start
            for k, name in enumerate(e.outputs):
                if drift[k] > max(6 * noise[k] / np.sqrt(i.start / 12), 1e-12):
                    out.append(f"{e.source}: {name} drifts by {drift[k]:.3g} during the rest period: the plant was "
                               "not at rest; wait longer before the step or detrend the record")
    exact = bool(np.all(fits > 99.9999))
    for k, name in enumerate(model.outputs):
        if not resid.white[k] and not exact:  # rounding-level residuals of exact data are not noise
            out.append(f"the residuals of {name} are not white (Ljung-Box p = {resid.whiteness_p[k]:.2g}): "
                       "unmodelled dynamics or coloured noise; try a higher order or check the sensor")
    return out
