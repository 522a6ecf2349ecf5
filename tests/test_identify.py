"""The identification pipeline on realistic records: dead times, uncertainty, validation, warnings."""

import sys

import numpy as np
import pytest

from erakit import DataError, Experiment, ParameterError, StateSpaceModel, identify, load_model, step_fit
from erakit.benchmark import cooling_plant, simulate_step_tests
from erakit.markov import estimate_dead_times, markov_from_experiments
from erakit.validation import residual_tests


def test_dead_times_estimated_exactly_and_carried(tmp_path):
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=0, output_delay_s=(7.0, 3.0))
    ident = identify(tests)
    m = ident.model
    assert m.output_delay.tolist() == [7, 3] and m.input_delay.tolist() == [0, 0]
    truth = cooling_plant(dt=1.0, output_delay_s=(7.0, 3.0))
    assert step_fit(m, truth).min() >= 95.0  # issue target on one seed; the benchmark runs 10
    back = load_model(m.save(tmp_path / "m.json"))
    assert back.output_delay.tolist() == [7, 3]


def test_dead_time_estimate_on_clean_data_and_actuator_delay():
    plant = cooling_plant(dt=1.0).replace(input_delay_s=(4.0, 0.0), output_delay_s=(7.0, 3.0))
    tests = simulate_step_tests(plant=plant)
    d = estimate_dead_times(markov_from_experiments(tests), tests)
    assert d.output_delay.tolist() == [7, 3] and d.input_delay.tolist() == [4, 0]
    ident = identify(tests)
    assert ident.model.n_states == 6  # no states spent on the delays
    np.testing.assert_allclose(ident.model.markov_parameters(300), plant.markov_parameters(300), atol=1e-9)


def test_uncertainty_is_in_the_result_and_the_file(tmp_path):
    ident = identify(simulate_step_tests(noise="measurement", level=0.02, seed=1))
    unc = ident.model.uncertainty
    assert np.shape(unc["dc_gain_ci95"]) == (2, 2) and len(unc["time_constants_s"]) == ident.model.n_states
    g = np.array(unc["dc_gain"])
    hw = np.array(unc["dc_gain_ci95"])
    truth = cooling_plant().dc_gain()
    assert np.all(np.abs(g - truth) <= 3 * hw)  # 3 half-widths: a loose, seed-robust check
    back = load_model(ident.model.save(tmp_path / "m.json"))
    assert back.uncertainty["dc_gain_ci95"] == unc["dc_gain_ci95"]


def test_validation_records_are_scored_not_fitted():
    fit_tests = simulate_step_tests(noise="measurement", level=0.02, seed=2)
    held = simulate_step_tests(noise="measurement", level=0.02, seed=3)
    ident = identify(fit_tests, validate=held)
    assert len(ident.validation) == 2
    assert all(np.all(f > 80) for _, _, f in ident.validation)
    bad = Experiment(held[0].time * 2, held[0].u, held[0].y, inputs=held[0].inputs, outputs=held[0].outputs)
    with pytest.raises(DataError, match="dt="):
        identify(fit_tests, validate=[bad])


def test_residual_tests_tell_right_from_wrong_models():
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=4)
    right = residual_tests(cooling_plant(dt=1.0), tests)
    assert right.white.all() and right.uncorrelated.all()
    wrong = cooling_plant(dt=1.0).replace(B=cooling_plant(dt=1.0).B * 1.1)
    r = residual_tests(wrong, tests)
    assert not r.uncorrelated.all()
    # from the estimated initial state the right model stays white; a misspelt start is refused by name
    assert residual_tests(cooling_plant(dt=1.0), tests, initial_state="estimate").white.all()
    with pytest.raises(DataError, match="initial_state must be 'estimate' or 'zero'"):
        residual_tests(cooling_plant(dt=1.0), tests, initial_state="rest")


def test_clean_benchmark_has_no_warnings():
    assert identify(simulate_step_tests()).warnings == ()


def _warnings_of(tests, **kw):
    return " | ".join(identify(tests, **kw).warnings)


def test_warning_record_too_short():
    w = _warnings_of(simulate_step_tests(n_samples=250))
    assert "record longer" in w


def test_warning_saturation():
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=5)
    e = tests[0]
    y = e.y.copy()
    y[:, 1] = np.minimum(y[:, 1], 1540.0)  # a power sensor clipping at 1540 W
    clipped = Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="clipped")
    assert "saturation or clipping" in _warnings_of([clipped, tests[1]])


def test_warning_step_too_small():
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=6)
    rng = np.random.default_rng(0)
    e = tests[1]
    y = e.y.copy()
    y[:, 0] += 2.0 * rng.standard_normal(y.shape[0])  # superheat noise: the 12.5 K step is only ~6x it
    noisy = Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="noisy")
    assert "use a larger step" in _warnings_of([tests[0], noisy], refine=False)


def test_warning_drift_in_rest_period():
    tests = simulate_step_tests(step_time_s=300.0, n_samples=1800)
    e = tests[0]
    y = e.y.copy()
    y[:, 0] += 0.002 * e.time  # superheat creeping up by 0.6 K over the rest period
    drifting = Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="drift")
    assert "drifts" in _warnings_of([drifting, tests[1]], refine=False)


def test_warning_fast_mode_near_nyquist():
    # a structure sampled too slowly for its fastest mode
    from erakit.benchmark import simulate_hammer_tests, structure_model
    tests = simulate_hammer_tests(dt=0.05, model=structure_model(dt=0.05))
    assert "Nyquist" in _warnings_of(tests)


def _siso_step(model, n=600, noise=0.0, seed=0):
    t = np.arange(n, dtype=float)
    u = np.where(t >= 20, 1.0, 0.0)[:, None]
    y = model.simulate(u) + noise * np.random.default_rng(seed).standard_normal((n, 1))
    return Experiment(t, u, y, source="siso")


