import numpy as np
import pytest

from erakit import (
    DataError,
    ExcitationError,
    Experiment,
    analyze_experiment,
    load_csv,
    load_recording,
)


def write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "time,valve,speed,superheat,power\n" + "\n".join(
    f"{k},{40 + 2 * (k >= 5)},{55},{8 - 0.1 * max(0, k - 5)},{1500 + 3 * max(0, k - 5)}" for k in range(60))


def test_load_good_csv(tmp_path):
    e = load_csv(write(tmp_path, GOOD), inputs=["valve", "speed"], outputs=["superheat", "power"])
    assert e.u.shape == (60, 2) and e.y.shape == (60, 2) and e.dt == 1.0
    assert e.inputs == ("valve", "speed")


@pytest.mark.parametrize("text,match", [
    (GOOD.replace("superheat", "superheatt"), r"no column named 'superheat'.*did you mean 'superheatt'"),
    (GOOD.replace("time", "timestamp", 1),
     r"no column named 'time'.*did you mean 'timestamp'\? \(name the time column with --time NAME, or time=NAME\)"),
    (GOOD.replace("\n3,", "\n3.7,", 1), r"sampling interval varies by up to 70 % \(0.3 s from row 5"),
    (GOOD.replace("\n3,", "\n1,", 1), "not strictly increasing"),
    (GOOD.replace(",1500\n", ",nan\n", 1), r"1 row\(s\) from row 2 \(t=0 s\) with empty cells.*without gaps it is split at"),
    (GOOD.replace(",1500\n", ",abc\n", 1), "row 2, column 'power' has a non-numeric value 'abc'"),
    (GOOD.replace("\n4,40,55,8.0,1500", "\n4,,55,8.0,1500", 1).replace("\n5,42,", "\n5,,", 1),
     r"no usable segment between its gaps \(the longest has 54 sample\(s\), 20 are needed, with an input moving\)"),
    (GOOD.replace("\n30,42,55,5.5,1575", "\n30,42,55,5.5", 1), "row 32 has 4 fields but the header has 5"),
    (GOOD.replace("\n30,42,55,5.5,1575", "\n30,42,55,5,5,1575", 1), "row 32 has 6 fields.*decimal comma"),
    ("time,valve,speed,superheat,power\n0,40,55,8,1500\n", "1 sample"),
    ("time,valve,speed,superheat,power\n", "no data rows"),
    ("", "empty"),
])
def test_bad_csv(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        load_csv(write(tmp_path, text), inputs=["valve", "speed"], outputs=["superheat", "power"])


def test_an_empty_cell_on_a_step_test_is_bridged(tmp_path):
    """One superheat cell empty while the valve holds: one record, that sample's outputs not measured (their
    fill-in the straight line between its neighbours), said once (load_csv refused the record until this
    session: "this needs one gap-free record")."""
    p = write(tmp_path, GOOD.replace("\n30,42,55,5.5,", "\n30,42,55,,", 1))
    e = load_csv(p, inputs=["valve", "speed"], outputs=["superheat", "power"])
    assert e.n_samples == 60 and np.flatnonzero(e.missing).tolist() == [30]
    np.testing.assert_allclose(e.y[30], [5.5, 1575.0])
    rec = load_recording(p, inputs=["valve", "speed"], outputs=["superheat", "power"])
    assert rec.whole and rec.left_out == rec.warnings and len(rec.warnings) == 1
    assert "a gap after row 31 (t=29 s) until row 33 (t=31 s)" in rec.warnings[0] and "bridged" in rec.warnings[0]


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        load_csv(tmp_path / "nope.csv", inputs=["a"], outputs=["b"])


def test_column_named_twice(tmp_path):
    with pytest.raises(DataError, match="more than once"):
        load_csv(write(tmp_path, GOOD), inputs=["valve"], outputs=["valve"])


def test_step_impulse_and_general_are_recognised():
    t = np.arange(200.0)
    step = np.where(t >= 30, 42.0, 40.0)
    y = np.random.default_rng(0).normal(size=(200, 1))  # a live sensor
    info = analyze_experiment(Experiment(t, np.c_[step, np.full(200, 55.0)], y))
    assert (info.kind, info.start, info.moving_inputs) == ("step", 30, (0,))
    assert info.amplitude[0] == pytest.approx(2.0) and info.u0[1] == pytest.approx(55.0)
    pulse = np.zeros(200)
    pulse[30:32] = 3.0
    info = analyze_experiment(Experiment(t, pulse, y))
    assert info.kind == "impulse" and info.amplitude[0] == pytest.approx(6.0)
    both = np.c_[step, np.where(t >= 100, 60.0, 55.0)]
    assert analyze_experiment(Experiment(t, both, y)).kind == "general"
    prbs = np.sign(np.sin(t / 7.0)) + 40
    assert analyze_experiment(Experiment(t, prbs, y)).kind == "general"


def test_operating_point_is_rest_mean():
    t = np.arange(100.0)
    u = np.where(t >= 20, 1.0, 0.0)
    y = np.r_[np.full(20, 5.0) + np.tile([0.1, -0.1], 10), np.full(80, 7.0)]
    info = analyze_experiment(Experiment(t, u, y))
    assert info.y0[0] == pytest.approx(5.0, abs=1e-12)


def test_no_excitation():
    t = np.arange(50.0)
    with pytest.raises(ExcitationError, match="no input moves"):
        analyze_experiment(Experiment(t, np.ones(50), np.zeros(50), inputs=["valve"]))


def test_noisy_input_step_is_still_a_step():
    rng = np.random.default_rng(0)
    t = np.arange(300.0)
    u = np.where(t >= 50, 2.0, 0.0) + 0.01 * rng.standard_normal(300)
    info = analyze_experiment(Experiment(t, u, rng.standard_normal(300)))
    assert info.kind == "step" and abs(info.start - 50) <= 1 and info.amplitude[0] == pytest.approx(2.0, abs=0.01)


def test_csv_round_trip(tmp_path):
    t = np.arange(10.0) * 0.5
    e = Experiment(t, np.c_[t], np.c_[2 * t], inputs=["a"], outputs=["b"])
    back = load_csv(e.to_csv(tmp_path / "r.csv"), inputs=["a"], outputs=["b"])
    np.testing.assert_allclose(back.y, e.y) and np.testing.assert_allclose(back.time, t)
    assert back.dt == 0.5


def test_a_frozen_sensor_is_refused_with_where_it_froze():
    from erakit import DataError, analyze_experiment
    from erakit.benchmark import simulate_step_tests

    e = simulate_step_tests(noise="measurement", level=0.02, seed=1)[0]
    y = e.y.copy()
    y[900:, 0] = y[900, 0]
    frozen = type(e)(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="stuck")
    with pytest.raises(DataError, match=r"'superheat' is frozen .* t = 900 s"):
        analyze_experiment(frozen)
    analyze_experiment(e)  # the same record, live


def test_clean_records_at_rest_and_converged_are_not_frozen():
    from erakit import analyze_experiment
    from erakit.benchmark import simulate_step_tests

    for e in simulate_step_tests(n_samples=3000, step_time_s=200.0):  # long rest, fully converged tail
        assert analyze_experiment(e).kind == "step"


def test_an_input_moving_at_every_sample_is_an_excitation_not_noise():
    # its sample-to-sample changes are the signal: no rest to measure a noise on (exchanger-like)
    rng = np.random.default_rng(3)
    t = np.arange(400.0)
    u = np.r_[np.full(60, 0.3), 0.3 + 0.1 * rng.standard_normal(340)]
    info = analyze_experiment(Experiment(t, u, np.cumsum(u)[:, None]))
    assert info.kind == "general" and info.start == 60 and info.moving_inputs == (0,)
    # a filtered (low-frequency) excitation beside a step also moves; white sensor noise does not
    slow = np.convolve(rng.standard_normal(460), np.ones(60) / 60, mode="valid")[:400] + 55
    step = np.where(t >= 100, 42.0, 40.0)
    live = rng.standard_normal(400)  # a live sensor
    assert analyze_experiment(Experiment(t, np.c_[step, slow], live)).moving_inputs == (0, 1)
    noisy = 55 + 0.01 * rng.standard_normal(400)
    info = analyze_experiment(Experiment(t, np.c_[step, noisy], live))
    assert info.kind == "step" and info.moving_inputs == (0,)


def test_white_inputs_all_move_whichever_strays_past_its_tolerance():
    # five filtered-noise inputs (a short operating record, powerplant-like): a white signal strays past 5
    # of its sample-to-sample stds now and then, and the old check read the inputs that did as steps and
    # the others, beside them, as sensor noise ("u3 never moves": refused)
    from scipy.signal import lfilter

    for seed in range(4):
        rng = np.random.default_rng(seed)
        u = lfilter([1.0], [1.0, -0.5], rng.standard_normal((200, 5)), axis=0)
        y = lfilter([0.3], [1.0, -0.8], u @ rng.standard_normal((5, 3)), axis=0) + 0.01 * rng.standard_normal((200, 3))
        info = analyze_experiment(Experiment(np.arange(200.0), u, y))
        assert info.kind == "general" and info.moving_inputs == (0, 1, 2, 3, 4)


def test_a_white_dither_beside_a_step_moves_where_the_outputs_answer_it():
    # a step on one input and a white dither on the other: the outputs' response to the dither tells it
    # from a held input's sensor noise (which leaves the record a step test)
    from erakit.benchmark import cooling_plant

    plant, rng, t = cooling_plant(dt=1.0), np.random.default_rng(0), np.arange(800.0)
    u = np.zeros((800, 2))
    u[200:, 0] = 1.0
    for seed in range(3):
        wiggle = 0.03 * np.random.default_rng(seed).standard_normal(800)
        dithered = np.c_[u[:, 0], wiggle]
        y = plant.simulate(dithered, deviation=True) + 0.01 * rng.standard_normal((800, 2))
        info = analyze_experiment(Experiment(t, dithered + [40, 55], y + [8, 3000]))
        assert (info.kind, info.moving_inputs) == ("general", (0, 1))
        # the inputs hold within the dither until the step: a record that may start at rest (identify weighs
        # that against an initial state estimated), its rest the samples before the step (it was 1 sample)
        assert info.at_rest and info.start == 200
        np.testing.assert_allclose(info.u0, [40.0, 55.0 + wiggle[:200].mean()])
        y = plant.simulate(u, deviation=True) + 0.01 * rng.standard_normal((800, 2))   # the same wiggle, unseen
        info = analyze_experiment(Experiment(t, dithered + [40, 55], y + [8, 3000]))
        assert (info.kind, info.moving_inputs, info.start) == ("step", (0,), 200)


def test_step_tests_whose_held_inputs_are_logged_with_sensor_noise_stay_step_tests():
    # the benchmark's step tests with both inputs' sensors noisy (0.02 and 0.05: a valve position and a
    # speed read back): a noisy held input strays past 5 of its noise levels from its first sample now and
    # then, and was read as moving (4 of these 16 records general); the outputs do not answer that noise
    from erakit.benchmark import simulate_step_tests

    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        for k, e in enumerate(simulate_step_tests(noise="measurement", level=0.02, seed=seed)):
            noisy = Experiment(e.time, e.u + rng.normal(size=e.u.shape) * [0.02, 0.05], e.y)
            info = analyze_experiment(noisy)
            assert (info.kind, info.moving_inputs, info.start) == ("step", (k,), 50)


def test_a_test_applies_its_levels_where_its_inputs_are_read_back_noisily():
    # a step or pulse test's held inputs are its levels (their sensor noise drives nothing); a commanded
    # input is used as logged, the same array, and so is a general record's
    from erakit.benchmark import simulate_impulse_tests, simulate_random_binary_test, simulate_step_tests
    from erakit.data import Records

    rng = np.random.default_rng(100)    # the sensor noise of the test above: a step test on every seed
    e = simulate_step_tests(noise="measurement", level=0.02)[0]
    info = analyze_experiment(e)
    assert info.applied_inputs(e) is e.u and "sensor noise" not in info.describe(e)
    noisy = Experiment(e.time, e.u + rng.normal(size=e.u.shape) * [0.02, 0.05], e.y, inputs=e.inputs)
    info = analyze_experiment(noisy)
    applied = info.applied_inputs(noisy)
    np.testing.assert_allclose(applied[:50], np.tile(info.u0, (50, 1)))
    np.testing.assert_allclose(applied[50:], np.tile(info.u0 + [info.amplitude[0], 0.0], (len(e.time) - 50, 1)))
    assert abs(info.amplitude[0] - 2.0) < 0.01 and "std valve 0.02" in info.describe(noisy)
    # a pulse: its samples as logged, the rest level elsewhere
    p = simulate_impulse_tests(noise="measurement", level=0.02)[0]
    noisy = Experiment(p.time, p.u + rng.normal(size=p.u.shape) * 0.01, p.y)
    info = analyze_experiment(noisy)
    applied = info.applied_inputs(noisy)
    pulse = slice(info.start, info.start + info.span)
    assert info.kind == "impulse" and info.span >= 1
    np.testing.assert_array_equal(applied[pulse, 0], noisy.u[pulse, 0])
    outside = np.ones(len(p.time), bool)
    outside[pulse] = False
    np.testing.assert_allclose(applied[outside], np.tile(info.u0, (outside.sum(), 1)))
    records = Records.analyze([noisy, e])
    assert records.applied().experiments[1] is e
    np.testing.assert_array_equal(records.input_deviations()[0], applied - info.u0)
    general = simulate_random_binary_test()
    assert analyze_experiment(general).applied_inputs(general) is general.u


def test_an_input_a_loop_moves_at_every_sample_is_no_pulse_test():
    # a ball on a beam held by a PD loop (a double integrator; the beam's angle, the loop's output, is the
    # input): its set-point kicks stand out of its sample-to-sample changes like a pulse, but its variations
    # between them drive the ball, and the record is no pulse test (it was read as one at t = 30 s)
    rng = np.random.default_rng(1)
    x, ref, prev, u, y = np.zeros(2), 0.0, 0.0, np.zeros(666), np.zeros(666)
    for k in range(666):
        ref = rng.uniform(-1, 1) if k % 100 == 0 else ref
        y[k] = x[0] + 0.01 * rng.normal()
        u[k] = -2.0 * (y[k] - ref) - 30.0 * (y[k] - prev) + 0.2 * rng.normal()
        prev = y[k]
        x = np.array([x[0] + 0.1 * x[1] + 0.0025 * u[k], x[1] + 0.05 * u[k] + 0.002 * rng.normal()])
    info = analyze_experiment(Experiment(np.arange(666) * 0.1, u, y))
    assert info.kind == "general" and not info.at_rest
    # a pulse whose input sensor is noisy stays a pulse test (the noise drives nothing)
    t = np.arange(600.0)
    pulse = np.where((t >= 200) & (t < 203), 5.0, 0.0)
    y = np.convolve(pulse, 0.2 * 0.9 ** np.arange(100))[:600] + 0.01 * rng.normal(size=600)
    info = analyze_experiment(Experiment(t, pulse + 0.05 * rng.normal(size=600), y))
    assert (info.kind, info.start) == ("impulse", 200)
    # and so does one whose force sensor picks up the structure's motion in the same sample (crosstalk)
    info = analyze_experiment(Experiment(t, pulse + 0.05 * rng.normal(size=600) + 0.02 * y, y))
    assert (info.kind, info.start) == ("impulse", 200)


def test_a_step_at_the_first_sample_is_accepted_and_said():
    # a step already applied at sample 0 (inputs as deviations from the level before it)
    t = np.arange(100.0)
    u = np.c_[np.zeros(100), np.ones(100)]
    y = 3.0 + np.r_[0.0, 1 - 0.9 ** np.arange(1, 100)][:, None] * [2.0, -1.0]
    e = Experiment(t, u, y, inputs=["a", "b"], outputs=["y1", "y2"])
    info = analyze_experiment(e)
    assert (info.kind, info.start, info.moving_inputs, info.at_first_sample) == ("step", 0, (1,), True)
    np.testing.assert_array_equal(info.u0, [0.0, 0.0])
    np.testing.assert_array_equal(info.y0, [3.0, 3.0])
    assert "at the first sample" in info.describe(e) and info.amplitude[1] == 1.0
    # outputs that do not move are no step: a constant record is still refused, with the hint
    with pytest.raises(ExcitationError, match="deviations from their level before the step"):
        analyze_experiment(Experiment(t, u, np.full((100, 1), 3.0)))


def test_general_records_know_whether_they_start_at_rest():
    from erakit.benchmark import simulate_random_binary_test

    full = simulate_random_binary_test(seed=0, n_samples=1500)
    at_rest = analyze_experiment(full)
    assert at_rest.kind == "general" and at_rest.at_rest
    np.testing.assert_allclose(at_rest.u0, [40.0, 55.0])          # the rest level
    mid = analyze_experiment(full.part(500))
    assert mid.kind == "general" and not mid.at_rest
    np.testing.assert_allclose(mid.u0, full.u[500:].mean(axis=0))  # a starting value: the means


def test_a_smooth_excitation_under_way_is_no_rest():
    # low-pass filtered inputs (DaISy's CD player arm: they glide from the first sample): they stay within
    # their tolerance over the first samples, and the outputs drift too little to tell there, but the inputs
    # drift: the record does not start at rest (its operating point, and its initial state, are estimated)
    from scipy.signal import lfilter

    rng = np.random.default_rng(4)
    u = lfilter([0.05], [1, -0.95], rng.standard_normal((2000, 2)), axis=0) + 0.01 * rng.standard_normal((2000, 2))
    u[:12] = np.linspace(0.0, -1.0, 12)[:, None] * 3 * np.std(np.diff(u[12:], axis=0), axis=0)   # gliding away
    y = lfilter([0.1], [1, -0.9], u @ [[1.0, 0.3], [0.2, 1.0]], axis=0) + 0.05 * rng.standard_normal((2000, 2))
    info = analyze_experiment(Experiment(np.arange(2000.0), u, y))
    assert info.kind == "general" and not info.at_rest
    np.testing.assert_allclose(info.u0, u.mean(axis=0))     # a starting value: the means, not the first samples


def test_records_split_and_part():
    t = np.arange(30.0)
    e = Experiment(t, t, 2 * t, inputs=["u"], outputs=["y"], source="r")
    a, b = e.split(2 / 3)
    assert (a.n_samples, b.n_samples, b.time[0], b.source) == (20, 10, 20.0, "r[20:30]")
    with pytest.raises(DataError, match="fewer than 2 samples"):
        e.split(0.99)


@pytest.mark.parametrize("fault,match", [
    ("constant", r"output 'superheat' reads 8 in every sample while the inputs move"),
    ("overflow", r"the outputs hold 1e\+308 at sample 700, beyond what a sensor reads"),
    ("spike", r"output 'power' has 1 spike\(s\).*row 702 \(t = 700 s: 1e\+06\).*mark those samples missing \(Experiment\(..., missing=...\)"),
    ("glitch", r"output 'superheat' has 2 spike\(s\).*row 302 \(t = 300 s.*row 902 \(t = 900 s"),
    ("cut", r"output 'power' reads 156 in its last row \(row 1501, t = 1499 s\) against about 15\d\d"),
])
def test_sensor_faults_are_refused_by_row_and_time(fault, match):
    from erakit.benchmark import simulate_step_tests

    e = simulate_step_tests(noise="measurement", level=0.02, seed=1)[0]
    y = e.y.copy()
    if fault == "constant":
        y[:, 0] = 8.0
    elif fault == "overflow":
        y[700, 1] = 1e308
    elif fault == "spike":
        y[700, 1] = 1e6
    elif fault == "glitch":  # two samples 60 noise levels off: a bit error
        noise = np.std(np.diff(e.y[:, 0])) / np.sqrt(2)
        y[[300, 900], 0] += 60 * noise
    elif fault == "cut":  # the logger stopped writing mid-number: 1500.3 became 156
        y[-1, 1] = 156.0
    with pytest.raises(DataError, match=match):
        analyze_experiment(Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="t.csv"))
    assert analyze_experiment(e).kind == "step"  # the clean record passes


