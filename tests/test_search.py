"""Each model-selection search on its own, against a stub fit problem whose likelihoods are set by hand.

The stubs answer in microseconds, so every branch of a search (patience, races, failures, margins,
growth and drops) is checked exactly; the end-to-end behaviour on real fits is in test_identify.py.
"""

import copy
from dataclasses import dataclass, field

import numpy as np
import pytest

from erakit import StateSpaceModel
from erakit.exceptions import RealizationError
from erakit.models import coupled_groups
from erakit.order import OrderChoice
from erakit.refine import Growth, bic_per_output
from erakit.search import (SearchPolicy, compete_channels, dead_times_located, fit_noise_model, grow_channels,
                           scan_orders, walk_dead_times)

N_RES = 2000  # residuals of every stub fit


@dataclass(frozen=True, eq=False)
class StubFit:
    """What the searches read of a Refinement."""
    model: StateSpaceModel
    residual_rms: np.ndarray
    n_params: np.ndarray
    cost: float = 0.0
    initial_cost: float = 1.0
    converged: bool = True
    domain: str = "raw"
    n_residuals: int = N_RES
    noise_std: np.ndarray = None
    free_feedthrough: np.ndarray = field(default_factory=lambda: np.zeros((2, 2), bool))
    record_noise_std: np.ndarray = None     # one record: the weights are the noise std
    record_rms: np.ndarray = None

    def __post_init__(self):
        if self.noise_std is None:
            object.__setattr__(self, "noise_std", self.residual_rms)
        object.__setattr__(self, "record_noise_std", np.atleast_2d(self.noise_std))
        object.__setattr__(self, "record_rms", np.atleast_2d(self.residual_rms))

    @property
    def weights(self):
        return self.noise_std

    def parameters_per_output(self):
        return self.n_params

    def bic_per_output(self):
        return bic_per_output(self.residual_rms, self.n_params, self.n_residuals)

    def bic(self):
        return float(np.sum(self.bic_per_output()))

    def channel_time_constants(self):
        return []

    @property
    def own_cost(self):
        return float(self.n_residuals)     # every stub is weighed by its own residual rms


def diag_model(n, p=2, q=2, **kw):
    return StateSpaceModel(np.diag(np.linspace(0.9, 0.5, n)), np.ones((n, q)), np.ones((p, n)), np.zeros((p, q)),
                           dt=1.0, **kw)


@dataclass(frozen=True)
class StubRealization:
    model: StateSpaceModel
    order: OrderChoice
    rows: int = 50
    cols: int = 50


def realization(n):
    return StubRealization(diag_model(n), OrderChoice(n, "noise-floor", f"ERA order {n}", 1.0, n))


class OrderProblem:
    """BIC by the model's order (a table); a grown start (marked by y0 = 1: the scan gives it ERA's
    provenance) fits ``grown_gain`` better."""

    def __init__(self, bics, fail=(), grown_gain=0.0, worse_than_start=(), unresolved=()):
        self.bics, self.fail, self.grown_gain, self.worse = bics, set(fail), grown_gain, set(worse_than_start)
        self.unresolved_orders = set(unresolved)
        self.calls = []

    def fit(self, model, *, budget=100, covariance=False, warm=False):
        n, grown = model.n_states, bool(model.y0[0] == 1.0)
        self.calls.append((n, grown, budget))
        if n in self.fail:
            raise RealizationError(f"no fit at order {n}")
        bic = self.bics[n] - (self.grown_gain if grown else 0.0)
        # residual rms with this BIC at n (p + q) = 4n parameters, two outputs
        k = np.array([2 * n, 2 * n])
        rms = np.full(2, np.exp((bic - k.sum() * np.log(N_RES)) / N_RES / 2))
        return StubFit(model, rms, k, cost=2.0 if n in self.worse else 0.0, initial_cost=1.0, converged=budget >= 100)

    def unresolved(self, fit):
        return [1e9] if fit.model.n_states in self.unresolved_orders else []

    def extend(self, ref):
        grown = diag_model(ref.model.n_states + 1, y0=[1.0, 1.0])
        return Growth(grown, ref.residual_rms, ref.n_params + 2, ref.bic_per_output())

    def extend_pair(self, ref):
        return None            # the residuals show no frequency: real growth only