def test_warning_non_minimum_phase():
    import scipy.signal as sig

    from erakit import StateSpaceModel
    # (1 - 10 s) / ((20 s + 1)(30 s + 1)): an inverse response
    A, B, C, D = sig.tf2ss([-10.0, 1.0], np.polymul([20.0, 1.0], [30.0, 1.0]))
    plant = StateSpaceModel(A, B, C, D, dt=0.0).c2d(1.0)
    assert "non-minimum phase" in _warnings_of([_siso_step(plant)])


def test_warning_unstable_model():
    from erakit import StateSpaceModel
    plant = StateSpaceModel([[1.01]], [[0.1]], [[1.0]], [[0.0]], dt=1.0)
    assert "unstable" in _warnings_of([_siso_step(plant, n=200)])


def test_warning_order_near_noise_floor():
    n = 600
    k = np.arange(n - 1)
    h = np.r_[0.0, 0.9 ** k + 0.06 * 0.5 ** k]  # a strong mode and one not far above the noise
    u = np.zeros(n)
    u[20] = 1.0
    y = np.r_[np.zeros(20), h[: n - 20]] + 0.003 * np.random.default_rng(0).standard_normal(n)
    w = _warnings_of([Experiment(np.arange(n, dtype=float), u, y)], refine=False)
    assert "within 2x the noise floor" in w


def test_progress_reports_stages_and_work_then_clears_its_line():
    import io

    from erakit._progress import Progress

    buf = io.StringIO()
    with Progress(buf, after=0.0, interval=0.0):
        identify(simulate_step_tests(noise="measurement", level=0.02, seed=0))
    text = buf.getvalue()
    for label in ("Markov parameters", "ERA: SVD of the", "maximum-likelihood refinement, order",
                  "dead times by likelihood", "evaluations"):
        assert label in text, label
    assert text.endswith("\r")                          # the line is cleared at the end
    quiet = io.StringIO()
    with Progress(quiet):                               # short work: nothing before 1 s
        identify(simulate_step_tests())
    assert quiet.getvalue() == ""


def test_per_channel_structure_wins_on_the_benchmark_and_covers_its_time_constants(plant_d):
    from erakit.benchmark import cooling_entries

    tests = simulate_step_tests(noise="measurement", level=0.02, seed=0)
    ident = identify(tests)
    assert "orders [[1, 1], [2, 2]]" in ident.era.order.reason and "BIC" in ident.era.order.reason
    unc = ident.model.uncertainty
    tau, hw, chans = (np.array(unc["time_constants_s"]), np.array(unc["time_constants_ci95_s"]),
                      unc["time_constant_channels"])
    names_in, names_out = ident.model.inputs, ident.model.outputs
    for (a, j), (_, den) in cooling_entries().items():
        true = np.sort(-1 / np.roots(den).real)
        sel = [i for i, c in enumerate(chans) if c == f"{names_in[j]} -> {names_out[a]}"]
        est = np.sort(tau[sel])
        assert est.size == true.size
        # one seed: within 2.5 half-widths (coverage over 100 seeds is benchmarks/noise_issue.py's)
        assert np.all(np.abs(est - true) <= 2.5 * hw[sel][np.argsort(tau[sel])]), (a, j, est, true)
    shared = identify(tests, structure="shared")
    assert shared.model.n_states == 4 and not any(shared.model.uncertainty["time_constant_channels"])
    assert step_fit(ident.model, plant_d).min() > step_fit(shared.model, plant_d).min()


def test_channel_without_coupling_loses_its_pole():
    from erakit import StateSpaceModel

    # superheat does not see the speed at all
    A = np.diag([np.exp(-1 / 45), np.exp(-1 / 26), np.exp(-1 / 68), np.exp(-1 / 80)])
    B = np.array([[1.0, 0], [1.0, 0], [1.0, 0], [0, 1.0]])
    C = np.array([[-0.12, 0, 0, 0], [0, -1.5, 2.5, 0.27]])
    plant = StateSpaceModel(A, B, C, np.zeros((2, 2)), dt=1.0, inputs=("valve", "speed"),
                            outputs=("superheat", "power"))
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=1, plant=plant)
    ident = identify(tests, structure="channels")
    assert "orders [[1, 0], [2, 1]]" in ident.era.order.reason


def test_structure_is_checked():
    with pytest.raises(ParameterError, match="structure"):
        identify(simulate_step_tests(noise="measurement", level=0.02), structure="diagonal")


def test_fast_pole_beside_a_dead_time_is_flagged():
    # a per-channel model with a pole faster than two samples in speed -> power: with a dead time on
    # power that pole is the dead time having swallowed the start of the response (identify then
    # grows the model again without it); without a dead time it is only a fast pole
    from erakit import StateSpaceModel, analyze_experiment
    from erakit.search import SearchPolicy, absorbed_dead_times
    from erakit.refine import refine

    A = np.diag([0.98, 0.97, 0.95, 0.2])
    B = np.array([[1.0, 0], [0, 1.0], [1.0, 0], [0, 1.0]])
    C = np.array([[0.1, 0.05, 0, 0], [0, 0, 1.0, 0.5]])
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=0, plant=StateSpaceModel(
        A, B, C, np.zeros((2, 2)), dt=1.0, inputs=("valve", "speed"), outputs=("superheat", "power")))
    infos = [analyze_experiment(e) for e in tests]
    for delay, flagged in ((2.0, [(1, 1)]), (0.0, [])):
        m = StateSpaceModel(A, B, C, np.zeros((2, 2)), dt=1.0, output_delay_s=[0.0, delay])
        ref = refine(m, tests, infos, domain="raw", max_nfev=1, covariance=False)
        assert absorbed_dead_times(ref, policy=SearchPolicy()) == flagged


