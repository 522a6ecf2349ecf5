"""OKID, ERA/DC and the general-record path."""

import numpy as np
import pytest

from erakit import (ExcitationError, Experiment, StateSpaceModel, analyze_experiment, identify, markov_from_experiments,
                    step_fit)
from erakit.benchmark import (cooling_plant, simulate_impulse_tests, simulate_random_binary_test,
                              simulate_staggered_test, simulate_step_tests)
from erakit.data import Records
from erakit.era import era_dc
from erakit.markov import okid


def test_okid_recovers_markov_parameters_on_clean_data():
    e = simulate_random_binary_test(level=0.0, seed=0, dt=1.0)
    plant = cooling_plant(dt=1.0)
    est = okid([e], [analyze_experiment(e)])
    ref = plant.markov_parameters(600)
    # exact to the regression's rounding (1e-6 of the largest Markov parameter, 0.14)
    np.testing.assert_allclose(est.markov.h[:600], ref, atol=1e-7)
    # a general record's operating point is estimated about its mean input: y0 is the plant's output there
    y0 = np.array([8.0, 1500.0]) + plant.dc_gain() @ (est.markov.u0 - np.array([40.0, 55.0]))
    np.testing.assert_allclose(est.markov.y0, y0, atol=1e-6)


def test_okid_observer_markov_matches_the_observer_gain():
    e = simulate_random_binary_test(level=0.0, seed=1, dt=1.0)
    ident = identify([e])
    G = ident.observer_gain
    m = ident.model
    assert G.shape == (m.n_states, m.n_outputs)
    # the observer A + G C is what OKID identified: stable and faster than the plant
    lam = np.abs(np.linalg.eigvals(m.A + G @ m.C))
    assert lam.max() < 1.0


def test_general_records_go_to_okid_and_fit():
    e = simulate_staggered_test(level=0.02, seed=0)
    ident = identify([e])
    assert ident.method == "okid" and ident.refinement is not None
    # 97 % is the target on the 10-seed median (benchmarks/excitation.py); one seed, 1 point margin
    assert step_fit(ident.model, cooling_plant(dt=1.0)).min() >= 96.0
    assert ident.model.n_states <= 8


def test_random_binary_keeps_its_sample_time():
    ident = identify([simulate_random_binary_test(level=0.05, seed=0)])
    assert ident.model.dt == 2.0
    assert step_fit(ident.model, cooling_plant(dt=2.0)).min() >= 88.0  # target 90 on the median


def test_era_dc_is_exact_on_clean_impulses():
    plant = cooling_plant(dt=1.0)
    m = era_dc(markov_from_experiments(simulate_impulse_tests()), 6, 150, 150)
    np.testing.assert_allclose(m.markov_parameters(300), plant.markov_parameters(300), atol=1e-9)
    ident = identify(simulate_impulse_tests(), method="era-dc")
    assert ident.model.provenance["method"] == "era-dc"
    np.testing.assert_allclose(np.sort(ident.model.poles().real), np.sort(plant.poles().real), rtol=1e-8)


def test_mixed_steps_and_a_general_record():
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=3) + [simulate_staggered_test(seed=4)]
    ident = identify(tests)
    assert ident.method == "okid" and len(ident.fits) == 3
    assert step_fit(ident.model, cooling_plant(dt=1.0)).min() > 95.0


def test_okid_refusals():
    t = np.arange(400.0)
    u = np.c_[np.where((t > 50) & (t < 150), 42.0, 40.0) + np.where(t > 200, 1.0, 0.0), np.full(400, 55.0)]
    e = Experiment(t, u, np.random.default_rng(0).normal(size=(400, 2)), inputs=["valve", "speed"])
    with pytest.raises(ExcitationError, match="speed never move"):
        identify([e])
    short = Experiment(np.arange(12.0), np.c_[40 + (np.arange(12) % 3 == 0), 55 + (np.arange(12) % 2 == 0)],
                       np.random.default_rng(1).normal(size=(12, 2)))
    with pytest.raises(ExcitationError, match="too few samples"):
        identify([short])
    with pytest.raises(ExcitationError, match="ERA/DC needs step or impulse"):
        identify([simulate_staggered_test()], method="era-dc")


