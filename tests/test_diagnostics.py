"""Diagnostics: the feedback test on records taken with and without a loop closed."""

import numpy as np

from erakit import Experiment, identify
from erakit.data import Records
from erakit.diagnostics import feedback_inputs


def _loop(closed, rng, n=3000):
    """A first-order plant with a load disturbance; the input a small dither, plus (closed) a PI
    controller on the last measured output (a sampled controller computes from the previous sample)."""
    y, u = np.zeros(n), np.zeros(n)
    dither = 0.3 * np.repeat(rng.choice([-1.0, 1.0], n // 10), 10)
    load = np.cumsum(0.02 * rng.standard_normal(n))                  # a wandering load
    x, integral = 0.0, 0.0
    for k in range(n):
        y[k] = x + load[k] + 0.05 * rng.standard_normal()
        if closed and k:
            integral += y[k - 1]
            u[k] = dither[k] - 1.0 * y[k - 1] - 0.1 * integral
        else:
            u[k] = dither[k]
        x = 0.9 * x + 0.2 * u[k]
    return Experiment(np.arange(n, dtype=float), u, y, inputs=["valve"], outputs=["superheat"])


def test_an_input_a_controller_computes_is_flagged_and_an_open_loop_one_is_not(rng):
    closed, open_ = _loop(True, rng), _loop(False, rng)
    flagged = feedback_inputs(Records.analyze([closed]))
    assert [j for j, _ in flagged] == [0] and flagged[0][1] > 0.2
    assert feedback_inputs(Records.analyze([open_])) == []
    assert any("looks taken with a loop closed" in w for w in identify(closed).warnings)
    assert not any("loop closed" in w for w in identify(open_).warnings)


def test_a_random_binary_input_held_for_many_samples_is_not_taken_for_feedback():
    # an open-loop input held 10 samples at a time, through a plant with sensor dead times: the past
    # outputs carry older inputs, which tell when the input switches next unless its own past is
    # regressed on over more than its hold (with 10 input lags this record is flagged at 9-18 %)
    from scipy.signal import lfilter

    from erakit import StateSpaceModel
    rng = np.random.default_rng(1)
    A = np.diag(np.exp(-1.0 / np.array([20.0, 8.0, 35.0, 12.0])))
    B = np.array([[1, 0], [1, 0], [0, 1], [0, 1]]) * 0.1
    C = np.array([[1.0, -0.4, 0.6, 0.0], [0.3, 0.0, 0.0, 1.0]])
    plant = StateSpaceModel(A, B, C, np.zeros((2, 2)), dt=1.0, output_delay_s=[3.0, 7.0])
    u = np.repeat(rng.choice([-1.0, 1.0], size=(201, 2)), 10, axis=0)[:2000]
    y = plant.simulate(u)
    y += lfilter([1.0], [1, -0.85], rng.standard_normal(y.shape), axis=0) * 0.05 * y.std(axis=0)
    assert feedback_inputs(Records.analyze([Experiment(np.arange(2000.0), u, y)])) == []


def test_a_multisine_input_is_not_taken_for_feedback():
    # a sum of five sines is its own past's exact prediction; what that leaves, the outputs' echo of its
    # older values predicts (the share was 23-40 % with four or five sines): a deterministic input is not
    # tested, since it carries no noise a loop could have fed back. A noisy controller output still is.
    from erakit import StateSpaceModel
    rng = np.random.default_rng(0)
    n = 1500
    t = np.arange(n)
    u = sum(np.sin(2 * np.pi * f * t + rng.uniform(0, 6.28)) for f in [0.002, 0.005, 0.011, 0.023, 0.05])[:, None]
    plant = StateSpaceModel([[0.96]], [[0.04]], [[1.0]], [[0.0]], dt=2.0, input_delay_s=[6.0])
    y = plant.simulate(u) + 0.05 * rng.standard_normal((n, 1))
    record = Experiment(t * 2.0, u + 10, y + 30)
    assert feedback_inputs(Records.analyze([record])) == []
    assert not any("loop closed" in w for w in identify(record).warnings)
    assert [j for j, _ in feedback_inputs(Records.analyze([_loop(True, np.random.default_rng(3))]))] == [0]


def test_the_feedback_test_takes_records_of_their_own_lengths_and_holds():
    # a logger's gap splits a record in two pieces whose inputs' median holds differ: the test regresses
    # every piece on the same past (it stacked rows of different widths: an internal error)
    from erakit.benchmark import simulate_random_binary_test
    from erakit.data import Records
    from erakit.diagnostics import feedback_inputs

    e = simulate_random_binary_test(seed=0, n_samples=1500)
    pieces = [e.part(0, 700), e.part(760)]        # holds of 36 and 30 samples
    assert feedback_inputs(Records.analyze(pieces)) == []             # an open-loop excitation
    assert feedback_inputs(Records.analyze(pieces + [e.part(300, 360)])) == []     # one too short to regress on


def test_a_multisine_of_many_lines_is_not_taken_for_feedback(paired_multisine):
    # 25 lines are an autoregression of order 50, beyond the test's 10 lags: its own past left 6 % of it
    # to the outputs' echo, and the open-loop record was read as taken in closed loop
    record, _ = paired_multisine(2666)
    assert feedback_inputs(Records.analyze([record])) == []
    # a noisy controller output (the first test's loop) is still flagged
    assert [j for j, _ in feedback_inputs(Records.analyze([_loop(True, np.random.default_rng(3))]))] == [0]