def test_options_are_one_object_checked_once():
    from erakit import IdentifyOptions, SearchPolicy

    opts = IdentifyOptions(order=4, structure="shared")
    ident = identify(simulate_step_tests(noise="measurement", level=0.02, seed=0), opts)
    assert ident.options == opts and ident.model.n_states == 4
    # keyword options are applied on top of an options object
    assert identify(simulate_step_tests(), opts, order=6).options.order == 6
    with pytest.raises(ParameterError, match="unknown identify option.*'ordr'.*the options are method, order"):
        identify(simulate_step_tests(), ordr=6)
    for bad, match in (({"order": 0}, "order must be a positive integer or 'auto'"),
                       ({"order": "six"}, "order must be a positive integer"), ({"rows": 2.5}, "rows"),
                       ({"svd": "fast"}, "svd must be one of"), ({"refine": "yes"}, "refine must be True or False"),
                       ({"policy": {"race_budget": 3}}, "policy must be a SearchPolicy")):
        with pytest.raises(ParameterError, match=match):
            IdentifyOptions(**bad)
    for bad in (0.0, -1.0, float("nan")):   # the fits' slowness bound is its logarithm
        with pytest.raises(ParameterError, match="slowest_mode must be a finite number > 0"):
            SearchPolicy(slowest_mode=bad)
    # the search policy is one of the options: a tighter scan span shows in the reason
    tight = identify(simulate_step_tests(noise="measurement", level=0.02, seed=0), structure="shared",
                     policy=SearchPolicy(scan_span=1))
    assert "refined models of orders 3, 4 compared by BIC" in tight.era.order.reason


@pytest.mark.parametrize("noise", ["white", "coloured"])
def test_a_record_that_starts_mid_sequence_is_identified_as_well_as_one_from_rest(noise):
    # the issue's bar: the step fit against the truth within 2 points of the record that starts at rest
    from erakit import Experiment, analyze_experiment
    from erakit.benchmark import simulate_random_binary_test

    plant = cooling_plant(dt=2.0)
    full = simulate_random_binary_test(seed=2, n_samples=3500, level=0.0)
    rng = np.random.default_rng(5)
    e = rng.standard_normal(full.y.shape) * 0.05 * np.ptp(full.y, axis=0)
    if noise == "coloured":   # first-order low-pass noise, same variance
        from scipy.signal import lfilter
        e = lfilter([np.sqrt(1 - 0.8 ** 2)], [1, -0.8], e, axis=0)
    noisy = Experiment(full.time, full.u, full.y + e, inputs=full.inputs, outputs=full.outputs)
    # cut two samples after an input switch: the plant is mid-transient at the record's first sample
    switch = 500 + int(np.argmax(np.any(np.diff(full.u[500:], axis=0) != 0, axis=1))) + 1
    rest, mid = noisy.part(0, 3000), noisy.part(switch + 2, switch + 2 + 3000)
    # (coloured noise over the rest period can look like drift: the record from rest may take that path too)
    assert not analyze_experiment(mid).at_rest
    fit_rest = step_fit(identify(rest).model, plant).min()
    mid_ident = identify(mid)
    assert mid_ident.refinement.initial_states
    assert step_fit(mid_ident.model, plant).min() >= fit_rest - 2.0
    if noise == "white":
        # the residual tests run from the estimated state: the start a simulation from rest leaves is not
        # read as coloured residuals (it was: Ljung-Box p = 0.0008 on superheat)
        assert mid_ident.residuals.white.all()
        assert not any("not white" in w for w in mid_ident.warnings)



def test_step_tests_on_actuators_that_jitter_are_identified_from_their_rest():
    # the benchmark's step tests with both actuators jittering by 5 % of the step about their level (logged
    # as applied): where the outputs answer the jitter a test is a general record; it rests until the step
    # (its inputs within their jitter), and was read as one that starts mid-excitation (its rest 1 sample,
    # initial states estimated: step fits 68 % and -460 % on these seeds; on such records the truth-started
    # output-error fit itself drops from 94 % to 57 % with the initial states free)
    from erakit import analyze_experiment

    plant = cooling_plant(dt=1.0)
    amps = np.array([2.0, 5.0])
    scale = np.max(np.abs(plant.dc_gain() * amps), axis=1)
    for seed in (1, 3):
        rng = np.random.default_rng(seed)
        records = []
        for j in range(2):
            u = np.tile(plant.u0, (1500, 1))
            u[50:, j] += amps[j]
            u += 0.05 * amps * rng.standard_normal(u.shape)
            y = plant.simulate(u) + 0.02 * scale * rng.standard_normal((1500, 2))
            records.append(Experiment(np.arange(1500.0), u, y, inputs=plant.inputs, outputs=plant.outputs))
        infos = [analyze_experiment(e) for e in records]
        assert "general" in [i.kind for i in infos] and all(i.at_rest and i.start == 50 for i in infos)
        assert step_fit(identify(records).model, plant).min() >= 90.0


def test_step_tests_whose_inputs_are_read_back_noisily_are_fitted_on_their_steps():
    # the benchmark's step tests with both inputs logged by noisy position sensors (5 % of the step; the
    # plant saw clean steps): fitted on the logged inputs, the model was driven by their noise (the errors
    # coloured, a slow mode, initial states estimated for tests from rest: -295 % on this seed); the tests'
    # levels are the inputs, and the summary says so
    plant = cooling_plant(dt=1.0)
    amps = np.array([2.0, 5.0])
    scale = np.max(np.abs(plant.dc_gain() * amps), axis=1)
    rng = np.random.default_rng(1)
    records = []
    for j in range(2):
        u = np.tile(plant.u0, (1500, 1))
        u[50:, j] += amps[j]
        y = plant.simulate(u) + 0.02 * scale * rng.standard_normal((1500, 2))
        records.append(Experiment(np.arange(1500.0), u + 0.05 * amps * rng.standard_normal(u.shape), y,
                                  inputs=plant.inputs, outputs=plant.outputs))
    ident = identify(records)
    assert [i.kind for i in ident.tests] == ["step", "step"]
    assert step_fit(ident.model, plant).min() >= 90.0
    assert "sensor noise the outputs do not answer" in ident.summary()