def test_scan_stops_when_bic_rises_and_keeps_the_best_order():
    problem = OrderProblem({3: -100.0, 4: -130.0, 5: -120.0, 6: -200.0})
    sel = scan_orders(problem, realization(3), realization, auto=True)
    assert sel.tried == (3, 4, 5)                      # 5 is worse than 4: patience 1 stops there
    assert sel.refinement.model.n_states == 4 and sel.bic == pytest.approx(-130.0)
    assert sel.realization.order.order == 4 and sel.realization.order.rule == "bic"
    assert "orders 3, 4, 5 compared by BIC" in sel.reason and sel.changed
    # with more patience the scan looks past one rise and finds order 6
    sel = scan_orders(problem, realization(3), realization, auto=True, policy=SearchPolicy(scan_patience=2))
    assert sel.tried == (3, 4, 5, 6) and sel.refinement.model.n_states == 6


def test_scan_span_and_given_order():
    problem = OrderProblem({n: -10.0 * n for n in range(1, 30)})
    sel = scan_orders(problem, realization(2), realization, auto=True, policy=SearchPolicy(scan_span=2))
    assert sel.tried == (2, 3, 4)                      # BIC keeps falling: the span ends it
    sel = scan_orders(problem, realization(2), realization, auto=True, climb=True)
    assert sel.tried == tuple(range(2, 15))            # the climb span (12) from order 1 paths
    sel = scan_orders(problem, realization(5), realization, auto=False)
    assert sel.tried == (5,) and sel.realization.order.rule == "noise-floor"


def test_scan_races_two_starts_and_refines_only_the_better():
    problem = OrderProblem({3: -100.0, 4: -90.0}, grown_gain=50.0)
    sel = scan_orders(problem, realization(3), realization, auto=True, policy=SearchPolicy(scan_span=1))
    # order 4: ERA's start and the grown order-3 model race on 10 evaluations; the grown one wins
    # and alone is refined to convergence (100)
    assert problem.calls == [(3, False, 100), (4, False, 10), (4, True, 10), (4, True, 100)]
    assert sel.refinement.model.y0[0] == 1.0
    assert sel.refinement.model.n_states == 4


def test_scan_after_a_rise_refines_only_a_screening_fit_that_can_win():
    # order 5 rises; order 6's single start is screened on the race budget and, still above order 4's
    # BIC there, counts as the second rise without being converged
    problem = OrderProblem({3: -100.0, 4: -130.0, 5: -120.0, 6: -125.0})
    sel = scan_orders(problem, realization(3), realization, auto=True, policy=SearchPolicy(scan_patience=2))
    assert sel.tried == (3, 4, 5, 6) and sel.refinement.model.n_states == 4
    assert [c for c in problem.calls if c[0] == 6] == [(6, False, 10)]
    # one that is below the best already is refined to convergence and wins
    problem = OrderProblem({3: -100.0, 4: -130.0, 5: -120.0, 6: -140.0})
    sel = scan_orders(problem, realization(3), realization, auto=True, policy=SearchPolicy(scan_patience=2))
    assert [c for c in problem.calls if c[0] == 6] == [(6, False, 10), (6, False, 100)]
    assert sel.refinement.model.n_states == 6


def test_scan_records_failures_instead_of_swallowing_them():
    problem = OrderProblem({3: -100.0, 4: -130.0, 5: -140.0, 6: -150.0}, fail=[4], worse_than_start=[5],
                           unresolved=[6])
    sel = scan_orders(problem, realization(3), realization, auto=True, policy=SearchPolicy(scan_span=3))
    assert sel.refinement.model.n_states == 3
    assert any("order 6: a mode of 1e+09 s, slower than the record" in f for f in sel.failures)
    assert any("order 4: no fit at order 4" in f for f in sel.failures)
    assert any("order 5: the refinement ended above its start" in f for f in sel.failures)
    nothing = scan_orders(OrderProblem({3: 0.0}, fail=[3]), realization(3), realization, auto=False)
    assert nothing.refinement is None and not nothing.changed and "no fit at order 3" in nothing.reason


