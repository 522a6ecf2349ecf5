"""Fit metrics and the comparison of a model with a record that starts anywhere."""

import numpy as np
import pytest

from erakit import DataError, Experiment, StateSpaceModel
from erakit.validation import compare, free_response


def _pair_model(**kw):
    A = np.array([[0.95, 0, 0], [0, 0.8, -0.3], [0, 0.3, 0.8]])
    return StateSpaceModel(A, [[0.1, 0.0], [0.2, 0.1], [0.0, 0.3]], [[1.0, 0.5, 0.2], [0.0, 1.0, -0.4]],
                           np.zeros((2, 2)), dt=1.0, u0=[40.0, 55.0], y0=[8.0, 1500.0], **kw)


@pytest.mark.parametrize("delays", [(0.0, 0.0), (3.0, 1.0)])
def test_compare_estimates_the_initial_state_exactly(rng, delays):
    m = _pair_model(output_delay_s=delays)
    u = m.u0 + rng.standard_normal((300, 2))
    x0 = 5 * rng.standard_normal(3)
    y = m.simulate(u, x0=x0)
    c = compare(m, Experiment(np.arange(300.0), u, y))
    assert c.fit.min() > 99.999999 and np.abs(c.simulated - y).max() < 1e-8
    np.testing.assert_allclose(c.x0, x0, rtol=1e-8)
    rest = compare(m, Experiment(np.arange(300.0), u, y), initial_state="zero")
    assert rest.fit.min() < c.fit.min() and not rest.x0.any()



def test_compare_takes_a_delayed_outputs_first_samples_as_its_delay_lines_contents(rng):
    # a record cut from the middle of a run: over its first 3 (1) samples the delayed outputs show the states
    # the inputs before the record moved, which no state at the first sample reproduces; they are the delay
    # line's contents, and the model is judged on the rest (held at C x0: fits 96.5 and 98.7 % of exact data)
    m = _pair_model(output_delay_s=(3.0, 1.0))
    u = m.u0 + 3 * rng.standard_normal((400, 2))
    y = m.simulate(u)
    part = Experiment(np.arange(300.0), u[100:], y[100:])
    c = compare(m, part)
    assert c.fit.min() > 99.999999 and np.abs(c.simulated - part.y).max() < 1e-8
    np.testing.assert_array_equal(c.simulated[:3, 0], part.y[:3, 0])
    # the state found is the run's own at sample 100 (the recursion over the first 100 inputs)
    x = np.zeros(3)
    for k in range(100):
        x = m.A @ x + m.B @ (u[k] - m.u0)
    np.testing.assert_allclose(c.x0, x, rtol=1e-7, atol=1e-9)


def test_free_response_is_c_a_to_the_k_with_dead_times():
    m = _pair_model(output_delay_s=(2.0, 0.0))
    O = free_response(m, 6)
    np.testing.assert_allclose(O[4, 1], m.C[1] @ np.linalg.matrix_power(m.A, 4), atol=1e-15)
    np.testing.assert_allclose(O[:3, 0], np.tile(m.C[0], (3, 1)), atol=1e-15)  # held until the state moves
    np.testing.assert_allclose(O[5, 0], m.C[0] @ np.linalg.matrix_power(m.A, 3), atol=1e-15)


@pytest.mark.parametrize("initial_state", ["estimate", "zero"])
def test_compare_estimates_a_records_own_output_levels(rng, initial_state):
    # the same plant on another day, at other output levels (and input levels: their steady state is the
    # initial state's): scored at the model's y0 the level difference swamps the dynamics; estimated with
    # the initial state, the offsets come out exact and the fit is the dynamics'
    m = _pair_model()
    u = m.u0 + 5.0 + rng.standard_normal((300, 2))
    shift = np.array([-3.0, 250.0])
    x0 = np.zeros(3) if initial_state == "zero" else 5 * rng.standard_normal(3)
    y = m.simulate(u, x0=x0) + shift
    e = Experiment(np.arange(300.0), u, y)
    held = compare(m, e, initial_state=initial_state)
    np.testing.assert_array_equal(held.y0, m.y0)
    own = compare(m, e, initial_state=initial_state, offset="estimate")
    if initial_state == "estimate":
        assert held.fit.min() < 50.0
        assert own.fit.min() > 99.999999 and np.abs(own.simulated - y).max() < 1e-8
        # the steady state of the other inputs is in the state, the level difference in the offsets
        np.testing.assert_allclose(own.y0, m.y0 + shift, rtol=1e-9)
    else:
        # from rest the input levels' transient stays in the errors: only better, not exact (offsets take its mean)
        assert own.fit.min() > held.fit.min()
    assert own.y0.shape == (2,)


def test_compare_bad_input():
    m = _pair_model()
    with pytest.raises(DataError, match="initial_state must be"):
        compare(m, Experiment(np.arange(10.0), np.ones((10, 2)), np.ones((10, 2))), initial_state="guess")
    with pytest.raises(DataError, match="offset must be 'model'"):
        compare(m, Experiment(np.arange(10.0), np.ones((10, 2)), np.ones((10, 2))), offset="record")
    with pytest.raises(DataError, match="needs 2"):
        compare(m, Experiment(np.arange(10.0), np.ones((10, 3)), np.ones((10, 2))))


def test_k_step_predictions_of_the_innovations_form():
    rng = np.random.default_rng(0)
    A = np.array([[0.95, 0.0], [0.0, 0.7]])
    B, C, D, K = np.array([[1.0], [0.5]]), np.array([[1.0, 1.0]]), np.zeros((1, 1)), np.array([[0.4], [0.2]])
    m = StateSpaceModel(A, B, C, D, dt=1.0, y0=[2.0], noise_gain=K, innovations_covariance=[[0.01]])
    N = 400
    u, e = rng.standard_normal((N, 1)), 0.1 * rng.standard_normal((N, 1))
    x, y = np.zeros(2), np.zeros((N, 1))
    for t in range(N):
        y[t] = C @ x + e[t] + 2.0
        x = A @ x + B @ u[t] + K @ e[t]
    exp = Experiment(np.arange(N, dtype=float), u, y)
    one = compare(m, exp, initial_state="zero", horizon=1)
    # the one-step errors of the true model are the innovations themselves
    np.testing.assert_allclose(exp.y - one.predicted, e, atol=1e-12)
    # further ahead the predictions lose what the noise model knows, down to the simulation
    far = compare(m, exp, initial_state="zero", horizon=200)
    assert one.prediction_fit[0] > compare(m, exp, initial_state="zero", horizon=5).prediction_fit[0] > far.fit[0] - 1
    np.testing.assert_allclose(far.predicted[250:], far.simulated[250:], atol=1e-3)   # 0.95^200: 4e-5
    # a horizon beyond the record is the record's length (and costs no more)
    np.testing.assert_array_equal(compare(m, exp, initial_state="zero", horizon=10 ** 12).predicted,
                                  compare(m, exp, initial_state="zero", horizon=N).predicted)
    # a model without a noise gain predicts by simulating
    plain = compare(m.replace(A=A), exp, initial_state="zero", horizon=3)
    np.testing.assert_array_equal(plain.predicted, plain.simulated)
