import pytest

from erakit import ParameterError, identify, plan_test, step_fit
from erakit.benchmark import COOLING_TIME_CONSTANTS_S, cooling_plant, simulate_step_tests
from erakit.cli import main

RANGES = {"valve": (0.0, 100.0), "speed": (0.0, 100.0)}
AT = {"valve": 40.0, "speed": 55.0}


def test_plan_for_the_benchmark_reaches_the_noise_target():
    plan = plan_test(time_constants_s=COOLING_TIME_CONSTANTS_S, inputs=["valve", "speed"], input_ranges=RANGES,
                     operating_point=AT)
    assert plan.sample_time_s <= 26 / 10 and plan.record_s >= 7 * 90
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=1, n_samples=plan.n_samples,
                                dt=plan.sample_time_s, step_time_s=plan.rest_s,
                                amplitudes=list(plan.step_sizes.values()))
    # the noise issue's target at L = 2 % is 96 % (median); this seed measures 98 %
    assert step_fit(identify(tests).model, cooling_plant(dt=plan.sample_time_s)).min() >= 96.0


def test_plan_respects_limits_and_dead_time():
    plan = plan_test(time_constants_s=[5.0, 50.0], inputs=["valve"], input_ranges={"valve": (0, 100)},
                     operating_point={"valve": 95.0}, dead_time_s=0.3)
    assert plan.step_sizes["valve"] < 0 and 95 + plan.step_sizes["valve"] >= 0  # no room up: step down
    assert plan.sample_time_s <= 0.3


def test_plan_from_a_model_sizes_steps_by_noise():
    model = cooling_plant(dt=1.0)
    plan = plan_test(model=model, noise_std={"superheat": 0.5, "power": 2.0})
    # 50 noise std on the weakest-gain output: superheat 2.5 K per speed unit -> 10 units
    assert plan.step_sizes["speed"] == pytest.approx(50 * 0.5 / 2.5, rel=1e-9)


def test_plan_errors(capsys):
    with pytest.raises(ParameterError, match="time constants"):
        plan_test(inputs=["u"])
    assert main(["plan-test", "--time-constants", "26,90", "--inputs", "valve", "--range", "valve=0-100"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("erakit: error: --range entries must look like name=low:high")
    assert main(["plan-test", "--time-constants", "26,90", "--inputs", "valve,speed", "--range",
                 "valve=0:100,speed=0:100", "--at", "valve=40,speed=55"]) == 0
    assert "sample time" in capsys.readouterr().out