def test_inputs_on_the_same_frequencies_are_refused_with_the_reason():
    # three inputs, each a sum of the same two sinusoids (phases of their own): their lags span 4 directions,
    # so no regression can tell the inputs' effects apart; the refusal says so and what to give instead
    t = np.arange(1500.0)
    rng = np.random.default_rng(2)
    u = np.column_stack([sum(np.sin(w * t + rng.uniform(0, 6)) for w in (0.05, 0.13)) for _ in range(3)])
    plant = StateSpaceModel(np.diag([0.9, 0.8]), rng.normal(size=(2, 3)), rng.normal(size=(1, 2)), np.zeros((1, 3)),
                            dt=1.0)
    y = plant.simulate(u) + 0.01 * rng.normal(size=(t.size, 1))
    with pytest.raises(ExcitationError, match=r"span \d+ of the \d+ directions.*share the same few frequencies"):
        identify([Experiment(t, u + 10.0, y)])


def test_okid_keeps_a_feedthrough_only_where_the_regression_sees_one():
    from erakit import StateSpaceModel
    # the cooling plant (no feedthrough) on noisy records: D is exactly zero, not noise
    e = simulate_random_binary_test(level=0.05, seed=1, dt=2.0)
    assert np.array_equal(okid([e], [analyze_experiment(e)]).markov.h[0], np.zeros((2, 2)))
    # a plant with a real feedthrough on superheat <- valve: kept, within its noise, the others zero
    base = cooling_plant(dt=2.0)
    D = np.array([[0.8, 0.0], [0.0, 0.0]])
    plant = StateSpaceModel(base.A, base.B, base.C, D, dt=2.0, inputs=base.inputs, outputs=base.outputs,
                            u0=base.u0, y0=base.y0)
    e = simulate_random_binary_test(level=0.05, seed=1, dt=2.0, plant=plant)
    h0 = okid([e], [analyze_experiment(e)]).markov.h[0]
    assert h0[0, 0] == pytest.approx(0.8, abs=0.1) and h0[0, 1] == h0[1, 0] == h0[1, 1] == 0.0