def test_scan_grows_past_the_hankel_rank_from_the_best_fit():
    # ERA realizes no more than 4 states (OKID's Markov parameters from 2 lags of 2 outputs): orders 5 and 6
    # start from the best fit grown by a mode alone, and order 6 is chosen
    def capped(n):
        if n > 4:
            raise RealizationError("the data support at most 4 states")
        return realization(n)
    problem = OrderProblem({3: -100.0, 4: -130.0, 5: -160.0, 6: -170.0, 7: -165.0, 8: -300.0})
    sel = scan_orders(problem, realization(3), capped, auto=True, climb=True, policy=SearchPolicy(climb_patience=1))
    assert sel.tried == (3, 4, 5, 6, 7) and sel.refinement.model.n_states == 6
    assert [c for c in problem.calls if c[0] > 4] == [(5, True, 100), (6, True, 100), (7, True, 100)]
    assert sel.realization.order.order == 6 and sel.realization.model.n_states == 4
    assert any("order 5: the data support at most 4 states" in f for f in sel.failures)
    # where the best order is not the one below, nothing grows past the rank: the scan ends there
    problem = OrderProblem({3: -100.0, 4: -90.0, 5: -300.0})
    sel = scan_orders(problem, realization(3), capped, auto=True, climb=True)
    assert sel.tried == (3, 4) and sel.refinement.model.n_states == 3


class PairProblem(OrderProblem):
    """An OrderProblem whose residuals show a pair: growing any fit by one bounds BIC at ``pair_bic``
    (the grown start is marked by y0 = 2)."""

    def __init__(self, bics, pair_bic):
        super().__init__(bics)
        self.pair_bic, self.starts = pair_bic, []

    def fit(self, model, **kw):
        self.starts.append((model.n_states, float(model.y0[0])))
        return super().fit(model, **kw)

    def extend_pair(self, ref):
        grown = diag_model(ref.model.n_states + 2, y0=[2.0, 2.0])
        return Growth(grown, ref.residual_rms, ref.n_params + 4, np.array([self.pair_bic / 2] * 2))


def test_scan_looks_past_a_rise_where_a_pair_promises_more():
    # order 4 (one real state more) is a rise; the best order grown by a pair bounds BIC below it, so the
    # scan goes on to order 5 and races the pair grown on order 3 there
    problem = PairProblem({3: -100.0, 4: -90.0, 5: -200.0, 6: -190.0}, pair_bic=-150.0)
    sel = scan_orders(problem, realization(3), realization, auto=True, policy=SearchPolicy(scan_span=3))
    # order 6 rises too, and a pair on order 5 promises no more than it has (-150 > -200): the scan ends
    assert sel.tried == (3, 4, 5, 6) and sel.refinement.model.n_states == 5
    assert (5, 2.0) in problem.starts                    # the pair grown on order 3 raced at order 5
    # no pair promised (a bound above the best), or pairs not grown: the rise ends the scan
    assert scan_orders(PairProblem({3: -100.0, 4: -90.0, 5: -200.0}, pair_bic=-50.0), realization(3), realization,
                       auto=True, policy=SearchPolicy(scan_span=3)).tried == (3, 4)
    assert scan_orders(PairProblem({3: -100.0, 4: -90.0, 5: -200.0}, pair_bic=-150.0), realization(3), realization,
                       auto=True, pairs=False, policy=SearchPolicy(scan_span=3)).tried == (3, 4)


class DelayProblem:
    """Cost (at the incumbent's weights) from a bowl around the true dead times; records how it is asked."""

    def __init__(self, true_out, true_in, curvature=20.0, weights=None, feedthrough=None):
        self.true_out, self.true_in, self.k = np.array(true_out), np.array(true_in), curvature
        self.weights, self.feedthrough = weights, feedthrough
        self.asked = []

    def weighted(self, w):
        return self._with(weights=w)

    def with_feedthrough(self, free):
        return self._with(feedthrough=free)

    def _with(self, **kw):
        other = copy.copy(self)        # shares the record of what was asked
        other.__dict__.update(kw)
        return other

    def f(self, model):
        return self.k * (np.sum((model.output_delay - self.true_out) ** 2)
                         + np.sum((model.input_delay - self.true_in) ** 2))

    def fit(self, model, *, budget=100, covariance=False):
        self.asked.append((model.output_delay.tolist(), model.input_delay.tolist(), budget,
                           None if self.weights is None else self.weights.tolist(), self.feedthrough))
        return StubFit(model, np.ones(2), np.array([5, 5]), cost=N_RES + self.f(model) - self.start)


def walk_from(out, inp, problem):
    m = diag_model(2, output_delay_s=out, input_delay_s=inp)
    problem.start = problem.f(m)
    ref = StubFit(m, np.ones(2), np.array([5, 5]), cost=N_RES, noise_std=np.array([0.5, 2.0]),
                  free_feedthrough=np.array([[True, False], [False, False]]))
    return ref, walk_dead_times(problem, ref)