def test_a_pulse_through_the_feedthrough_is_no_spike():
    t = np.arange(200.0)
    u = np.zeros(200)
    u[100] = 1.0
    rng = np.random.default_rng(0)
    y = 0.01 * rng.standard_normal(200) + 5.0 * u  # D = 5: the output jumps with the pulse, for one sample
    assert analyze_experiment(Experiment(t, u, y)).kind == "impulse"


def test_a_poor_fit_on_an_identification_record_is_warned_about():
    from erakit import identify
    from erakit.benchmark import simulate_step_tests

    tests = simulate_step_tests(noise="measurement", level=0.02, seed=2)
    e = tests[0]
    rng = np.random.default_rng(3)
    y = e.y.copy()
    y[:, 0] += rng.normal(0, 8.0, e.n_samples)  # a sensor so noisy that the 11 K response is buried
    ident = identify([Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="drifty"), tests[1]])
    assert ident.fits[0, 0] < 50
    assert any(w.startswith("the model explains only") and "of superheat on drifty" in w
               and "buried in the noise" in w for w in ident.warnings)
    assert not any("of power on" in w and w.startswith("the model explains only") for w in ident.warnings)


def test_a_row_written_twice_is_dropped_and_said(tmp_path):
    """An export that repeats a row (the same time and values) loses nothing by dropping it: said, and the
    rows after it keep their numbers in messages; the same time with other values is refused (which
    one is right cannot be told)."""
    lines = GOOD.splitlines()
    twice = "\n".join(lines[:11] + [lines[10]] + lines[11:]) + "\n"          # the row of t = 9 s twice
    io = {"inputs": ["valve", "speed"], "outputs": ["superheat", "power"]}
    rec = load_recording(write(tmp_path, twice), **io)
    assert rec.whole and rec.segments[0].n_samples == 60
    said = f"{tmp_path / 't.csv'}: 1 row(s) repeat the row before them (the same time and values, first row 12 (t=9 s)): dropped"
    assert rec.warnings == (said,)
    e = load_csv(write(tmp_path, twice), **io)
    np.testing.assert_array_equal(e.y, load_csv(write(tmp_path, GOOD, "g.csv"), **io).y)
    # and a gap after it is named by the file's own row numbers
    gap = twice.replace("\n30,42,55,5.5,", "\n30,42,55,,", 1)
    assert "a gap after row 32 (t=29 s) until row 34 (t=31 s)" in load_recording(write(tmp_path, gap), **io).warnings[1]
    other = "\n".join(lines[:11] + [lines[10].replace(",7.6,", ",7.7,")] + lines[11:]) + "\n"
    with pytest.raises(DataError, match="time is not strictly increasing"):
        load_recording(write(tmp_path, other), **io)