def test_an_operating_record_beside_step_tests_does_not_cost_them_their_rest():
    # step tests from rest and a random binary record that starts mid-sequence: only the latter's initial
    # state is estimated (every record's was: the step tests' then traded with the slow modes, 4 states and
    # a step fit of 89.0 % on this seed, against 97.3 % from the step tests alone)
    from erakit.benchmark import simulate_random_binary_test

    plant = cooling_plant(dt=1.0)
    steps = simulate_step_tests(noise="measurement", level=0.02, seed=2)
    mid = simulate_random_binary_test(seed=2, n_samples=3000, dt=1.0, level=0.02).part(1000, 2500)
    ident = identify(steps + [mid])
    assert ident.refinement.states_estimated == (False, False, True)
    assert "the initial state of each record that does not start at rest" in ident.summary()
    assert step_fit(ident.model, plant).min() >= step_fit(identify(steps).model, plant).min() - 1.0


def test_an_output_that_responds_to_no_input_gets_no_mode():
    # an ambient temperature logged beside the step tests (white noise about 20 degrees): every channel to it
    # is dropped, the last one too (it kept a mode of 251 +- 1300 s fitted to the noise, a 7th state, and
    # warnings of a step too small and an undetermined DC gain); one warning says what the records show
    plant = cooling_plant(dt=1.0)
    rng = np.random.default_rng(1)
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=1)
    wider = [Experiment(e.time, e.u, np.c_[e.y, 20 + 0.1 * rng.standard_normal(e.n_samples)], inputs=e.inputs,
                        outputs=[*e.outputs, "ambient"], source=e.source) for e in tests]
    ident = identify(wider)
    m = ident.model
    assert m.n_states == identify(tests).model.n_states and not m.C[2].any() and not m.D[2].any()
    sub = StateSpaceModel(m.A, m.B, m.C[:2], m.D[:2], dt=m.dt)
    assert step_fit(sub, plant).min() >= 97.0
    said = [w for w in ident.warnings if "ambient" in w]
    assert len(said) == 1 and "the records show no response of ambient to any input" in said[0]


def test_the_search_never_keeps_a_mode_slower_than_the_record_allows():
    from erakit.benchmark import simulate_random_binary_test

    ident = identify(simulate_random_binary_test(seed=0, n_samples=2010, level=0.05).part(0, 2010))
    longest = 2010 * 2.0
    assert max(ident.model.modes().time_constants_s) <= 10 * longest


def test_progress_in_a_log_is_a_line_every_interval():
    import io

    from erakit._progress import Progress

    buf = io.StringIO()
    with Progress(buf, after=0.0, interval=0.0, lines=True):
        identify(simulate_step_tests(noise="measurement", level=0.02, seed=0))
    text = buf.getvalue()
    assert "\r" not in text and text.count("\n") > 3 and "maximum-likelihood refinement" in text
    assert all(line.startswith("erakit [") for line in text.splitlines())


def test_a_drifting_record_with_detrend_linear():
    from erakit import Experiment
    from erakit.benchmark import simulate_random_binary_test

    plant = cooling_plant(dt=2.0)
    e = simulate_random_binary_test(seed=1)
    drifting = Experiment(e.time, e.u, e.y + np.outer(e.time / e.time[-1], [0.5, 20.0]), inputs=e.inputs,
                          outputs=e.outputs)
    clean = step_fit(identify([e]).model, plant).min()
    linear = identify([drifting], detrend="linear")
    assert "a linear drift per record" in linear.model.provenance["operating_point"]
    assert "operating point: an offset and a linear drift" in linear.summary()
    # the drift is the record's, not the model's: the plant comes out as from the record without it
    assert step_fit(linear.model, plant).min() >= clean - 2.0
    constant = identify([drifting], detrend="constant")
    assert "linear drift" not in constant.model.provenance["operating_point"]
    with pytest.raises(ParameterError, match="detrend must be one of"):
        identify([e], detrend="quadratic")


def test_a_record_taken_in_closed_loop_gets_a_noise_model(tmp_path):
    from erakit.benchmark import cooling_plant, simulate_closed_loop_test
    e = simulate_closed_loop_test(seed=8)
    plant = cooling_plant(dt=2.0)
    ident = identify(e)
    m = ident.model
    # the loop is found, and the plant is fitted with its noise model by prediction error (its order scanned)
    assert ident.refinement.criterion == "prediction-error"
    assert m.noise_gain.shape == (m.n_states, 2) and m.innovations_covariance.shape == (2, 2)
    summary = ident.summary()
    assert "noise model (innovations form, prediction error)" in summary and "prediction-error order scan" in summary
    assert "fitted with the plant by prediction error" in summary
    assert any("loop closed" in w and "prediction error" in w for w in ident.warnings)
    # an order asked for is the order given (the prediction-error order scan is the automatic order's)
    assert identify(e, order=6).model.n_states == 6
    # white noise is the other choice: worse by BIC, and its plant is farther from the truth here
    white = identify(e, noise_model="none")
    assert white.model.noise_gain is None and white.refinement.bic() > ident.refinement.bic()
    assert any("noise_model='innovations'" in w for w in white.warnings)
    # (numpy 2.4.6 / scipy 1.17.1: 75.1 against 57.0 % at the weakest channel; the margin is the channel's)
    assert step_fit(m, plant).min() > step_fit(white.model, plant).min() + 15
    assert load_model(m.save(tmp_path / "m.json")).noise_gain is not None
    with pytest.raises(ParameterError, match="noise_model must be one of"):
        identify(e, noise_model="arma")