def test_walk_settles_each_dead_time_at_the_likelihood_minimum():
    problem = DelayProblem([3, 0], [0, 1])
    ref, sel = walk_from([1.0, 0.0], [0.0, 2.0], problem)
    m = sel.refinement.model
    assert m.output_delay.tolist() == [3, 0] and m.input_delay.tolist() == [0, 1] and sel.changed
    # every trial at the incumbent's weights and free D entries, on the screening budget
    assert all(a[2] == 8 and a[3] == [0.5, 2.0] and a[4].tolist() == [[True, False], [False, False]]
               for a in problem.asked)
    ref, sel = walk_from([3.0, 0.0], [0.0, 1.0], DelayProblem([3, 0], [0, 1]))
    assert sel.refinement is ref and not sel.changed


def test_walk_margins_keep_it_off_noise():
    # a shallow bowl: moving 5 -> 4 between non-zero dead times gains 1.5 < 2, so superheat stays;
    # reaching zero from the true 1 costs 0.5, within 6.63, so power's dead time goes (no dead
    # time unless the data need one)
    flat = DelayProblem([3, 1], [0, 0], curvature=0.5)
    _, sel = walk_from([5.0, 1.0], [0.0, 0.0], flat)
    assert sel.refinement.model.output_delay.tolist() == [5, 0]
    # leaving zero must pass the likelihood-ratio test: a gain of 4 (> 2, < 6.63) is not enough, 10 is
    _, sel = walk_from([5.0, 0.0], [0.0, 0.0], DelayProblem([5, 1], [0, 0], curvature=4.0))
    assert sel.refinement.model.output_delay.tolist() == [5, 0] and not sel.changed
    _, sel = walk_from([5.0, 0.0], [0.0, 0.0], DelayProblem([5, 1], [0, 0], curvature=10.0))
    assert sel.refinement.model.output_delay.tolist() == [5, 1] and sel.changed
    steep = DelayProblem([3, 0], [0, 0], curvature=20.0)
    _, sel = walk_from([5.0, 0.0], [0.0, 0.0], steep)
    assert sel.refinement.model.output_delay.tolist() == [3, 0]


def test_dead_times_are_located_where_a_sample_shorter_costs_more_than_the_margin():
    # at the true dead times of a bowl of curvature k, each one a sample shorter costs k more (the 1 %
    # likelihood-ratio margin is 6.63): a kink locates them, a slow start read as a dead time does not
    m = diag_model(2, output_delay_s=[3.0, 0.0], input_delay_s=[0.0, 1.0])
    ref = StubFit(m, np.ones(2), np.array([5, 5]), cost=N_RES, noise_std=np.array([0.5, 2.0]),
                  free_feedthrough=np.array([[True, False], [False, False]]))
    sharp = DelayProblem([3, 0], [0, 1], curvature=7.0)
    sharp.start = 0.0
    assert dead_times_located(sharp, ref)
    # every non-zero dead time a sample shorter, the others held, at the incumbent's weights and D entries,
    # on the walk's budget
    assert sorted((a[0], a[1]) for a in sharp.asked) == [([2, 0], [0, 1]), ([3, 0], [0, 0])]
    assert all(a[2] == 8 and a[3] == [0.5, 2.0] and a[4].tolist() == [[True, False], [False, False]]
               for a in sharp.asked)
    flat = DelayProblem([3, 0], [0, 1], curvature=6.0)
    flat.start = 0.0
    assert not dead_times_located(flat, ref)
    # one dead time the likelihood barely locates is enough: the other a sample shorter costs little
    lopsided = DelayProblem([3, 0], [0, 1], curvature=50.0)
    lopsided.start = 0.0
    assert dead_times_located(lopsided, ref)
    lopsided.true_in = np.array([0, 0])         # its bowl now has the input's minimum at zero
    lopsided.start = lopsided.f(m)
    assert not dead_times_located(lopsided, ref)
    # no dead time: nothing located (the caller's scan without them decides)
    plain = StubFit(diag_model(2), np.ones(2), np.array([5, 5]), cost=N_RES)
    assert not dead_times_located(sharp, plain)
    # the walk's own trials from the chosen fit are not run again: what it ran is what is asked
    sharp.asked.clear()
    walk = walk_dead_times(sharp, ref)
    assert not walk.changed and set(walk.neighbours) >= {((2, 0), (0, 1)), ((3, 0), (0, 0))}
    sharp.asked.clear()
    assert dead_times_located(sharp, ref, known=walk.neighbours) and not sharp.asked
    assert not dead_times_located(sharp, ref, known={((2, 0), (0, 1)): N_RES + 1.0}) and len(sharp.asked) == 0