def test_nan_outputs_name_the_fix():
    t = np.arange(50.0)
    y = np.ones((50, 2))
    y[[7, 9], 1] = np.nan
    with pytest.raises(DataError, match=r"outputs are NaN at 2 sample\(s\) \(first at sample 7\): pass "
                                        r"missing=np.isnan\(y\).any\(axis=1\)"):
        Experiment(t, (t > 10).astype(float), y)
    e = Experiment(t, (t > 10).astype(float), y, missing=np.isnan(y).any(axis=1))
    assert e.missing.sum() == 2 and np.all(np.isfinite(e.y))


def test_the_glitch_check_finds_what_every_window_would():
    """The glitch test screens candidates (runs entered and left by a jump of 3/4 of the limit, which the
    criterion implies) before the six-neighbour windows: on random records with spikes (some side by side),
    noise levels, drifts and rounding, load_recording leaves out exactly the samples the windows over every
    run of up to six samples find."""
    import pandas as pd

    from erakit.data import MAD_TO_STD, SPIKE_FACTOR

    def every_window(u, ys):
        N, found = len(u), set()
        change = np.r_[False, np.diff(u) != 0]
        near_move = np.convolve(change, np.ones(5), mode="same") > 0
        for y in ys.T:
            d = np.diff(y)
            d = d[d != 0] if np.count_nonzero(d) >= 8 else d
            limit = SPIKE_FACTOR * max(MAD_TO_STD * float(np.median(np.abs(d - np.median(d)))),
                                       1e-12 * float(np.max(np.abs(y))))
            for a in range(3, N - 3):
                for b in range(a + 1, min(a + 7, N - 2)):
                    nb = np.r_[y[a - 3: a], y[b: b + 3]]
                    dev = np.min(np.abs(y[a:b] - np.median(nb)))
                    if dev > limit and np.ptp(nb) < dev / 4 and not near_move[a:b].any():
                        found |= set(range(a, b))
        return sorted(found)

    rng = np.random.default_rng(0)
    seen = 0
    for _ in range(200):
        N = int(rng.integers(30, 400))
        u = (np.arange(N) >= rng.integers(0, N)).astype(float)
        y = rng.normal(size=(N, 2)) * rng.choice([1e-3, 1.0, 100.0]) \
            + np.cumsum(rng.normal(size=(N, 2)), axis=0) * rng.choice([0.0, 0.1])
        if rng.random() < 0.3:
            y = np.round(y, 1)
        k = rng.choice(N - 1, int(rng.integers(0, 4)), replace=False)      # not the last row (a cut-off one)
        if k.size and rng.random() < 0.3:
            k = np.unique(np.r_[k, np.minimum(k[0] + np.arange(1, int(rng.integers(2, 5))), N - 2)])   # a burst
        y[k, rng.integers(0, 2, k.size)] += rng.choice([-1, 1], k.size) * rng.uniform(5, 200, k.size) * np.std(y)
        frame = pd.DataFrame({"valve": u, "a": y[:, 0], "b": y[:, 1]}, index=np.arange(N) * 1.0)
        want = every_window(u, y)
        if len(want) > N - 2:
            continue
        got = load_recording(frame, inputs=["valve"], outputs=["a", "b"], time=None).segments[0]
        assert np.flatnonzero(got.measured == 0).tolist() == want
        seen += len(want)
    assert seen > 50          # the cases hold spikes to find