def test_a_weak_drift_in_a_closed_loop_record_is_weighed_by_prediction_error():
    # the white-noise fit of this closed-loop record takes a drift for 0.7 % of its residual variance (the
    # disturbance the loop leaves, coloured by the plant); kept into the prediction-error fit, the weakest
    # step fit was -10.7 %. Fitted both ways by prediction error, the noise model explains it: BIC prefers
    # no drift, and the weakest channel fits 62.5 % (numpy 2.4.6 / scipy 1.17.1)
    from erakit.benchmark import cooling_plant, simulate_closed_loop_test
    ident = identify(simulate_closed_loop_test(seed=3))
    said = ident.model.provenance["operating_point"]
    assert "linear drift" not in said and "is the noise model's (prediction error: BIC" in said
    assert ident.refinement.criterion == "prediction-error"
    assert step_fit(ident.model, cooling_plant(dt=2.0)).min() > 40.0


def test_open_loop_records_keep_the_output_error_plant_and_gain_its_noise_model(monkeypatch):
    from scipy.signal import lfilter

    from erakit.benchmark import simulate_random_binary_test
    e = simulate_random_binary_test(level=0.0, seed=3, n_samples=1500)
    rng = np.random.default_rng(3)
    # coloured sensor noise (a first-order low pass), about 3 % of each output's swing
    noise = lfilter([1.0], [1.0, -0.9], rng.standard_normal(e.y.shape), axis=0) * 0.03 * np.ptp(e.y, axis=0) / 2.3
    e = Experiment(e.time, e.u, e.y + noise, inputs=e.inputs, outputs=e.outputs)
    # where the records' left-out part prefers the output-error plant to the whitened one (as on
    # measured records with a nonlinearity; here made so: the test is of that branch)
    monkeypatch.setattr(sys.modules["erakit.identify"], "_holdout", lambda *a: (False, a[-1]))
    auto, white = identify(e), identify(e, noise_model="none")
    # the plant is the output-error one (consistent in open loop, and it simulates best) ...
    assert auto.refinement.criterion == "output-error"
    np.testing.assert_array_equal(auto.model.A, white.model.A)
    np.testing.assert_array_equal(auto.model.C, white.model.C)
    # ... with its own noise model beside it, which whitens the errors: the innovations are smaller
    # than the simulation errors (a 0.9 low pass leaves about 1/sqrt(1 - 0.81) = 2.3 x less)
    assert auto.model.noise_gain is not None and white.model.noise_gain is None
    innov = np.sqrt(np.diag(auto.model.innovations_covariance))
    assert np.all(innov < 0.7 * auto.refinement.residual_rms)
    assert "gain K fitted by prediction error for the output-error plant" in auto.summary()


def test_units_do_not_change_the_order_or_the_fit():
    # outputs 12 orders of magnitude apart (uPa-like beside MW-like): the weak one's modes survive
    truth = cooling_plant(dt=1.0)
    for scale in ([1e-6, 1e6], [1e3, 1e-3]):
        S = np.array(scale)
        tests = [Experiment(e.time, e.u, e.y * S, inputs=e.inputs, outputs=e.outputs, source=e.source)
                 for e in simulate_step_tests()]
        m = identify(tests).model
        back = m.replace(C=m.C / S[:, None], D=m.D / S[:, None], y0=m.y0 / S)
        assert m.n_states == 6 and step_fit(back, truth).min() > 99.9


def test_a_pulse_too_weak_for_the_noise_is_warned_about_with_its_gain_interval():
    from erakit.benchmark import simulate_impulse_tests

    ident = identify(simulate_impulse_tests(noise="measurement", level=0.05, seed=1))
    said = [w for w in ident.warnings if w.startswith("the DC gain speed -> power is")]
    assert said and "the pulse is too short or too weak for the noise" in said[0]
    unc = ident.model.uncertainty
    assert f"+- {unc['dc_gain_ci95'][1][1]:.2g}" in said[0]
    quiet = identify(simulate_impulse_tests(noise="measurement", level=0.005, seed=1))
    assert not any(w.startswith("the DC gain") for w in quiet.warnings)


def _process_steps(rng, *, settling=False, drift=0.0, n=1200):
    """Step tests (one per input, at t = 100 s, 2 % noise) of a 3-state 2x2 process plant; ``settling``:
    the plant still relaxes from an earlier move when the record starts; ``drift``: a sensor drift over
    each record."""
    plant = StateSpaceModel(np.diag(np.exp(-1 / np.array([25, 60.0, 12.0]))), [[1, 0], [0, 1], [0.5, -0.5]],
                            [[0.1, 0, 0.2], [0, 0.05, 0.1]], np.zeros((2, 2)), dt=1.0)
    tests = []
    for j in range(2):
        u = np.zeros((n + 300, 2))
        if settling:
            u[:300, j] = -1.0
        u[400:, j] = 1.0
        y = plant.simulate(u)[300:] + 2.0 + 0.02 * np.abs(plant.dc_gain()).max(axis=1) * rng.standard_normal((n, 2))
        tests.append(Experiment(np.arange(n) * 1.0, u[300:], y + np.linspace(0, drift, n)[:, None]))
    return tests, plant


@pytest.mark.parametrize("case", ["settling", "drift"])
def test_step_tests_that_do_not_start_at_rest_or_drift_get_initial_states_or_a_drift(case):
    # from rest, a model of these tests spends a slow mode on the unsettled start or the drift (settling:
    # step fit -197 %; a drift of 0.2: -94 %, its slow mode known within a factor of 3 at best); the fits
    # with each record's initial state and with a drift per record compete, the one without such a mode kept
    tests, plant = _process_steps(np.random.default_rng(104), settling=case == "settling",
                                  drift=0.2 if case == "drift" else 0.0)
    ident = identify(tests)
    said = ident.model.provenance["operating_point"]
    assert ("initial state" in said) if case == "settling" else ("linear drift" in said)
    # the weakest channel (valve -> power here, its gain a fifth of the other's) decides; 6 seeds of each
    # case gave medians of 82 % (settling) and 92 % (drift)
    assert step_fit(ident.model, plant).min() > (60.0 if case == "settling" else 80.0)
    if case == "drift":
        # detrend="constant" says the records do not drift: no drift competes (it did, and won, before)
        held = identify(tests, detrend="constant").model.provenance["operating_point"]
        assert "linear drift" not in held and "detrend constant" in held
    # tests from rest without a drift take neither (the benchmark's path)
    clean, _ = _process_steps(np.random.default_rng(104))
    assert "competed" not in identify(clean).model.provenance["operating_point"]