def test_walk_never_jumps_to_zero_from_a_longer_dead_time():
    # the truth is 0, but from 4 the walk only steps through 3, 2, 1 (on while the cost falls, never to
    # zero, the way's best gaining 1.5 < 2 at 1): it stays at 4 and never tries zero
    problem = DelayProblem([0, 0], [0, 0], curvature=0.1)
    _, sel = walk_from([4.0, 0.0], [0.0, 0.0], problem)
    assert sel.refinement.model.output_delay.tolist() == [4, 0]
    assert all(t[0][0] >= 1 for t in sel.tried) and ((1, 0), (0, 0)) in sel.tried


# ------------------------------------------------------------------ channel structure
BASE = StateSpaceModel(np.diag([0.95, 0.9, 0.8, 0.6]), np.array([[1.0, 0.5], [0.7, 1.0], [0.4, -0.6], [1.0, 0.3]]),
                       np.array([[1.0, 0.6, -0.5, 0.2], [0.3, 1.0, 0.8, -0.4]]), np.zeros((2, 2)), dt=1.0)


def channel_orders(model):
    """Poles per channel of a channel model (each coupled group drives one input and one output)."""
    orders = np.zeros((model.n_outputs, model.n_inputs), dtype=int)
    for g in coupled_groups(model.A):
        a = int(np.flatnonzero(np.any(model.C[:, g] != 0, axis=1))[0])
        j = int(np.flatnonzero(np.any(model.B[g] != 0, axis=0))[0])
        orders[a, j] += g.size
    return orders


class ChannelProblem:
    """Residual level by the channels' pole deficit against ``true`` orders; parameters 2 per pole + 1."""

    def __init__(self, true, swing=0.0):
        self.true, self.swing = np.array(true), swing
        self.fits = []

    def weighted(self, w):
        return self

    def rms_params(self, orders):
        rms = 1.0 + 5.0 * np.maximum(self.true - orders, 0).sum(axis=1)
        return rms, 2 * orders.sum(axis=1) + 1

    def fit(self, model, *, budget=100, covariance=False):
        orders = channel_orders(model)
        self.fits.append(orders.tolist())
        rms, k = self.rms_params(orders)
        return StubFit(model, rms, k)

    def extend_channels(self, ref):
        orders = channel_orders(ref.model)
        out = {}
        for a in range(2):
            for j in range(2):
                grown = orders.copy()
                grown[a, j] += 1
                rms, k = self.rms_params(grown)
                out[(a, j)] = Growth(_channels(grown), rms, k, bic_per_output(rms, k, N_RES))
        return out

    def response_swing(self, model):
        return np.full((2, 2), self.swing)

    def unresolved(self, fit):
        return []


def _channels(orders):
    from erakit.reduction import channel_model
    return channel_model(BASE, orders)


def shared_fit(bic_gap=0.0):
    rms = np.array([1.0, 1.0]) * np.exp(bic_gap / N_RES)
    return StubFit(BASE, rms, np.array([12, 0]), noise_std=np.array([0.3, 0.4]))


def test_channel_growth_finds_each_channels_order_and_drops_an_uncoupled_one():
    problem = ChannelProblem([[1, 0], [2, 1]])
    sel = grow_channels(problem, shared_fit(), max_states=12)
    assert sel.channel_orders.tolist() == [[1, 0], [2, 1]]
    assert channel_orders(sel.refinement.model).tolist() == [[1, 0], [2, 1]]
    assert sel.tried[:2] == ([[1, 1], [1, 1]], [[1, 1], [2, 1]])
    # the chosen fit carries its own residual level as weights from here on
    np.testing.assert_array_equal(sel.refinement.noise_std, sel.refinement.residual_rms)
    assert sel.bic == pytest.approx(sel.refinement.bic())


