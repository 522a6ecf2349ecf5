"""Model selection: the searches over orders, dead times and model structures.

ERA gives a first model; the likelihood decides what the singular values cannot. Each
search here is a named function over a fit problem (:class:`erakit.refine.FitProblem`:
the records, the fitted domain and the weights, with ``fit``, ``weighted``, ``extend``,
``extend_channels`` and ``response_swing``), so it can be tested on a stub problem:

- :func:`scan_orders`: refined models of the orders at and above ERA's, compared by BIC;
- :func:`walk_dead_times`: every dead time settled by likelihood, one sample at a time, and
  :func:`dead_times_located`, whether the likelihood locates them to the sample (else a slow start
  may be reading as one: the caller scans the orders without them);
- :func:`grow_channels`: a transfer-function-matrix model (poles of its own per channel)
  grown by BIC, and :func:`compete_channels`, which lets it compete with the shared modes;
- :func:`fit_noise_model`: the innovations form (a noise model, fitted by prediction error)
  against the output-error choice: the gain alone for an open-loop plant, the plant with it
  (and an order scan by prediction error) where the loop was closed.

Every search returns a :class:`Selected` record: the fit it chose, its BIC, what it
tried, why, and why candidates failed. The budgets, margins and spans are the fields of
one :class:`SearchPolicy`.

BIC = sum over outputs of N log(SSE / N) + k log(N_total), with k the identifiable
parameters (:func:`erakit.refine.bic_per_output`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ._progress import stage
from ._validation import check_positive
from .era import EraResult
from .exceptions import ErakitError
from .models import StateSpaceModel, coupled_groups
from .reduction import channel_model
from .refine import FitProblem, Growth, Refinement

__all__ = ["SearchPolicy", "Selected", "absorbed_dead_times", "compete_channels", "dead_times_located",
           "fit_noise_model", "fold_fast_mode", "grow_channels", "scan_orders", "walk_dead_times"]


@dataclass(frozen=True)
class SearchPolicy:
    """The budgets, margins and spans of the model-selection searches.

    Attributes
    ----------
    race_budget : int
        Evaluations each of two competing starts of one order gets (ERA's realization and
        the best lower order grown by a mode) before only the better is refined on: the
        better basin shows within a few Gauss-Newton steps, and refining both costs double.
    fit_budget : int
        Evaluations of a competing fit refined to convergence (it stops earlier on its
        tolerance; the budget only bounds a fit that crawls).
    scan_span, scan_patience : int
        From the noise-floor order (step and impulse tests), orders up to ``scan_span``
        above it are tried, until BIC has risen ``scan_patience`` times in a row: the floor
        is measured, so only the weak modes just below it are in doubt.
    climb_span, climb_patience : int
        From order 1 (general records: OKID's Markov parameters carry no sample noise to
        measure a floor on), the scan climbs further and tolerates one rise more, since BIC
        can plateau while a pair's second state is found.
    delay_budget : int
        Evaluations of a dead-time candidate, warm-started next to the optimum: a better
        dead time shows within a few Gauss-Newton steps.
    delay_lr_margin : float
        Cost margin to leave or reach a zero dead time: a likelihood-ratio test at 1 %
        (chi-square, 1 degree of freedom, 6.63 in the normalised costs).
    delay_move_margin : float
        Cost margin to move between non-zero dead times (models of one size): a likelihood
        ratio of at least e (2 in these costs), which keeps the walk off noise without
        holding on to the first estimate.
    merge_budget : int
        Evaluations that settle a channel model merged from outputs that are each at their
        optimum already (the outputs share no parameters).
    drop_budget : int
        Evaluations of a channel model with one channel's single pole removed.
    drop_swing : float
        A channel whose single pole moves its output by more than this many residual
        levels within the records is coupled for certain, and its removal is not tried.
    fast_pole_samples : float
        A single-channel pole faster than this many samples beside a dead time means the
        dead time took the start of that channel's response (:func:`compete_channels`).
    max_channels : int
        With ``structure="auto"``, per-channel models compete only up to this many channels
        (outputs x inputs): beyond, a transfer-function matrix is not a model anyone designs
        on, and it costs a pole per channel.
    slowest_mode : float
        On general records, a candidate with a real mode slower than this many times the longest
        record is no candidate (:meth:`~erakit.refine.FitProblem.unresolved`): such a mode fits a
        drift or an offset, not dynamics the record shows (a mode a few record lengths slow still
        integrates the inputs visibly, and a nonlinear plant's slow drift may be worth one: the real
        records here validate better with them). The fits themselves stop at ``SLOWEST_BOUND`` times
        this (:class:`~erakit.refine.FitProblem`), so a final polish cannot run a mode to z = 1. Where
        a drift is estimated the limit is one record length: the two cancel within the record and the
        model is wild outside it.
    reach_factor : float
        The channel search stops once it trails the shared model by more than this many times
        the BIC its shrinking gains per round still promise (:func:`grow_channels`): a search
        that cannot win only costs time.
    poles_per_channel : int
        The channel search's default state budget: this many poles per channel, or the
        shared model's states plus one per channel where that is more (thermal and process
        channels rarely need more than second order plus a lead).
    """

    race_budget: int = 10
    fit_budget: int = 100
    scan_span: int = 3
    scan_patience: int = 1
    climb_span: int = 12
    climb_patience: int = 2
    delay_budget: int = 8
    delay_lr_margin: float = 6.63
    delay_move_margin: float = 2.0
    merge_budget: int = 3
    drop_budget: int = 5
    drop_swing: float = 10.0
    fast_pole_samples: float = 2.0
    max_channels: int = 16
    poles_per_channel: int = 3
    reach_factor: float = 4.0
    slowest_mode: float = 10.0

    def __post_init__(self) -> None:
        # the fits' bound is a logarithm of it: a record length multiple must be a positive number
        check_positive(self.slowest_mode, "SearchPolicy slowest_mode")


@dataclass(frozen=True, eq=False)
class Selected:
    """What a search chose, and why.

    Attributes
    ----------
    refinement : Refinement or None
        The chosen fit (None: no candidate could be fitted, see ``failures``).
    bic : float
        Its BIC (``inf`` without a fit).
    tried : tuple
        The candidates tried: orders (:func:`scan_orders`), dead times as
        ``(output delays, input delays)`` in samples (:func:`walk_dead_times`), channel
        orders (:func:`grow_channels`).
    reason : str
        A sentence for the summary.
    failures : tuple of str
        Why candidates could not be fitted.
    realization : EraResult or None
        :func:`scan_orders`: ERA's realization at the chosen order, its order choice updated.
    channel_orders : ndarray of int, shape (p, q), or None
        :func:`grow_channels`: poles per channel (outputs by rows).
    changed : bool
        The search moved away from the model it started from.
    neighbours : dict
        :func:`walk_dead_times`: the costs of the trials it ran from the chosen fit, by dead times
        ``(output delays, input delays)`` in samples (what :func:`dead_times_located` asks again).
    """

    refinement: Refinement | None
    bic: float
    tried: tuple[Any, ...]
    reason: str
    failures: tuple[str, ...] = ()
    realization: EraResult | None = None
    channel_orders: NDArray[np.int64] | None = None
    changed: bool = True
    neighbours: dict[tuple[tuple[int, ...], tuple[int, ...]], float] = field(default_factory=dict)


def _try_fit(problem: FitProblem, start: StateSpaceModel, failures: list[str], what: str,
             **kw: Any) -> Refinement | None:
    """``problem.fit(start)``, or None with the reason kept in ``failures``."""
    try:
        return problem.fit(start, **kw)
    except ErakitError as exc:
        failures.append(f"{what}: {exc}")
        return None


def scan_orders(problem: FitProblem, start: EraResult, realize: Callable[[int], EraResult], *, auto: bool,
                climb: bool = False, pairs: bool = True, beat: float | None = None,
                policy: SearchPolicy = SearchPolicy()) -> Selected:
    """Refine ERA's model; with an automatic order also the next orders, keeping the best BIC.

    Near the noise floor the singular values cannot tell a weak mode from noise; the
    likelihood can. Orders are tried upwards from ``start``'s (within the Hankel rank, at
    most ``scan_span`` more, or ``climb_span`` with ``climb``) until BIC has risen
    ``scan_patience`` (``climb_patience``) times in a row. Above the starting order two starts
    compete, ERA's realization (``realize(n)``) and a grown lower order: the best lower order
    with one more real mode or the order below it with one more pair (placed at the residuals'
    spectral peaks: a mode too weak for ERA's noise floor), whichever bounds the BIC lower. Each
    gets ``race_budget`` evaluations, and only the better is refined to convergence; after a rise,
    only where its screening fit is already below the best BIC (else it counts as a rise: converging
    a fit that cannot win is the scan's dearest step). A rise does not end the scan where a pair on
    the best order promises a lower BIC (it needs two states). A fit that ends above its own start is
    not a candidate. Past the Hankel matrix's rank (``realize`` refuses: OKID's Markov parameters from l
    lags have rank l x outputs), the grown start is the only one, and the scan ends where there is none.
    With a given order (``auto=False``) whose realization has fewer states (ERA could not realize it), that
    realization is refined and grown a mode at a time to the order (:func:`_grown_to`).

    ``beat``: the BIC of a model the caller has already (another structure of the same records). Until an
    order falls below it, each order's fit is screened against it as after a rise (one that cannot win
    is not converged) but stays the scan's own candidate, so the scan goes where it would without
    ``beat``; only what cannot win against it is not refined to the end.

    ``pairs=False`` grows by real modes only. The caller grows pairs on free decays (impulse
    tests), whose residuals are the noise and the modes too weak for ERA; under steps and operating
    inputs the residuals' spectral peaks are as often a coloured disturbance's, and a pair placed
    on them buys likelihood that held-out data do not confirm (the shared real records validate
    worse with them: heating system 64.8 % against 93.2 %, distillation column 74.2 % against
    81.8 %).
    """
    n0 = start.order.order
    p, q = start.model.n_outputs, start.model.n_inputs
    if not auto and start.model.n_states < n0:
        return _grown_to(problem, start, policy)
    span, patience = (policy.climb_span, policy.climb_patience) if climb else (policy.scan_span, policy.scan_patience)
    candidates = list(range(n0, min(start.rows * p, start.cols * q, n0 + span) + 1)) if auto else [n0]
    best: tuple[float, int, EraResult, Refinement] | None = None
    fits: dict[int, Refinement] = {}
    pair_offers: dict[int, Growth | None] = {}

    def pair_on(order: int) -> Growth | None:
        """The fit of ``order`` grown by a pair (asked for by the rise test and the next order's start)."""
        if order not in pair_offers:
            pair_offers[order] = problem.extend_pair(fits[order])
        return pair_offers[order]

    failures: list[str] = []
    tried: list[int] = []
    rises = 0
    capped = False
    for n in candidates:
        if not capped:
            try:
                r_n = start if n == n0 else realize(n)
            except ErakitError as exc:
                # the Hankel matrix supports no more states (OKID's Markov parameters from l lags have rank
                # at most l x outputs, whatever the plant's order): higher orders grow from the best fit alone
                failures.append(f"order {n}: {exc}")
                capped = True
        grown = _grown_start(problem, best, pair_on if pairs and n - 2 in fits else None, n)
        if capped:
            if grown is None or best is None:
                break
            # ERA's realization of the best order stands for it (its indicators describe that one)
            r_n = replace(best[2], order=replace(best[2].order, order=n))
        tried.append(n)
        # after the realization, whose ERA reports its own stage (Hankel products)
        stage(f"maximum-likelihood refinement, order {n}", "evaluations")
        if grown is not None:
            grown = grown.replace(provenance=r_n.model.provenance)
        # after a rise, an order whose screening fit is still above the best BIC is not refined further; nor,
        # until an order has beaten it, one above the caller's ``beat`` (that one stays a candidate of the
        # scan's own: its next orders grow from it)
        own = best[0] if best is not None and rises else None
        bar = own
        if beat is not None and (best is None or best[0] >= beat):
            bar = beat if own is None else min(own, beat)
        starts = [grown] if capped else [r_n.model] + ([grown] if grown is not None else [])
        ref = _race(problem, starts, failures, f"order {n}", policy, bar)
        if ref is None:
            continue
        # a screening fit left above the best BIC counts as a rise, and is no candidate
        if ref.converged or own is None or ref.bic() < own:
            if ref.cost > ref.initial_cost:
                failures.append(f"order {n}: the refinement ended above its start")
                continue
            slow = problem.unresolved(ref)
            if slow:
                failures.append(f"order {n}: a mode of {max(slow):.3g} s, slower than the record, fits a drift")
                continue
            fits[n] = ref                     # a candidate: the order two above may grow it by a pair
        bic = ref.bic()
        if best is not None and bic >= best[0]:
            rises += 1
            if rises >= patience and not (pairs and _pair_promised(best, pair_on, n)):
                break  # BIC rose: higher orders only fit noise
            continue
        rises = 0
        best = (bic, n, r_n, ref)
    if best is None:
        return Selected(None, float("inf"), tuple(tried), "maximum-likelihood refinement did not improve on ERA; "
                        "the ERA model is used" + (f" ({'; '.join(failures)})" if failures else ""),
                        tuple(failures), start, changed=False)
    bic, n, r_n, ref = best
    reason = r_n.order.reason
    if auto and n != n0:
        reason = (f"{start.order.reason}; refined models of orders {', '.join(map(str, tried))} compared by "
                  f"BIC (maximum likelihood): order {n} is best")
        r_n = replace(r_n, order=replace(r_n.order, rule="bic", reason=reason, noise_floor=start.order.noise_floor))
        ref = replace(ref, model=ref.model.replace(provenance={**ref.model.provenance, "order_rule": "bic",
                                                               "order_reason": reason}))
    return Selected(ref, bic, tuple(tried), reason, tuple(failures), r_n)


def _grown_to(problem: FitProblem, start: EraResult, policy: SearchPolicy) -> Selected:
    """A given order above ERA's realization ``start`` (its order choice says which): the realization
    refined, then grown by a real mode at a time (:meth:`~erakit.refine.FitProblem.extend`), each
    refined, to that order."""
    failures: list[str] = []
    n0 = start.order.order
    fit = _try_fit(problem, start.model, failures, f"order {start.model.n_states}", budget=policy.fit_budget)
    while fit is not None and fit.model.n_states < n0:
        grown = problem.extend(fit).model.replace(provenance=start.model.provenance)
        fit = _try_fit(problem, grown, failures, f"order {grown.n_states}", budget=policy.fit_budget)
    if fit is None:
        return Selected(None, float("inf"), (n0,), f"order {n0} could not be fitted ({'; '.join(failures)})",
                        tuple(failures), start, changed=False)
    return Selected(fit, fit.bic(), (n0,), start.order.reason, tuple(failures), start)


def _grown_start(problem: FitProblem, best: tuple[float, int, EraResult, Refinement] | None,
                 pair_on: Callable[[int], Growth | None] | None, n: int) -> StateSpaceModel | None:
    """The grown start of order ``n``: the best lower order (``n - 1``) with one more real mode, or the
    fit of order ``n - 2`` with one more pair (``pair_on(n - 2)``, where given:
    :meth:`~erakit.refine.FitProblem.extend_pair`), whichever bounds the BIC lower; None where
    neither is there."""
    offers = []
    if best is not None and best[1] == n - 1:
        offers.append(problem.extend(best[3]))
    pair = pair_on(n - 2) if pair_on is not None else None
    if pair is not None:
        offers.append(pair)
    return min(offers, key=lambda g: float(np.sum(g.bic))).model if offers else None


def _pair_promised(best: tuple[float, int, EraResult, Refinement], pair_on: Callable[[int], Growth | None],
                   n: int) -> bool:
    """Whether the best order, one below ``n``, grown by a pair (``pair_on``) would lower BIC even
    counted with every channel's residue free (the bound
    :meth:`~erakit.refine.FitProblem.extend_pair` computes): then a rise at ``n`` (one real state
    more) does not end the scan, since the pair needs two."""
    if best[1] != n - 1:
        return False
    pair = pair_on(best[1])
    if pair is None:
        return False
    p, q = best[3].model.n_outputs, best[3].model.n_inputs
    free = max(0, 2 * p * q - 2 * p - 2 * q) * np.log(best[3].n_residuals)
    return float(np.sum(pair.bic)) + free < best[0]


def _race(problem: FitProblem, starts: list[StateSpaceModel], failures: list[str], what: str,
          policy: SearchPolicy, bar: float | None = None) -> Refinement | None:
    """The better of the starts' fits (by the product of the residual stds), refined to convergence;
    with ``bar`` (a BIC), even a single start is screened on the race budget first, and a screening
    fit still at or above ``bar`` is returned unconverged (it cannot be chosen, and converging it
    costs the most of any fit in the scan)."""
    ref = None
    for start in starts:
        # two starts race on a budget; only the better one is refined to the end
        trial = _try_fit(problem, start, failures, what,
                         budget=policy.race_budget if len(starts) > 1 or bar is not None else policy.fit_budget)
        if trial is not None and (ref is None or np.sum(np.log(trial.noise_std)) < np.sum(np.log(ref.noise_std))):
            ref = trial
    if ref is not None and not ref.converged and (bar is None or ref.bic() < bar):
        ref = _try_fit(problem, ref.model, failures, what, budget=policy.fit_budget)
    return ref


def walk_dead_times(problem: FitProblem, ref: Refinement, *, policy: SearchPolicy = SearchPolicy()) -> Selected:
    """Settle every dead time by likelihood, walking one sample at a time from ``ref``'s.

    The step-response estimates are within a sample or two on noisy data and can be
    fooled by noise; the refined model, warm-started, tells which neighbour fits the
    records better. The parameter count does not change, so costs compare directly:
    reaching zero (no dead time) needs only not to fit worse by ``delay_lr_margin``,
    leaving it must beat that margin, a move between non-zero dead times must beat
    ``delay_move_margin``. Behind a slow start a dead time shows over several samples, each a
    little: where one step gains less than its margin, the walk goes on in that direction while the
    cost falls (not to zero), and the best dead time of the way must beat the first step's margin.
    No jump straight to zero from a longer dead time: the model without it has had the delay
    absorbed by a fast mode, and such a jump on measured data is wrong more often than right.

    The refinement chosen is ``ref`` itself if no dead time moved (``changed`` False), else
    the last accepted candidate: a screening fit at ``ref``'s weights, which the caller
    refits to convergence with weights of its own.
    """
    model = ref.model
    # every trial is weighed with the incumbent's weights (its residual std, at which its own cost is its
    # number of residuals; a fit with fixed weights costs more) and has the incumbent's free D entries (a
    # longer dead time with a feedthrough is a shorter one in disguise): costs then compare directly
    weighted = problem.weighted(ref.weights).with_feedthrough(ref.free_feedthrough)
    best, best_cost = ref, ref.own_cost
    failures: list[str] = []
    tried: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
    reach = ref.n_residuals // (4 * model.n_outputs)     # a quarter of the samples: a dead time leaves a response

    runs: list[tuple[Refinement, tuple[tuple[int, ...], tuple[int, ...]], float]] = []

    def trial(d: list[NDArray[np.int64]], start: Refinement) -> Refinement | None:
        """``start`` refitted at the dead times ``d`` (None where one is negative or the fit fails)."""
        if min(d[0].min(initial=0), d[1].min(initial=0)) < 0:
            return None
        tried.append((tuple(d[0].tolist()), tuple(d[1].tolist())))
        t = _try_fit(weighted, start.model.replace(output_delay_s=d[0] * model.dt, input_delay_s=d[1] * model.dt),
                     failures, f"dead times {tried[-1]}", budget=policy.delay_budget)
        if t is not None:
            runs.append((start, tried[-1], t.cost))
        return t

    def onward(run: Refinement, side: int, i: int, step: int) -> Refinement:
        """From ``run``, on by ``step`` in dead time ``i`` of ``side`` while the cost falls, never to zero
        (nor beyond ``reach``): the best of the way."""
        while True:
            d = [run.model.output_delay.copy(), run.model.input_delay.copy()]
            d[side][i] += step
            if d[side][i] <= 0 or d[0].max(initial=0) + d[1].max(initial=0) > reach:
                return run
            t = trial(d, run)
            if t is None or t.cost >= run.cost:
                return run
            run = t

    lr, move = policy.delay_lr_margin, policy.delay_move_margin
    for side, count in ((0, model.n_outputs), (1, model.n_inputs)):
        for i in range(count):
            for step in (-1, 1):
                while True:
                    d = [best.model.output_delay.copy(), best.model.input_delay.copy()]
                    d[side][i] += step
                    new = d[side][i]
                    t = trial(d, best)
                    margin = -lr if new == 0 else (lr if new - step == 0 else move)
                    if t is not None and t.cost < best_cost - margin:
                        best, best_cost = t, t.cost
                        continue
                    if t is not None and new != 0 and t.cost < best_cost:
                        # behind a slow start a dead time shows over several samples, each a little (one
                        # alone below the margin): the best of the way on (never to zero: reaching it is the
                        # single step's), kept where it beats the first step's margin
                        run = onward(t, side, i, step)
                        if run.cost < best_cost - margin:
                            best, best_cost = run, run.cost
                            continue
                    break
    m = best.model
    reason = (f"dead times in samples: outputs {m.output_delay.tolist()}, inputs {m.input_delay.tolist()} "
              f"({len(tried)} neighbours tried by likelihood)")
    return Selected(best, best.bic(), tuple(tried), reason, tuple(failures), changed=best is not ref,
                    neighbours={d: cost for start, d, cost in runs if start is best})


def dead_times_located(problem: FitProblem, ref: Refinement, *, policy: SearchPolicy = SearchPolicy(),
                       known: dict[tuple[tuple[int, ...], tuple[int, ...]], float] | None = None) -> bool:
    """Whether the likelihood locates each of ``ref``'s dead times to the sample: with every one of them
    in turn a sample shorter, ``ref`` refitted warm (``delay_budget`` evaluations, at its weights, its
    poles free) costs more than ``delay_lr_margin`` more (a likelihood-ratio test at 1 %). False where
    ``ref`` has no dead time.

    A dead time the records show as a kink is located sharply; a slow start (several lags, a lightly
    damped pair) read as one is not: there a state trades for a sample of it and the cost barely moves
    (measured: shorter by a sample cost at most 2.4 more where a model without dead times then won by
    BIC, 9.5 to 490 more on 37 of 40 fleet units and the benchmark's 7 s / 3 s sensor delays, where it
    never did). The caller scans the orders without dead times only where this is False. ``known``: the
    costs of such trials already run from ``ref`` at its weights (:attr:`Selected.neighbours` of the walk
    that chose it), by dead times; they are not run again.
    """
    m = ref.model
    if not (m.output_delay.any() or m.input_delay.any()):
        return False
    weighted = problem.weighted(ref.weights).with_feedthrough(ref.free_feedthrough)
    for side, delays in ((0, m.output_delay), (1, m.input_delay)):
        for i in np.flatnonzero(delays):
            d = [m.output_delay.copy(), m.input_delay.copy()]
            d[side][i] -= 1
            key = (tuple(d[0].tolist()), tuple(d[1].tolist()))
            if known is not None and key in known:
                cost = known[key]
            else:
                trial = _try_fit(weighted, m.replace(output_delay_s=d[0] * m.dt, input_delay_s=d[1] * m.dt), [],
                                 "a dead time a sample shorter", budget=policy.delay_budget)
                if trial is None:
                    return False
                cost = trial.cost
            if cost < ref.own_cost + policy.delay_lr_margin:
                return False
    return True


def fold_fast_mode(problem: FitProblem, ref: Refinement, *, policy: SearchPolicy = SearchPolicy()) -> Selected:
    """The fastest real mode of ``ref`` as a sample of dead time: ``changed`` where that fits better by BIC.

    A mode that decays within the dead time of the channels it drives (or faster than
    ``fast_pole_samples`` samples) is often a dead time one sample short at work: a
    first-order plant behind 12 samples of dead time, started from an estimate of 11, needs a fast mode
    to begin its response a sample later, and the walk, at that order, finds no better dead time (the
    mode has taken the sample); behind a slow start, a dead time estimated too long leaves a fast mode
    of no use. The model without the mode, with the dead times of the outputs it drives one sample
    longer and as they are, is refitted and walked (:func:`walk_dead_times`); the lowest BIC stays.
    Returns ``ref`` (``changed`` False) where it has no such mode or that does not fit better.
    """
    m = ref.model
    z = np.diag(m.A)
    single = [int(g[0]) for g in coupled_groups(m.A) if g.size == 1]
    # faster than the samples a dead time of the channels it drives spans (at least fast_pole_samples): it
    # decays where the start of their response and the dead time trade
    span = m.output_delay[:, None] + m.input_delay[None, :]
    reach = [max(policy.fast_pole_samples, float(span[m.C[:, i] != 0][:, m.B[i] != 0].max(initial=0))) for i in single]
    fast = [i for i, r in zip(single, reach) if abs(z[i]) < np.exp(-1.0 / r)]
    if not fast or m.n_states < 2:
        return Selected(ref, ref.bic(), (), "no mode as fast as a sample of dead time", changed=False)
    i = min(fast, key=lambda k: abs(z[k]))
    keep = np.delete(np.arange(m.n_states), i)
    failures: list[str] = []
    fit = None
    # the mode as the sample the dead times lack, or as nothing (a dead time estimated too long, behind a
    # slow start, leaves a fast mode of no use): each refitted and walked
    for longer in (m.C[:, i] != 0, np.zeros(m.n_outputs, bool)):
        start = m.replace(A=m.A[np.ix_(keep, keep)], B=m.B[keep], C=m.C[:, keep],
                          output_delay_s=(m.output_delay + longer) * m.dt, mode_indicators=())
        trial = _try_fit(problem.weighted(ref.weights), start, failures, "the model without its fastest mode",
                         budget=policy.fit_budget)
        if trial is not None:
            walk = walk_dead_times(problem, trial, policy=policy)
            failures += walk.failures
            if fit is None or walk.refinement.bic() < fit.bic():
                fit = walk.refinement
    if fit is None or fit.bic() >= ref.bic():
        return Selected(ref, ref.bic(), (m.n_states - 1,), "the fastest mode is not a sample of dead time",
                        tuple(failures), changed=False)
    return Selected(fit, fit.bic(), (m.n_states - 1,),
                    f"a mode of {-m.dt / np.log(max(abs(z[i]), 1e-300)):.3g} s taken for a sample of dead time "
                    f"(BIC {fit.bic():.1f} against {ref.bic():.1f})", tuple(failures))


class _Offer(NamedTuple):
    """One more pole in channel (output a, ``input``) of a channel model, and the BIC it gains for output a."""
    gain: float
    input: int
    model: StateSpaceModel


def grow_channels(problem: FitProblem, shared: Refinement, *, max_states: int, bar: float | None = None,
                  policy: SearchPolicy = SearchPolicy()) -> Selected:
    """The best transfer-function-matrix model (poles of its own per channel), grown by BIC.

    Starts from one pole per channel (each channel of the refined shared-mode model reduced
    on its own, :func:`~erakit.refine.channel_model`). Each round offers every channel one
    more real pole (``problem.extend_channels``, which places it with the other poles held:
    an upper bound of the refined cost), takes for each output the channel whose offer
    lowers that output's BIC most, and refines the grown model; an output whose refined BIC
    did not fall keeps its former channels. The outputs share no parameters, so their
    choices are independent. Last, a channel whose single pole the data do not need is
    dropped. Every fit is weighed as the shared model's fit was (the outputs decouple, so
    the weights do not move the optimum; they keep the solver's tolerances comparable).

    ``bar`` (optional): the BIC the channel model must beat to be of use (the shared model's, in
    :func:`compete_channels`). Where it trails by more than it can still gain, the search stops
    and returns the model it has (which then loses): growth stops when the gap exceeds
    ``reach_factor`` times what its rounds' shrinking gains add up to as a geometric series, and
    the drops are not tried when the gap exceeds what every drop could gain (a drop removes a
    pole and a gain, and a nested model's cost at its optimum is never lower, so it gains at most
    their ``2 log N`` of BIC).
    """
    p, q = shared.model.n_outputs, shared.model.n_inputs
    weighted = problem.weighted(shared.weights)
    failures: list[str] = []
    orders = np.ones((p, q), dtype=np.int64)
    tried = [orders.tolist()]
    best = _try_fit(weighted, channel_model(shared.model, orders), failures, "one pole per channel",
                    budget=policy.fit_budget)
    if best is None:
        return Selected(None, float("inf"), tuple(tried), "no channel model could be fitted", tuple(failures),
                        changed=False)
    crit = best.bic_per_output()
    gains: list[float] = []
    while orders.sum() < max_states and not (bar is not None and _out_of_reach(float(crit.sum()) - bar, gains,
                                                                                policy.reach_factor)):
        offers: list[_Offer | None] = [None] * p
        for (a, j), g in weighted.extend_channels(best).items():
            gain = crit[a] - g.bic[a]
            if gain > 0 and (offers[a] is None or gain > offers[a].gain):
                offers[a] = _Offer(gain, j, g.model)
        if not any(offers):
            break
        new_orders = orders.copy()
        for a, o in enumerate(offers):
            if o is not None:
                new_orders[a, o.input] += 1
        tried.append(new_orders.tolist())
        trial = _try_fit(weighted, channel_model([o.model if o else best.model for o in offers], new_orders),
                         failures, f"orders {new_orders.tolist()}", budget=policy.fit_budget)
        if trial is None:
            break
        slow = problem.unresolved(trial)
        if slow:
            failures.append(f"orders {new_orders.tolist()}: a mode of {max(slow):.3g} s, slower than the record, "
                            "fits a drift")
            break
        offered = np.array([o is not None for o in offers])
        better = offered & (trial.bic_per_output() < crit)
        if not better.any():
            break
        # outputs whose BIC did not fall keep their channels (and fit) from the incumbent; those
        # not offered anything were refitted from where they were
        orders = np.where(better[:, None], new_orders, orders)
        if not np.array_equal(better, offered):
            # every output of the merged model is at its own optimum already: a short fit settles it
            trial = _try_fit(weighted, channel_model([trial.model if b else best.model for b in better], orders),
                             failures, f"orders {orders.tolist()}", budget=policy.merge_budget)
            if trial is None:
                return Selected(None, float("inf"), tuple(tried), "the channel model could not be fitted",
                                tuple(failures), changed=False)
        gains.append(float(crit.sum() - trial.bic_per_output().sum()))
        best = trial
        crit = best.bic_per_output()
    droppable = int(np.sum(orders == 1))
    if bar is None or float(crit.sum()) - bar <= droppable * 2 * np.log(best.n_residuals):
        best, crit, orders = _drop_uncoupled(problem, weighted, best, crit, orders, failures, policy)
    # its own residual std as the weights from here on (the dead-time search and the final fit
    # weigh by them), not the shared model's
    own = best.record_rms if best.weights.ndim == 2 else np.tile(best.residual_rms, (len(best.record_rms), 1))
    return Selected(replace(best, noise_std=best.residual_rms, record_noise_std=own), float(crit.sum()), tuple(tried),
                    f"orders {orders.tolist()}", tuple(failures), channel_orders=orders)


def _out_of_reach(gap: float, gains: list[float], factor: float) -> bool:
    """Whether a search ``gap`` BIC behind its bar cannot close it: its gains per round are
    shrinking (each pole explains less than the one before), and ``factor`` times the geometric
    series they trace from the last gain on falls short of the gap."""
    if gap <= 0 or len(gains) < 2 or not 0 < gains[-1] < gains[-2]:
        return False
    ratio = gains[-1] / gains[-2]
    return gap > factor * gains[-1] * ratio / (1 - ratio)


def _drop_uncoupled(problem: FitProblem, weighted: FitProblem, best: Refinement, crit: NDArray[np.float64],
                    orders: NDArray[np.int64], failures: list[str], policy: SearchPolicy):
    """A channel the data show no coupling in is better without its pole; on measured records, one
    whose single pole moves its output by many noise levels within the record (a first-order
    step response is largest at its end) cannot be, and is not tried."""
    p, q = orders.shape
    swing = problem.response_swing(best.model) if best.domain == "raw" else np.zeros((p, q))
    for a, j in np.argwhere(orders == 1):
        fewer = orders.copy()
        fewer[a, j] = 0
        # nor where it is the last pole of all: a model without states explains nothing by the inputs (no
        # fit takes one; the shared modes answer that case)
        if swing[a, j] > policy.drop_swing * best.residual_rms[a] or not fewer.any():
            continue
        trial = _try_fit(weighted, channel_model(best.model, fewer), failures, f"orders {fewer.tolist()}",
                         budget=policy.drop_budget)
        if trial is not None and trial.bic_per_output()[a] < crit[a]:
            best, crit, orders = trial, trial.bic_per_output(), fewer
    return best, crit, orders


def compete_channels(problem: FitProblem, shared: Refinement, *, forced: bool = False, recheck_delays: bool = False,
                     max_states: int | None = None, policy: SearchPolicy = SearchPolicy(),
                     forced_why: str = "asked for") -> Selected:
    """The per-channel model against the shared one: ``changed`` where it wins by BIC (or is ``forced``).

    Grows the channel model (:func:`grow_channels`, at most ``max_states`` states: by
    default ``poles_per_channel`` per channel or the shared model's states plus one per channel). With
    ``recheck_delays``, where it needs a pole faster than ``fast_pole_samples`` in a channel
    with a dead time, the dead time (settled on the shared model, which can absorb it) took
    the start of that channel's response: the shared model is refitted without those dead
    times, the channel model grown again from it, and the better BIC stays.
    Returns ``shared`` itself (``changed`` False) where the shared modes stay. ``forced_why``: why the
    channels were forced, for the reason (the user asked, or an earlier search chose them).
    """
    p, q = shared.model.n_outputs, shared.model.n_inputs
    cap = max_states or max(policy.poles_per_channel * p * q, shared.model.n_states + p * q)
    bar = None if forced else shared.bic()
    found = grow_channels(problem, shared, max_states=cap, bar=bar, policy=policy)
    absorbed = absorbed_dead_times(found.refinement, policy=policy) if found.refinement is not None and recheck_delays else []
    failures = list(found.failures)
    if absorbed:
        m, dt = found.refinement.model, shared.model.dt
        din, dout = m.input_delay.copy(), m.output_delay.copy()
        for a, j in absorbed:
            if dout[a] > 0:
                dout[a] = 0
            else:
                din[j] = 0
        again_shared = _try_fit(problem, shared.model.replace(input_delay_s=din * dt, output_delay_s=dout * dt),
                                failures, "shared modes without the absorbed dead times", budget=policy.fit_budget)
        if again_shared is not None:
            again = grow_channels(problem, again_shared, max_states=cap, bar=bar, policy=policy)
            failures += again.failures
            if again.refinement is not None and again.bic < found.bic:
                found = again
    shared_bic = shared.bic()
    if found.refinement is None or not (forced or found.bic < shared_bic):
        why = "no channel model could be fitted" if found.refinement is None else (
            f"shared modes fit better by BIC ({shared_bic:.1f} against {found.bic:.1f} with poles per channel, "
            f"{found.reason})")
        return Selected(shared, shared_bic, found.tried, why, tuple(failures), changed=False)
    how = forced_why if forced else (f"fit better by BIC ({found.bic:.1f} against {shared_bic:.1f} with "
                                      f"{shared.model.n_states} shared modes)")
    return Selected(found.refinement, found.bic, found.tried,
                    f"poles of their own per channel (orders {found.channel_orders.tolist()}, outputs by rows) {how}",
                    tuple(failures), channel_orders=found.channel_orders)


def absorbed_dead_times(ref: Refinement, *, policy: SearchPolicy = SearchPolicy()) -> list[tuple[int, int]]:
    """The channels (output, input) with a dead time in which a single-channel real mode is
    faster than ``fast_pole_samples``: the dead time has taken the start of that channel's response."""
    m = ref.model
    delay = m.input_delay[None, :] + m.output_delay[:, None]
    return [(a, j) for a, j, tau in ref.channel_time_constants()
            if tau < policy.fast_pole_samples * m.dt and delay[a, j] > 0]


def fit_noise_model(problem: FitProblem, chosen: Refinement, *, closed_loop: bool = False, forced: bool = False,
                    realize: Callable[[int], StateSpaceModel] | None = None,
                    policy: SearchPolicy = SearchPolicy()) -> Selected:
    """The innovations form against the output-error fit ``chosen``: ``changed`` where it wins by BIC.

    On open-loop records (neither ``closed_loop`` nor ``forced``) only the noise model is fitted, the
    plant held (:meth:`~erakit.refine.FitProblem.fit_innovations` with ``plant=False``): output error is
    consistent there and simulates best, and the gain gives observers and predictions their noise
    model (the caller keeps the plant's own fit and intervals). Otherwise the plant is fitted with its
    noise model by prediction error, from ``chosen`` (its gain from a regression of its simulation
    errors); with ``closed_loop`` (records taken with a loop closed, where the output-error search itself
    is biased: it picks its order on errors the loop made coloured and correlated with the inputs)
    also from ``realize(n)`` (ERA's realization of order n), an order scan by prediction error, and the
    lowest BIC stays. ``forced``: the best prediction-error fit, whatever BIC says.
    """
    failures: list[str] = []
    stage("noise model (prediction error)", "evaluations")
    if not (closed_loop or forced):
        # open loop: the output-error plant is consistent and simulates best; the noise model is
        # fitted for it alone (its Kalman predictor), so the plant keeps its fit and its intervals
        noise = _try_innovations(problem, chosen, failures, "the noise model of the chosen plant", plant=False)
        if noise is None or noise.bic() >= chosen.bic():
            why = "no prediction-error fit succeeded" if noise is None else (
                f"white measurement noise fits better by BIC ({chosen.bic():.1f} against {noise.bic():.1f} with "
                "a noise model)")
            return Selected(chosen, chosen.bic(), (("noise gain", chosen.model.n_states),), why, tuple(failures),
                            changed=False)
        return Selected(noise, noise.bic(), (("noise gain", chosen.model.n_states),),
                        f"a noise model (the innovations gain K of the output-error plant, by prediction error) fits "
                        f"better by BIC ({noise.bic():.1f} against {chosen.bic():.1f} for white measurement noise)",
                        tuple(failures))
    best = _try_innovations(problem, chosen, failures, "the chosen model")
    tried: list[Any] = [("chosen", chosen.model.n_states)]
    order_note = ""
    if closed_loop and realize is not None:
        scan = _scan_innovations(problem, chosen, realize, failures, tried, policy)
        if scan is not None and (best is None or scan.bic() < best.bic()):
            best = scan
            order_note = f", order {scan.model.n_states} by a prediction-error order scan"
    if best is None or (best.bic() >= chosen.bic() and not forced):
        why = "no prediction-error fit succeeded" if best is None else (
            f"white measurement noise (output error) fits better by BIC ({chosen.bic():.1f} against "
            f"{best.bic():.1f} with a noise model)")
        return Selected(chosen, chosen.bic(), tuple(tried), why, tuple(failures), changed=False)
    verdict = "asked for" if forced and best.bic() >= chosen.bic() else "fits better by BIC"
    return Selected(best, best.bic(), tuple(tried),
                    f"a noise model (innovations form, prediction error) {verdict} ({best.bic():.1f} against "
                    f"{chosen.bic():.1f} for white measurement noise){order_note}", tuple(failures))


def _scan_innovations(problem: FitProblem, chosen: Refinement, realize: Callable[[int], StateSpaceModel],
                      failures: list[str], tried: list[Any], policy: SearchPolicy) -> Refinement | None:
    """Prediction-error fits of ERA's realizations from order 1 up, while BIC falls (``climb_patience``
    rises in a row end it; at most ``climb_span`` orders and two above ``chosen``'s): each realization
    refined by output error for a few evaluations (to find its basin), then with its noise model.
    Where the loop was closed, the output-error order scan chose on biased errors; its choice is one
    start, these are the others."""
    weighted = problem.weighted(chosen.weights)
    best, rises, last = None, 0, np.inf
    # no further than two orders above the output-error choice: each candidate is a whole fit of every
    # parameter, and the loop's bias inflates output error's order rather than shrinking it
    for n in range(1, min(policy.climb_span, chosen.model.n_states + 2) + 1):
        try:
            start = realize(n)
        except ErakitError as exc:
            failures.append(f"order {n}: {exc}")
            break
        if start.n_states < n:
            break                             # the Hankel matrix holds no more states
        oe = _try_fit(weighted, start, failures, f"order {n}", budget=3 * policy.race_budget)
        r = None if oe is None else _try_innovations(problem, oe, failures, f"order {n}", budget=6 * policy.race_budget)
        tried.append(("prediction error, order", n))
        if r is None or problem.unresolved(r):
            continue
        bic = r.bic()
        if best is None or bic < best.bic():
            best = r
        rises = rises + 1 if bic >= last else 0
        last = bic
        if rises >= policy.climb_patience:
            break
    return best


def _try_innovations(problem: FitProblem, start: Refinement | StateSpaceModel, failures: list[str],
                     what: str, gain: NDArray[np.float64] | None = None, budget: int = 100,
                     plant: bool = True) -> Refinement | None:
    """``problem.fit_innovations(start)`` (a competing fit), or None with the reason kept in ``failures``."""
    try:
        return problem.fit_innovations(start, gain=gain, budget=budget, plant=plant)
    except (ErakitError, np.linalg.LinAlgError) as exc:     # a numerical failure is this candidate's, not the search's
        failures.append(f"{what}: {exc}")
        return None
