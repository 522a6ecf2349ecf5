import numpy as np
import pytest

from erakit import DataError, ExcitationError, Experiment, markov_from_experiments
from erakit.benchmark import simulate_impulse_tests, simulate_step_tests


def test_steps_give_exact_zoh_markov(plant_d):
    est = markov_from_experiments(simulate_step_tests())
    ref = plant_d.markov_parameters(est.n_samples)
    np.testing.assert_allclose(est.h, ref, atol=1e-10 * np.abs(ref).max())
    np.testing.assert_allclose(est.u0, [40, 55]) and np.testing.assert_allclose(est.y0, [8, 1500])
    assert est.method == "step" and est.n_samples == 1450


def test_impulses_give_exact_markov(plant_d):
    est = markov_from_experiments(simulate_impulse_tests())
    np.testing.assert_allclose(est.h, plant_d.markov_parameters(est.n_samples), atol=1e-12)
    assert est.method == "impulse"


def test_repeated_steps_are_averaged_by_least_squares(plant_d):
    a = simulate_step_tests(noise="measurement", level=0.05, seed=1)
    b = simulate_step_tests(noise="measurement", level=0.05, seed=2)
    one = markov_from_experiments(a)
    both = markov_from_experiments(a + b)
    truth = plant_d.markov_parameters(one.n_samples)
    # two independent repeats: the error falls by about 1/sqrt(2) (0.71); 0.8 leaves sampling room
    err_one = np.linalg.norm(one.h - truth)
    err_both = np.linalg.norm(both.h - truth)
    assert err_both < 0.8 * err_one


def test_noise_estimate_matches_truth():
    tests = simulate_step_tests(noise="paper", level=0.1, seed=3, n_samples=2051)
    est = markov_from_experiments(tests)
    # paper noise std = 0.1 x RMS of each channel's Markov sequence over the record
    from erakit.benchmark import cooling_plant
    h = cooling_plant(dt=1.0).markov_parameters(2001)
    want = 0.1 * np.sqrt(np.mean(h ** 2, axis=0))
    np.testing.assert_allclose(est.noise_std, want, rtol=0.15)  # MAD estimate from ~500 samples


def test_missing_input_and_general_records():
    t = np.arange(100.0)
    u = np.c_[np.where(t >= 10, 1.0, 0.0), np.zeros(100)]
    live = np.random.default_rng(0).normal(size=(100, 1))  # a live sensor
    e = Experiment(t, u, live, inputs=["a", "b"])
    with pytest.raises(ExcitationError, match="no test moves input.*b"):
        markov_from_experiments([e])
    g = Experiment(t, np.c_[u[:, 0], np.where(t >= 50, 1.0, 0.0)], live, inputs=["a", "b"])
    with pytest.raises(ExcitationError, match="general"):
        markov_from_experiments([g])


def test_different_dt_refused():
    a = simulate_step_tests()
    b = simulate_step_tests(dt=2.0, step_time_s=100.0)
    with pytest.raises(DataError, match="same sample time"):
        markov_from_experiments([a[0], b[1]])
    # the fix names the faster record and what to keep of it
    with pytest.raises(DataError, match=r"bring step_valve to dt=2 s \(one sample in 2: Experiment\(e.time\[::2\]"):
        markov_from_experiments([a[0], b[1]])
    c = simulate_step_tests(dt=1.5, step_time_s=150.0)
    with pytest.raises(DataError, match=r"resample step_valve onto a 1.5 s grid"):
        markov_from_experiments([a[0], c[1]])