def test_channel_drops_leave_a_model_with_a_state():
    # no channel responds: each drop gains (a pole and a gain fewer at the same residuals), but the last pole
    # stays: a model without states is no fit (a whitened search on a CSTR-like 1x2 multisine record tried
    # one, and the fit's modal decomposition ended in a traceback)
    problem = ChannelProblem([[0, 0], [0, 0]])
    sel = grow_channels(problem, shared_fit(), max_states=12)
    assert sel.channel_orders.sum() == 1
    assert [[0, 0], [0, 0]] not in problem.fits


def test_channel_growth_keeps_a_channel_that_visibly_moves_its_output():
    problem = ChannelProblem([[1, 0], [2, 1]], swing=100.0)   # > 10 residual levels: coupled for certain
    sel = grow_channels(problem, shared_fit(), max_states=12)
    assert sel.channel_orders.tolist() == [[1, 1], [2, 1]]
    assert [1, 0] not in [f[0] for f in problem.fits]       # the drop was never tried


def test_channel_growth_respects_the_state_budget():
    problem = ChannelProblem([[3, 3], [3, 3]])
    sel = grow_channels(problem, shared_fit(), max_states=5)
    # from 4 states one round grows each output once (6 states); then the budget stops it
    assert sel.channel_orders.tolist() == [[2, 1], [2, 1]]


def test_channels_compete_with_shared_modes_by_bic():
    problem = ChannelProblem([[1, 0], [2, 1]])
    grown = grow_channels(problem, shared_fit(), max_states=12)
    # shared_fit(g) has the BIC of shared_fit(0) + 2 g (two outputs)
    win = compete_channels(problem, shared_fit(bic_gap=(grown.bic + 100.0 - shared_fit().bic()) / 2))
    assert win.changed and "orders [[1, 0], [2, 1]]" in win.reason and "fit better by BIC" in win.reason
    lose_shared = shared_fit(bic_gap=(grown.bic - 100.0 - shared_fit().bic()) / 2)
    lose = compete_channels(problem, lose_shared)
    assert not lose.changed and lose.refinement is lose_shared and "shared modes fit better" in lose.reason
    forced = compete_channels(problem, lose_shared, forced=True)
    assert forced.changed and "asked for" in forced.reason


class ShrinkingProblem(ChannelProblem):
    """Each pole explains half of what the one before it did: the BIC gains shrink round by round."""

    def rms_params(self, orders):
        return 1.0 + 10.0 * 0.5 ** orders.sum(axis=1), 2 * orders.sum(axis=1) + 1


def test_channel_growth_stops_where_it_cannot_reach_the_shared_model():
    free = grow_channels(ShrinkingProblem([[9, 9], [9, 9]]), shared_fit(), max_states=16)
    assert len(free.tried) >= 4            # unscreened, it grows round after round to the budget
    # a shared model far ahead of where the search ends: growth stops once its shrinking gains cannot
    # close the gap, and no drop (one pole and one gain: at most 2 log N of BIC each) is tried
    ahead = shared_fit(bic_gap=(free.bic - 1e5 - shared_fit().bic()) / 2)
    problem = ShrinkingProblem([[9, 9], [9, 9]])
    capped = grow_channels(problem, ahead, max_states=16, bar=ahead.bic())
    assert 3 <= len(capped.tried) < len(free.tried)
    assert capped.bic > ahead.bic()
    assert not any(0 in np.array(f) for f in problem.fits)
    assert not compete_channels(ShrinkingProblem([[9, 9], [9, 9]]), ahead).changed      # the verdict stands
    # within reach of the search, nothing is screened: the same rounds as without a bar
    near = shared_fit(bic_gap=(free.bic + 100.0 - shared_fit().bic()) / 2)
    assert grow_channels(ShrinkingProblem([[9, 9], [9, 9]]), near, max_states=16, bar=near.bic()).tried == free.tried
    assert compete_channels(ShrinkingProblem([[9, 9], [9, 9]]), near).changed


class NoiseProblem:
    """Prediction-error fits whose rms is set by hand per order; output-error fits keep the start's rms."""

    def __init__(self, pem_rms, oe_rms=1.0, fail=()):
        self.pem_rms, self.oe_rms, self.fail, self.calls = pem_rms, oe_rms, set(fail), []

    def weighted(self, w):
        return self

    def unresolved(self, fit):
        return []

    def fit(self, model, **kw):
        return StubFit(model, np.full(2, self.oe_rms), np.full(2, 2 * model.n_states))

    def fit_innovations(self, start, *, gain=None, budget=100, covariance=False, plant=True):
        model = getattr(start, "model", start)
        self.calls.append((model.n_states, plant))
        if model.n_states in self.fail:
            raise RealizationError("unstable predictor")
        # the gain adds n parameters per output; a held plant keeps its own
        return StubFit(model, np.full(2, self.pem_rms[model.n_states]), np.full(2, 3 * model.n_states))