def test_resolution_is_the_step_a_quantized_signal_reads_in():
    """A logger's rounding: the step found on grids offset from zero, where the changes are single steps
    without spread (their noise level alone is zero) and the noise level is then at least the rounding's
    (a uniform error over one step); unrounded readings have no step and keep their noise level."""
    from erakit._numerics import diff_noise_std, measurement_std, resolution

    rng = np.random.default_rng(0)
    y = np.cumsum(rng.normal(0, 0.01, (2000, 2)), axis=0) + np.linspace(0, 5, 2000)[:, None]
    assert np.all(resolution(y) == 0)
    np.testing.assert_array_equal(measurement_std(y), diff_noise_std(y))
    step = np.array([0.1, 25.0])
    yq = np.round(y * [1, 250] / step) * step + [8.0, 3000.0]
    np.testing.assert_allclose(resolution(yq), step, rtol=1e-9)
    np.testing.assert_allclose(resolution(yq.T, axis=1), step, rtol=1e-9)
    assert np.all(diff_noise_std(yq) == 0)
    np.testing.assert_allclose(measurement_std(yq), step / np.sqrt(12), rtol=1e-9)
    # one change off the grid, smaller than the step (two records' boundary): still the step
    yq[1000:, 0] += 0.0371
    assert resolution(yq)[0] == pytest.approx(0.1)
    assert resolution(np.r_[np.zeros(50), np.ones(50)]) == 0       # one change is no grid