def test_step_tests_under_a_slow_disturbance_are_fitted_with_its_autoregression():
    # AR(0.9) noise on both outputs (a room temperature wandering: 1.2 K and 7 W about the step
    # responses of 11 K and 68-110 W). A white-noise fit weighs the disturbance as dynamics and its BIC
    # counts every correlated sample: -280 % (a channel dropped). The autoregression, re-estimated on the
    # whitened fit (Clarke's iteration), gives 59-62 % on 3 seeds; the truth, fitted with its noise
    # model, about 65 %
    from scipy.signal import lfilter
    truth = cooling_plant(dt=1.0)
    rng = np.random.default_rng(50)
    tests = [Experiment(e.time, e.u, e.y + lfilter([1.0], [1, -0.9], rng.normal(size=e.y.shape), axis=0)
                        * 0.3 * np.array([1.2, 7.0]), inputs=e.inputs, outputs=e.outputs)
             for e in simulate_step_tests(noise="none")]
    ident = identify(tests)
    white = identify(tests, noise_model="none")
    ar = ident.model.provenance["noise_autoregression"]
    assert [len(c) for c in ar] == [2, 2] and all(abs(c[1] + 0.9) < 0.05 for c in ar)
    assert "autoregression" in ident.summary() and "noise_autoregression" not in white.model.provenance
    fit, fit_white = step_fit(ident.model, truth, duration_s=300.0).min(), step_fit(white.model, truth, duration_s=300.0).min()
    assert fit > 50.0 and fit > fit_white + 50.0
    # the residual tests see the innovations the fit took them for
    assert ident.residuals.white.all() and not white.residuals.white.all()
    # the disturbance's wander is not read as an unsettled plant or a record too short: the drift checks
    # allow for how far the fitted noise reaches (the white-noise fit's warnings ask for both)
    for advice in ("record longer", "wait longer"):
        assert not any(advice in w for w in ident.warnings) and any(advice in w for w in white.warnings)


def test_whitening_rounds_end_where_the_whitened_fits_own_errors_are_white(monkeypatch):
    # a round whose re-estimated autoregression is empty on every output: the noise is white by the whitened
    # fit's own errors, and a search without a noise model would be the white-noise search again (a 4x4
    # record of 6,400 samples under white noise ran two such searches, 10 s of 37). The rounds end there
    # and the white-noise fit stays
    from scipy.signal import lfilter
    mod = sys.modules["erakit.identify"]
    rng = np.random.default_rng(50)
    tests = [Experiment(e.time, e.u, e.y + lfilter([1.0], [1, -0.9], rng.normal(size=e.y.shape), axis=0)
                        * 0.3 * np.array([1.2, 7.0]), inputs=e.inputs, outputs=e.outputs)
             for e in simulate_step_tests(noise="none")]
    real_ar, calls, searches = mod.noise_autoregression, [], []
    real_select = mod._select

    def ar(errors, **kw):
        calls.append(1)
        got = real_ar(errors, **kw)
        # the first estimate (the white-noise fit's errors) as it is; the round's re-estimate white
        return got if len(calls) == 1 else ([np.ones(1) for _ in got[0]], *got[1:])

    def select(problem, *a, **kw):
        searches.append(problem.whitening is not None)
        return real_select(problem, *a, **kw)
    monkeypatch.setattr(mod, "noise_autoregression", ar)
    monkeypatch.setattr(mod, "_select", select)
    ident = identify(tests)
    # the white-noise search, the whitened one, and no more: the re-estimate ended the rounds
    assert len(calls) == 2 and searches.count(True) == 1
    assert "noise_autoregression" not in ident.model.provenance


def test_a_slow_start_is_not_taken_for_a_dead_time():
    # two lags (30 s and 10 s), no dead time, 1 % noise: the step response starts slowly, the dead-time
    # estimate read 6 s here and a third state fitted it; the orders are scanned once more without dead
    # times, and the likelihood keeps the plant's own structure
    from scipy.signal import cont2discrete, tf2ss

    from erakit.data import Records
    from erakit.refine import FitProblem
    Ad, Bd, Cd, Dd, _ = cont2discrete(tf2ss([1.0], np.polymul([30, 1], [10, 1])), 1.0, method="zoh")
    plant = StateSpaceModel(Ad, Bd, Cd, Dd, dt=1.0)
    rng = np.random.default_rng(3)       # seeds 0 and 3-5 read 2-6 s; 0 and 3 spent a third state on them
    u = np.where(np.arange(600) >= 30, 1.0, 0.0)[:, None]
    tests = [Experiment(np.arange(600.0), u, plant.simulate(u) + 0.01 * rng.standard_normal((600, 1)))]
    ident = identify(tests)
    assert not ident.model.output_delay.any() and not ident.model.input_delay.any()
    assert ident.model.n_states == 2
    truth = FitProblem(Records.analyze(tests), "raw").fit(plant)
    assert ident.refinement.bic() <= truth.bic() + 1e-6 * abs(truth.bic())
    # a true dead time stays (the cooling benchmark's 7 s and 3 s sensor delays, found exactly)
    delayed = identify(simulate_step_tests(noise="measurement", level=0.02, seed=0, output_delay_s=(7.0, 3.0)))
    assert delayed.model.output_delay_s.tolist() == [7.0, 3.0]