def test_noise_model_open_loop_holds_the_plant_and_keeps_the_lower_bic():
    chosen = StubFit(diag_model(4), np.full(2, 1.0), np.full(2, 8))
    prob = NoiseProblem({4: 0.5})
    sel = fit_noise_model(prob, chosen)
    assert sel.changed and prob.calls == [(4, False)] and "gain K of the output-error plant" in sel.reason
    # white noise wins where the gain buys too little
    sel = fit_noise_model(NoiseProblem({4: 0.999}), chosen)
    assert not sel.changed and sel.refinement is chosen and "white measurement noise" in sel.reason


def test_noise_model_closed_loop_scans_orders_by_prediction_error():
    chosen = StubFit(diag_model(6), np.full(2, 1.0), np.full(2, 12))
    # BIC by order: falls to order 3, then rises twice in a row (patience 2): orders 4 and 5 end the scan
    rms = {1: 0.70, 2: 0.55, 3: 0.50, 4: 0.52, 5: 0.53, 6: 0.60, 7: 0.40}
    prob = NoiseProblem(rms, fail={2})
    sel = fit_noise_model(prob, chosen, closed_loop=True, realize=diag_model)
    assert sel.changed and sel.refinement.model.n_states == 3 and "order 3 by a prediction-error order scan" in sel.reason
    assert [n for n, plant in prob.calls] == [6, 1, 2, 3, 4, 5] and all(plant for _, plant in prob.calls)
    assert any("order 2: unstable predictor" in f for f in sel.failures)
    # never further than two orders above the output-error choice (order 7 is not tried)
    prob = NoiseProblem({n: 0.9 - 0.05 * n for n in range(1, 8)})
    fit_noise_model(prob, StubFit(diag_model(3), np.full(2, 1.0), np.full(2, 6)), closed_loop=True, realize=diag_model)
    assert max(n for n, _ in prob.calls) == 5
    # forced: the best prediction-error fit even where white noise has the lower BIC
    worse = NoiseProblem({6: 1.2})
    assert not fit_noise_model(worse, chosen).changed
    assert fit_noise_model(worse, chosen, forced=True).changed


def test_scan_screens_against_a_bic_to_beat_and_goes_where_it_would():
    # ``beat`` (the BIC of another structure the caller has): the scan tries the orders it tries without
    # it and ends on the same order, but converges no fit that stays above it
    bics = {3: -100.0, 4: -130.0, 5: -120.0}
    free = scan_orders(OrderProblem(bics), realization(3), realization, auto=True)
    problem = OrderProblem(bics)
    sel = scan_orders(problem, realization(3), realization, auto=True, beat=-500.0)
    assert sel.tried == free.tried == (3, 4, 5) and sel.refinement.model.n_states == 4
    assert all(budget == 10 for _, _, budget in problem.calls) and not sel.refinement.converged
    # once an order falls below it, the scan converges as usual: order 3 screened only, order 4 refined
    problem = OrderProblem(bics)
    sel = scan_orders(problem, realization(3), realization, auto=True, beat=-125.0)
    assert problem.calls[0] == (3, False, 10) and (4, False, 100) in problem.calls
    assert sel.refinement.converged and sel.bic == pytest.approx(-130.0)


def test_walk_leaves_zero_where_a_dead_time_shows_over_several_samples():
    # a shallow bowl around 4 samples: the first sample from zero gains 3.5 (< 6.63), the four together 8:
    # the walk goes on from zero while the cost falls and keeps the best of the way, which passes the test
    _, sel = walk_from([0.0, 0.0], [0.0, 0.0], DelayProblem([0, 4], [0, 0], curvature=0.5))
    assert sel.refinement.model.output_delay.tolist() == [0, 4] and sel.changed
    # where the way's best gains less than the test asks (4.8 in all), zero stays
    _, sel = walk_from([0.0, 0.0], [0.0, 0.0], DelayProblem([0, 4], [0, 0], curvature=0.3))
    assert sel.refinement.model.output_delay.tolist() == [0, 0] and not sel.changed
    assert ((0, 4), (0, 0)) in sel.tried           # the way was walked