def _delayed_process(delays, seed=0, n=3000):
    """A 2x2 process plant (real modes of 8..35 s, dt 1 s) with output and input dead times ``delays``
    (outputs, inputs), random binary inputs held 10 samples, AR(1) noise at 5 % of each output's spread,
    an offset of 5; the record split 2/3 : 1/3. Returns (training, validation, plant)."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    A = np.diag(np.exp(-1.0 / np.array([20.0, 8.0, 35.0, 12.0])))
    B = np.array([[1, 0], [1, 0], [0, 1], [0, 1]]) * 0.1
    C = np.array([[1.0, -0.4, 0.6, 0.0], [0.3, 0.0, 0.0, 1.0]])
    plant = StateSpaceModel(A, B, C, np.zeros((2, 2)), dt=1.0, output_delay_s=delays[0], input_delay_s=delays[1])
    u = np.repeat(rng.choice([-1.0, 1.0], size=(n // 10 + 1, 2)), 10, axis=0)[:n]
    y = plant.simulate(u)
    y = y + 5.0 + lfilter([1.0], [1, -0.85], rng.standard_normal((n, 2)), axis=0) * 0.05 * y.std(axis=0)
    train, val = Experiment(np.arange(n) * 1.0, u, y).split(2 / 3)
    return train, val, plant.replace(y0=[5.0, 5.0])


def test_dead_times_of_a_general_record_from_okid_markov_parameters():
    from erakit.markov import estimate_dead_times, okid

    train, _, _ = _delayed_process(([3.0, 7.0], [0.0, 0.0]), seed=1)
    recs = Records.analyze([train])
    found = estimate_dead_times(okid(recs.experiments, recs.tests), recs.experiments)
    # each channel's delay from its step response (the Markov parameters summed): within a sample
    channel = found.output_delay[:, None] + found.input_delay[None, :]
    assert np.all(np.abs(channel - np.array([[3, 3], [7, 7]])) <= 1), found
    # an estimate without the regression's standard errors (built by hand) dates nothing, and says so
    from dataclasses import replace
    bare = estimate_dead_times(replace(okid(recs.experiments, recs.tests), leading_std=None), recs.experiments)
    assert not bare.output_delay.any() and np.isnan(bare.channel).all()
    # staggered steps excite OKID weakly: Markov parameters within a few standard errors of zero, an
    # inverse start on valve -> power; they date nothing (undated, seed 5 read a 16-sample dead time)
    stag = simulate_staggered_test(level=0.02, seed=5)
    recs = Records.analyze([stag])
    found = estimate_dead_times(okid(recs.experiments, recs.tests), recs.experiments)
    assert not found.output_delay.any() and not found.input_delay.any()
    assert np.isnan(found.channel[1]).all()


@pytest.mark.parametrize("delays", [([3.0, 7.0], [0.0, 0.0]), ([0.0, 0.0], [6.0, 2.0])])
def test_a_general_record_with_dead_times_gets_them_not_states_for_them(delays):
    # without dead times on general records, ERA and the fits spent 3-7 extra states on the delays
    # (orders 7 and 11 against the plant's 4) and the step fit fell to 80 %
    from erakit.validation import compare

    train, val, plant = _delayed_process(delays, seed=0)
    ident = identify(train, validate=[val])
    m = ident.model
    true_channel = np.add.outer(plant.output_delay, plant.input_delay)
    assert np.all(np.abs(np.add.outer(m.output_delay, m.input_delay) - true_channel) <= 1)
    assert m.n_states <= 6
    assert "dead times (the model carries them" in ident.summary()
    assert step_fit(m, plant, duration_s=150.0).min() > 85.0
    # held out, with the initial state estimated: within a point of the true plant's own fit
    assert np.all(ident.validation[0][2] >= compare(plant, val).fit - 1.0)


def test_a_held_out_general_record_is_scored_from_its_estimated_initial_state():
    # the validation part begins on a held input and looks at rest over those samples while the slow
    # plant still moves: scored from rest there, this (good) model read -74 % and -120 %
    from erakit.validation import compare

    train, val, plant = _delayed_process(([3.0, 7.0], [0.0, 0.0]), seed=1)
    assert analyze_experiment(val).at_rest             # what the held first samples suggest
    ident = identify(train, validate=[val])
    np.testing.assert_allclose(ident.validation[0][2], compare(ident.model, val).fit, atol=1e-9)
    assert np.all(ident.validation[0][2] >= compare(plant, val).fit - 1.0)


def test_a_dead_time_misread_from_okid_is_walked_back_also_with_the_initial_states_estimated(paired_multisine):
    # a lightly damped SISO plant under a multisine: OKID's Markov parameters are poor at the first lags
    # and read a one-sample dead time; the likelihood walks it back to none on the fit from rest, and the
    # fit with the initial state estimated (which wins on BIC) must walk too: it kept the estimate's one
    # sample (BIC -4215.6 against -4223.4 without it)
    record, plant = paired_multisine(4000)
    train = record.part(0, 2666)
    ident = identify(train)
    assert ident.model.output_delay.tolist() == [0] and ident.model.input_delay.tolist() == [0]
    assert step_fit(ident.model, plant, duration_s=200.0).min() > 99.0


def test_a_drift_that_dominates_the_residuals_is_searched_with():
    # a drift of 1.0 over the record (the outputs' spread is about 1.5) explains 81 % of the residual
    # variance of the model the search chose without it; weighed on that model alone (order 2, whose
    # slow modes went to the drift) the step fit was 58.6 %
    train, _, plant = _delayed_process(([0.0, 0.0], [0.0, 0.0]), seed=0)
    drifting = Experiment(train.time, train.u, train.y + np.linspace(0, 1.0, train.n_samples)[:, None])
    ident = identify(drifting)
    assert "the search redone with it" in ident.summary()
    assert step_fit(ident.model, plant, duration_s=150.0).min() > 85.0


def test_pulse_tests_with_a_sensor_dead_time_get_it_not_states_for_it():
    # the dead times were estimated from step tests only: pulse tests spent 6 states on a 3-sample
    # sensor delay (9 against the plant's 3, four of them near the Nyquist limit), step fit 91.4 %
    rng = np.random.default_rng(7)
    plant = StateSpaceModel(np.diag(np.exp(-1 / np.array([25, 60.0, 12.0]))), [[1, 0], [0, 1], [0.5, -0.5]],
                            [[0.1, 0, 0.2], [0, 0.05, 0.1]], np.zeros((2, 2)), dt=1.0, output_delay_s=[3.0, 0.0])
    tests = []
    for j in range(2):
        u = np.zeros((1200, 2))
        u[100:103, j] = 5.0
        tests.append(Experiment(np.arange(1200.0), u, plant.simulate(u) + 1 + 0.002 * rng.standard_normal((1200, 2))))
    ident = identify(tests)
    assert all(t.kind == "impulse" for t in ident.tests)
    assert ident.model.output_delay.tolist() == [3, 0] and not ident.model.input_delay.any()
    assert step_fit(ident.model, plant).min() > 95.0
    assert not any("Nyquist" in w for w in ident.warnings)


def test_a_short_record_of_many_inputs_gets_the_smallest_observer():
    # 5 inputs, 2 outputs, 57 samples (the shape of DaISy's Lake Erie series), identified on the first 38:
    # an observer of order 2 needs 3 x 20 coefficients' rows and was refused; order 1 has twice its rows
    from scipy.signal import lfilter

    from erakit import StateSpaceModel
    from erakit.validation import compare

    rng = np.random.default_rng(0)
    plant = StateSpaceModel(np.diag([0.8, 0.4]), 0.3 * rng.normal(size=(2, 5)), rng.normal(size=(2, 2)),
                            np.zeros((2, 5)), dt=1.0)
    u = lfilter([1.0], [1.0, -0.7], rng.normal(size=(57, 5)), axis=0)
    y = plant.simulate(u) + 10.0
    y = y + 0.05 * y.std(axis=0) * rng.normal(size=y.shape)
    train, val = Experiment(np.arange(57.0), u + 5.0, y).split(2 / 3)
    ident = identify(train)
    assert "observer order 1" in ident.model.provenance["order_reason"]
    # on the left-out 19 samples (min over outputs): the true plant 88.6 %, erakit 75.2 %, least-squares ARX
    # of orders 1..3 at best 56.7 % (benchmarks/real_records.py's anchor)
    assert compare(ident.model, val).fit.min() > 70.0


def test_an_observer_whose_markov_parameters_cannot_simulate_the_records_is_not_chosen():
    # 3x3, three pairs and two real modes, each input a multisine of 20 lines of its own, 1 % AR noise:
    # BIC took an observer of 16 lags, whose extra lags the lines leave nearly collinear; their
    # coefficients summed to Markov parameters that simulate the records at -351 % (8 lags: 98.9 %), and
    # the model identified from them validated at 62 % (min over outputs); from 8 lags, 98.9 %
    from scipy.signal import fftconvolve, lfilter

    from erakit.validation import compare
    rng = np.random.default_rng(1)
    A = np.zeros((8, 8))
    for i, (r, w) in enumerate([(0.85, 1.05), (0.95, 0.97), (0.85, 0.56)]):
        A[2 * i: 2 * i + 2, 2 * i: 2 * i + 2] = r * np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
    A[6, 6], A[7, 7] = 0.95, 0.97
    plant = StateSpaceModel(A, rng.normal(size=(8, 3)) * 0.3, rng.normal(size=(3, 8)), np.zeros((3, 3)), dt=2.0)
    t = np.arange(4000)
    u = np.column_stack([sum(np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3)) for f in rng.uniform(0.002, 0.25, 20))
                         for _ in range(3)])
    y = plant.simulate(u)
    e = lfilter([1.0], [1, -0.6], rng.standard_normal(y.shape), axis=0)
    y = y + 0.01 * y.std(axis=0) * e / e.std(axis=0) + 5.0
    train, val = Experiment(t * 2.0, u + 10, y).split(2 / 3)
    recs = Records.analyze([train])

    def simulated_fit(est):
        """The records' fit by the Markov parameters as a convolution from rest (min over outputs)."""
        du, h = train.u - est.markov.u0, est.markov.h
        sim = np.column_stack([sum(fftconvolve(du[:, j], h[:, a, j])[: train.n_samples] for j in range(3))
                               for a in range(3)])
        r = train.y - sim
        return float(np.min(100 * (1 - np.linalg.norm(r - r.mean(0), axis=0)
                                   / np.linalg.norm(train.y - train.y.mean(0), axis=0))))

    est = okid(recs.experiments, recs.tests)
    assert est.observer_order < 16 and simulated_fit(est) > 95
    assert simulated_fit(okid(recs.experiments, recs.tests, observer_order=16)) < -100
    assert compare(identify(train).model, val).fit.min() > 95.0