def test_coloured_noise_on_an_operating_record_is_modelled_and_the_records_last_part_confirms_it():
    # a 3-state plant under random binary inputs about an operating point, with a slow disturbance
    # (AR(1), pole 0.95); the white-noise likelihood counts each correlated sample as evidence and
    # spends states on the disturbance (8 states here, its step fit -40 %)
    from scipy.signal import lfilter

    from erakit.validation import compare
    rng = np.random.default_rng(2)
    A = np.diag([0.97, 0.9, 0.7])
    truth = StateSpaceModel(A, rng.normal(size=(3, 2)), rng.normal(size=(2, 3)), np.zeros((2, 2)), dt=1.0,
                            u0=[50.0, 50.0], y0=[300.0, 300.0])
    n = 4000
    u = 50 + 5 * np.repeat(rng.choice([-1.0, 1.0], size=(n // 12 + 1, 2)), 12, axis=0)[:n]
    y = truth.simulate(u)
    y = y + lfilter([1], [1, -0.95], rng.normal(size=y.shape), axis=0) * 0.03 * np.std(y, axis=0)
    train, val = Experiment(np.arange(n) * 1.0, u, y).split(2 / 3)
    auto, white = identify(train), identify(train, noise_model="none")
    assert "noise_autoregression" in auto.model.provenance and "noise_autoregression" not in white.model.provenance
    # the noise model takes the disturbance: the plant's own order, a step response within 10 %
    assert auto.model.n_states == 3 < white.model.n_states
    fit_auto, fit_white = step_fit(auto.model, truth, duration_s=200.0).min(), step_fit(white.model, truth,
                                                                                          duration_s=200.0).min()
    assert fit_auto > 40.0 and fit_auto > fit_white + 50.0
    # held-out data agree (within 1 point of the true plant's own fit, which the noise limits)
    assert compare(auto.model, val).fit.min() > compare(truth, val).fit.min() - 1.0
    summary = auto.summary()
    assert "coloured: an autoregression per output" in summary and "left out of both fits" in summary


def test_a_record_too_short_to_leave_a_part_out_lets_the_likelihood_choose_the_noise_model():
    # 133 samples of 5 inputs and 3 outputs under an AR(0.9) disturbance: refitted on the first two thirds
    # (about 6 residuals per parameter) the hold-out's fits scatter more than the two structures differ, and
    # it kept the white-noise fit (6 states, step fit -351 %); the whitened fit, far lower by BIC, stays
    from scipy.signal import lfilter

    from erakit.validation import compare
    rng = np.random.default_rng(5)
    truth = StateSpaceModel(np.diag([0.95, 0.85, 0.6]), rng.normal(size=(3, 5)) * 0.5, rng.normal(size=(3, 3)),
                            np.zeros((3, 5)), dt=1.0)
    n = 200
    u = np.repeat(rng.choice([-1.0, 1.0], size=(n // 3 + 1, 5)), 3, axis=0)[:n]
    y = truth.simulate(u)
    y = y + lfilter([1], [1, -0.9], rng.normal(size=y.shape), axis=0) * 0.05 * np.std(y, axis=0)
    train, val = Experiment(np.arange(n) * 1.0, u, y).split(2 / 3)
    auto, white = identify(train), identify(train, noise_model="none")
    assert "noise_autoregression" in auto.model.provenance and auto.model.n_states == 3 < white.model.n_states
    assert "too short to leave a part out" in auto.summary()
    assert step_fit(auto.model, truth, duration_s=100.0).min() > step_fit(white.model, truth,
                                                                          duration_s=100.0).min() + 100.0
    assert compare(auto.model, val).fit.min() > compare(white.model, val).fit.min() - 1.0


def test_an_integrating_plant_keeps_its_integrator_and_is_told_so():
    # a level (an integrator) behind a lag under random binary inputs: a mode slower than the record
    # was refused as "fitting a drift", and the search spent 6 to 12 states approximating it (validation
    # 41-89 % against the plant's 97 %, step fits -133..36 %). Its forced response moves the output by
    # many residual levels: it is kept, and the summary says what the record cannot tell
    from erakit.validation import compare
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        plant = StateSpaceModel(np.diag([1.0, np.exp(-1 / 8)]), [[0.05], [0.3]], [[1.0, 1.0]], [[0.0]], dt=1.0)
        n = 3000
        u = np.repeat(rng.choice([-1.0, 1.0], size=(n // 20 + 1, 1)), 20, axis=0)[:n]
        y = plant.simulate(u)
        y = y + 0.02 * np.std(y) * rng.normal(size=y.shape)
        train, val = Experiment(np.arange(n) * 1.0, u, y).split(2 / 3)
        ident = identify(train)
        assert ident.model.n_states <= 4
        assert compare(ident.model, val).fit[0] > compare(plant, val).fit[0] - 0.5
        assert step_fit(ident.model, plant, duration_s=200.0).min() > 99.0
        # operating records are not told of a test's steady state; what their slow modes leave open is said
        assert not any("after the test" in w for w in ident.warnings)
        assert any("integrate the inputs" in w or "the DC gains extrapolate" in w for w in ident.warnings)


def test_a_sampling_zero_is_not_read_as_non_minimum_phase():
    # three lags in series sampled at 1 s: the sampled plant has zeros near -3.4 and -0.25 (sampling zeros
    # of a response that starts with t^2), outside the unit circle but not a right-half-plane zero: its
    # step response never moves the wrong way, and no warning sends the user to the order or dead times
    import scipy.signal as sig

    from erakit import StateSpaceModel
    from erakit.models import nonminimum_phase_zeros
    A, B, C, D = sig.tf2ss([1.0], np.polymul(np.polymul([20.0, 1.0], [10.0, 1.0]), [5.0, 1.0]))
    plant = StateSpaceModel(A, B, C, D, dt=0.0).c2d(1.0)
    z = plant.zeros()
    assert np.any((np.abs(z) > 1) & (z.real < 0)) and plant.is_minimum_phase()
    assert np.all(np.diff(plant.step_response(200)[:, 0, 0]) >= -1e-12)
    assert not any("non-minimum phase" in w for w in _warnings_of([_siso_step(plant)]))
    # a right-half-plane zero s = 1/10 maps to z = e^(0.1) and is kept (its test above warns)
    assert nonminimum_phase_zeros([np.exp(0.1), -3.4, 0.5, 20.0], discrete=True).tolist() == [np.exp(0.1)]
    assert nonminimum_phase_zeros([0.1 + 1j, -2.0], discrete=False).tolist() == [0.1 + 1j]


def _step_test(num, den, seed, output_delay_s=0.0, n=600):
    from scipy.signal import cont2discrete, tf2ss
    Ad, Bd, Cd, Dd, _ = cont2discrete(tf2ss(num, den), 1.0, method="zoh")
    plant = StateSpaceModel(Ad, Bd, Cd, Dd, dt=1.0, output_delay_s=[output_delay_s])
    u = np.where(np.arange(n) >= 30, 1.0, 0.0)[:, None]
    y = plant.simulate(u) + 0.01 * np.random.default_rng(seed).standard_normal((n, 1))
    return plant, [Experiment(np.arange(float(n)), u, y)]


def test_slow_starts_with_and_without_a_dead_time_end_at_the_plants_structure():
    # a lightly damped pair (zeta 0.1, 10 s) starts slowly: read as a dead time, the order was chosen with
    # it (3 states, BIC 12 above the plant's own structure), and the walk then took the dead time away:
    # the orders are scanned again without dead times wherever the first scan had them
    from erakit.data import Records
    from erakit.refine import FitProblem
    plant, tests = _step_test([1.0], [100.0, 2.0, 1.0], seed=0)
    ident = identify(tests)
    truth = FitProblem(Records.analyze(tests), "raw").fit(plant)
    assert ident.model.n_states == 2 and not ident.model.has_delays
    assert ident.refinement.bic() <= truth.bic() + 1e-6 * abs(truth.bic())
    # two lags behind a 4 s dead time: the scan without dead times wins at 2 states, and from there the
    # dead time shows over several samples (the first alone gains 5.6, below the test's 6.63): walked
    # from zero, the model gets it back (3 s here; BIC within 0.1 of the plant's own structure, 9.8
    # above it without)
    plant, tests = _step_test([1.0], np.polymul([30.0, 1.0], [10.0, 1.0]), seed=2, output_delay_s=4.0)
    ident = identify(tests)
    truth = FitProblem(Records.analyze(tests), "raw").fit(plant)
    assert ident.model.n_states == 2 and 2 <= ident.model.output_delay[0] <= 5
    assert ident.refinement.bic() <= truth.bic() + 0.1


def test_a_fast_mode_beside_a_dead_time_is_taken_for_the_sample_it_stands_for():
    # a first-order plant behind 12 s of dead time: ERA and the fits spent a fast mode on the start (2
    # states, the dead time 13 s, BIC 13 above the plant's own structure), and the walk at that order
    # found nothing better; the model without the mode, refitted and walked, is the plant's
    from erakit.data import Records
    from erakit.refine import FitProblem
    plant, tests = _step_test([1.5], [60.0, 1.0], seed=2, output_delay_s=12.0, n=800)
    ident = identify(tests)
    truth = FitProblem(Records.analyze(tests), "raw").fit(plant)
    assert ident.model.n_states == 1 and ident.model.output_delay.tolist() == [12]
    assert ident.refinement.bic() <= truth.bic() + 1e-6 * abs(truth.bic())
    # two lags behind 25 s: the dead time read 29 s and a mode of a fraction of a second came with it (seed
    # 2: 3 states, BIC 17 above the plant's structure), or 28 s and one of 5.7 s, within the dead time
    # (seed 0: BIC 11 above); without the mode the walk goes down the slow start
    for seed, tol in ((2, 0.01), (0, 1.5)):
        plant, tests = _step_test([2.0], np.polymul([40.0, 1.0], [15.0, 1.0]), seed=seed, output_delay_s=25.0, n=800)
        ident = identify(tests)
        truth = FitProblem(Records.analyze(tests), "raw").fit(plant)
        assert ident.model.n_states == 2 and abs(ident.model.output_delay[0] - 25) <= 3
        assert ident.refinement.bic() <= truth.bic() + tol


def test_step_tests_read_in_coarse_steps_are_identified_as_the_data_allow():
    """Outputs rounded to 30 steps over their range, the noise below that (a slow response reads in single
    steps, a settled output holds one value, so every noise level measured from the changes is zero): the
    records are identified, not refused as spikes; ERA's noise floor counts the rounding the settled tails
    do not show (without it 75 singular values stood above it and the search began at 40 states); the step
    fit is within 2 points of the output-error fit started from the true plant on the same records, and the
    warnings name the resolution."""
    from erakit.data import Records
    from erakit.refine import FitProblem

    tests = simulate_step_tests(noise="measurement", level=0.005, seed=2, operating_point=([40.0, 50.0], [8.0, 3000.0]))
    step = np.max([np.ptp(e.y, axis=0) for e in tests], axis=0) / 30
    rounded = [Experiment(e.time, e.u, np.round(e.y / step) * step, inputs=e.inputs, outputs=e.outputs,
                          source=e.source) for e in tests]
    ident = identify(rounded)
    truth = cooling_plant(dt=1.0)
    yardstick = FitProblem(Records.analyze(rounded), "raw").fit(truth, budget=100).model
    assert ident.model.n_states <= 8
    assert step_fit(ident.model, truth).min() >= step_fit(yardstick, truth).min() - 2.0
    said = " ".join(ident.warnings)
    assert f"superheat reads in steps of {step[0]:.3g}" in said and f"power reads in steps of {step[1]:.3g}" in said
    assert "or a settled reading in steps of" in said