def test_a_quantized_record_is_not_refused_for_spikes_but_a_spike_in_it_is():
    """Outputs rounded to 100 steps over their range with noise below that: a slow rise reads in single
    steps (no spread at all), which is no reason to call every change a spike; a reading 100 steps out of
    its neighbours still is one."""
    from erakit.benchmark import simulate_step_tests

    e = simulate_step_tests(noise="measurement", level=0.005, seed=0, operating_point=([40.0, 50.0], [8.0, 3000.0]))[0]
    step = np.ptp(e.y, axis=0) / 100
    y = np.round(e.y / step) * step
    assert analyze_experiment(Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs)).kind == "step"
    y[700, 1] += 100 * step[1]
    with pytest.raises(DataError, match=r"output 'power' has 1 spike\(s\).*row 702"):
        analyze_experiment(Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs))


def test_a_record_keeps_its_own_arrays_and_leaves_the_callers_writable():
    """An Experiment is frozen, not the arrays it was built from: the caller may still write theirs, and
    the record does not change when they do."""
    t = np.arange(100.0)
    u = np.where(t >= 10, 1.0, 0.0)[:, None]
    y = 0.1 * np.cumsum(u, axis=0)
    e = Experiment(t, u, y)
    assert y.flags.writeable and u.flags.writeable and t.flags.writeable
    assert not (e.y.flags.writeable or e.u.flags.writeable or e.time.flags.writeable)
    y[50] = 99.0
    u[50] = 99.0
    assert e.y[50, 0] == pytest.approx(4.1) and e.u[50, 0] == 1.0