@pytest.mark.parametrize("seed", [1, 2])
def test_the_observer_search_looks_past_a_rise_of_bic(seed):
    # a step up and back down (a general record) through 3 real modes behind 8 samples of dead time: lags
    # that stop short of the dead time help the regression little, so BIC rose from 2 to 4 lags and the
    # search stopped there (a 2-state model, step fit 86 %), where 8 or 16 lags fall far below both
    dt = 5.0
    A = np.diag(np.exp(-dt / np.array([30.0, 80.0, 150.0])))
    plant = StateSpaceModel(A, [[0.2], [0.15], [0.1]], [[1.0, -0.5, 0.8]], [[0.0]], dt=dt, output_delay_s=[8 * dt])
    rng = np.random.default_rng(seed)
    u = np.full((353, 1), 20.0)
    u[30:, 0] += 3.0
    u[191:, 0] -= 3.0
    y = plant.simulate(u - 20.0) + 7.0
    y = y + 0.013 * abs(plant.dc_gain()[0, 0] * 3) * rng.standard_normal(y.shape)
    e = Experiment(np.arange(353) * dt, u, y)
    recs = Records.analyze([e])
    assert recs.tests[0].kind == "general" and okid(recs.experiments, recs.tests).observer_order >= 8
    assert step_fit(identify(e).model, plant.replace(u0=[20.0], y0=[7.0]), duration_s=1000.0).min() > 95.0


