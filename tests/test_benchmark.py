import numpy as np
import pytest

from erakit import ParameterError, analyze_experiment
from erakit.benchmark import cooling_plant, simulate_impulse_tests, simulate_step_tests
from erakit.benchmark.paper import TABLE1_PAPER, table1


def test_table1_four_digits():
    t = table1()
    for key in ("continuous", "discrete"):
        for ours, paper in zip(t[key], TABLE1_PAPER[key]):
            assert f"{ours:.4e}" == f"{paper:.4e}"
    assert [f"{v:.4e}" for v in t["discrete_zoh_of_continuous"]] == ["1.7896e+05", "9.6983e+08"]


def test_plant_facts():
    c = cooling_plant()
    np.testing.assert_allclose(c.dc_gain(), [[-5.6, 2.5], [34, 22]], rtol=1e-12)
    d = cooling_plant(dt=1.0)
    want = np.exp(-1 / np.array([26, 45, 60, 68, 80, 90.0]))
    np.testing.assert_allclose(np.sort(d.poles().real), want, rtol=1e-12)
    e = cooling_plant(dt=1.0, entrywise_discretization=True)
    np.testing.assert_allclose(e.markov_parameters(50), d.markov_parameters(50), atol=1e-12)


def test_measurement_noise_level():
    clean = simulate_step_tests()
    noisy = simulate_step_tests(noise="measurement", level=0.1, seed=4)
    d = cooling_plant(dt=1.0)
    steady = np.max(np.abs(d.dc_gain() * np.array([2.0, 5.0])), axis=1)
    resid = np.vstack([n.y - c.y for n, c in zip(noisy, clean)])
    np.testing.assert_allclose(resid.std(axis=0), 0.1 * steady, rtol=0.05)


def test_dead_times_and_offsets_in_records():
    tests = simulate_step_tests(output_delay_s=(7.0, 3.0), operating_point=((10, 20), (1, 2)))
    info = analyze_experiment(tests[0])
    assert info.start == 50 and np.allclose(info.u0, [10, 20]) and np.allclose(info.y0, [1, 2])
    dy = tests[0].y[:, 0] - 1
    assert np.all(dy[:58] == 0) and dy[58] != 0  # step at 50, ZOH one-sample lag, 7 s delay


def test_impulse_tests_are_pulses():
    for e in simulate_impulse_tests():
        assert analyze_experiment(e).kind == "impulse"


def test_simulator_argument_errors():
    with pytest.raises(ParameterError, match="noise"):
        simulate_step_tests(noise="loud")
    with pytest.raises(ParameterError, match="amplitudes"):
        simulate_step_tests(amplitudes=(1.0,))
    with pytest.raises(ParameterError, match="step_time_s"):
        simulate_step_tests(step_time_s=0.0)