def test_an_order_above_what_okids_markov_parameters_realize_is_grown_by_the_refinement():
    # OKID's Markov parameters from 4 lags of one output have rank 4: ERA realizes at most 4 states of
    # this 4-mode plant's record, and an order of 5 asked for was refused ("choose a lower order"); the
    # refinement grows ERA's largest realization to the order given (with the refinement off it stays refused)
    from erakit.exceptions import RealizationError
    rng = np.random.default_rng(2)
    truth = StateSpaceModel(np.diag([0.95, 0.8, 0.5, 0.3]), [[0.1], [0.3], [0.5], [0.5]], [[1.0, 1.0, 1.0, 1.0]],
                            [[0.0]], dt=1.0)
    n = 300
    u = np.repeat(rng.choice([-1.0, 1.0], size=(n // 7 + 1, 1)), 7, axis=0)[:n]
    e = Experiment(np.arange(n) * 1.0, u, truth.simulate(u) + 0.05 * rng.normal(size=(n, 1)))
    assert identify(e).model.n_states == 4
    given = identify(e, order=5)
    assert given.model.n_states == 5 and given.era.model.n_states == 4
    assert "ERA realizes at most 4 states" in given.era.order.reason and "order 5" in given.summary()
    with pytest.raises(RealizationError, match="choose a lower order"):
        identify(e, order=5, refine=False)
