"""Records as plant loggers write them, read and identified like the clean CSV.

Every shape is made from the same L = 2 % step tests of the cooling benchmark; each must give
the clean record's model within the noise: the min step fit against the truth within 1 point.
"""

import numpy as np
import pytest

from erakit import DataError, Experiment, analyze_experiment, identify, load_csv, load_recording
from erakit.benchmark import cooling_plant, simulate_step_tests
from erakit.validation import step_fit

IO = dict(inputs=["valve", "speed"], outputs=["superheat", "power"])
COLUMNS = ["valve", "speed", "superheat", "power"]
START = np.datetime64("2026-03-01T12:00:00")


@pytest.fixture(scope="module")
def tests():
    return simulate_step_tests(noise="measurement", level=0.02, seed=3)


@pytest.fixture(scope="module")
def clean_score(tests):
    return float(step_fit(identify(tests).model, cooling_plant()).min())


def _score(exps):
    return float(step_fit(identify(exps).model, cooling_plant()).min())


def _text(e, *, stamps=None, sep=",", decimal=".", drop=(), blank=slice(0, 0)):
    """The CSV text of record e, with its times as given, some rows left out and some cells blank."""
    times = [f"{v:.12g}" for v in e.time] if stamps is None else stamps
    lines = [sep.join(["time", *COLUMNS])]
    values = np.column_stack([e.u, e.y])
    for k, (t, row) in enumerate(zip(times, values)):
        if k in drop:
            continue
        cells = [f"{v:.10g}".replace(".", decimal) for v in row]
        if blank.start <= k < blank.stop:
            cells[2] = ""  # the superheat logger lost these samples
        lines.append(sep.join([t, *cells]))
    return "\n".join(lines) + "\n"


def _stamps(e, zone=""):
    t = START + (e.time * 1000).astype("timedelta64[ms]")
    return [str(v).replace("T", " " if not zone else "T") + zone for v in t.astype("datetime64[s]")]


def _files(tmp_path, tests, **how):
    paths = []
    for e in tests:
        p = tmp_path / f"{e.source}.csv"
        p.write_text(_text(e, **how.get(e.source, {})))
        paths.append(p)
    return paths


def _segments(paths, **kw):
    out, said = [], []
    for p in paths:
        rec = load_recording(p, **IO, **kw)
        out.extend(rec.segments)
        said.extend(rec.warnings)
    return out, said


@pytest.mark.parametrize("zone", ["", "+01:00", "Z"])
def test_iso_timestamps_with_and_without_zone(tests, clean_score, tmp_path, zone):
    paths = _files(tmp_path, tests, **{e.source: {"stamps": _stamps(e, zone)} for e in tests})
    exps, said = _segments(paths)
    assert said == [] and [e.dt for e in exps] == [1.0, 1.0]
    hour = {"": "12:00:00", "+01:00": "11:00:00 UTC", "Z": "12:00:00 UTC"}[zone]  # a zone is converted to UTC
    assert exps[0].notes == (f"starts 2026-03-01 {hour}",)
    np.testing.assert_allclose(exps[0].time, tests[0].time)
    assert abs(_score(exps) - clean_score) < 1.0


def test_one_missing_row_is_bridged_and_named(tests, clean_score, tmp_path):
    paths = _files(tmp_path, tests, step_valve={"stamps": _stamps(tests[0]), "drop": {700}})
    exps, said = _segments(paths)
    # file rows: the header is row 1, so sample 699 is row 701 and sample 701 (now) row 702
    assert "a gap after row 701 (2026-03-01 12:11:39) until row 702 (2026-03-01 12:11:41) (1 s without" in said[0]
    # the valve is held through it: the record stays whole, sample 700's outputs not measured (until this
    # session the segment after the gap was dropped: the valve does not move in it)
    assert len(said) == 1 and "bridged" in said[0]
    assert [e.n_samples for e in exps] == [1500, 1500] and np.flatnonzero(exps[0].missing).tolist() == [700]
    assert abs(_score(exps) - clean_score) < 1.0


def test_ten_minutes_of_empty_cells(tests, clean_score, tmp_path):
    paths = _files(tmp_path, tests, step_speed={"blank": slice(850, 1450)})
    exps, said = _segments(paths)
    assert "a gap after row 851 (t=849 s) until row 1452 (t=1450 s) (600 s without a complete row)" in said[0]
    assert "rows 1452-1501: no input moves between these gaps, segment dropped" in said[1]
    assert [e.n_samples for e in exps] == [1500, 850]
    with pytest.raises(DataError, match="without gaps it is split at: split the file at the gap .*erakit.load_recording"):
        load_csv(paths[1], **IO)
    assert abs(_score(exps) - clean_score) < 1.0


def _jittered(tests, jitter, seed=0):
    """The logger samples the noise-free plant at instants off the grid by up to jitter/2 of dt
    (so intervals vary by up to ``jitter``); the noise of ``tests`` is added as it was."""
    fine = simulate_step_tests(noise="none", dt=0.05, n_samples=30000)
    rng = np.random.default_rng(seed)
    out = []
    for e, f in zip(tests, fine):
        noise = e.y - f.y[::20][:e.n_samples]
        t = e.time + rng.uniform(-jitter / 2, jitter / 2, e.n_samples) * e.dt
        t[0] = 0.0
        k = np.clip(np.round(t / 0.05).astype(int), 0, 29999)
        out.append((t, f.u[k], f.y[k] + noise))
    return out


def test_three_percent_jitter_is_resampled(tests, clean_score, tmp_path):
    paths = []
    for e, (t, u, y) in zip(tests, _jittered(tests, 0.03)):
        p = tmp_path / f"{e.source}.csv"
        p.write_text(_text(Experiment(np.arange(t.size), u, y), stamps=[f"{v:.4f}" for v in t]))
        paths.append(p)
    exps, said = _segments(paths)
    assert said == [] and exps[0].dt == 1.0
    assert "resampled onto a uniform 1 s grid" in exps[0].notes[0]
    # the inputs come from the nearest sample: each step stays a step (the step-test path, not OKID)
    assert [analyze_experiment(e).kind for e in exps] == ["step", "step"]
    assert abs(_score(exps) - clean_score) < 1.0


def test_twenty_percent_jitter_is_refused_with_the_worst_interval(tests, tmp_path):
    e = tests[0]
    t, u, y = _jittered(tests, 0.2)[0]
    p = tmp_path / "j.csv"
    p.write_text(_text(Experiment(np.arange(t.size), u, y), stamps=[f"{v:.4f}" for v in t]))
    with pytest.raises(DataError, match=r"the sampling interval varies by up to (19|2\d) % \(.* s from row \d+ "
                                        r"\(t=.* s\) against a typical (1|0\.99\d) s\); erakit resamples jitter up "
                                        r"to 5 %"):
        load_recording(p, **IO)
    assert e.n_samples == t.size


def test_semicolons_with_decimal_commas(tests, clean_score, tmp_path):
    paths = _files(tmp_path, tests, **{e.source: {"sep": ";", "decimal": ","} for e in tests})
    import re

    assert re.search(r"\n0;40;55;\d+,\d+;\d+,\d+\n", paths[0].read_text())
    exps, said = _segments(paths)
    np.testing.assert_allclose(exps[0].y, tests[0].y, rtol=1e-9)
    assert abs(_score(exps) - clean_score) < 1e-6
    # forced the wrong way, the numbers do not parse and the message says where
    with pytest.raises(DataError, match="row 2, column 'valve' has a non-numeric value '40'|non-numeric"):
        load_recording(paths[0], **IO, decimal=".")


@pytest.mark.parametrize("form", ["%d.%m.%Y %H:%M:%S", "%Y/%m/%d %H:%M:%S"])
def test_logger_timestamps_day_first_with_dots_or_year_first_with_slashes(tests, clean_score, tmp_path, form):
    # a European logger's export: 01.03.2026 12:00:05, semicolons and decimal commas
    import datetime

    def stamps(e):
        t0 = datetime.datetime(2026, 3, 1, 12, 0, 0)
        return [(t0 + datetime.timedelta(seconds=float(v))).strftime(form) for v in e.time]
    paths = _files(tmp_path, tests, **{e.source: {"stamps": stamps(e), "sep": ";", "decimal": ","} for e in tests})
    exps, said = _segments(paths)
    assert said == [] and [e.dt for e in exps] == [1.0, 1.0]
    assert exps[0].notes == ("starts 2026-03-01 12:00:00",)
    np.testing.assert_allclose(exps[0].time, tests[0].time)
    assert abs(_score(exps) - clean_score) < 1e-6


@pytest.mark.parametrize("start,form,read", [
    ((2025, 12, 22, 10, 40), "%m/%d/%Y %I:%M:%S %p", "month/day/year, 12-hour clock"),   # Excel's US export
    ((2025, 12, 22, 10, 40), "%d/%m/%Y %H:%M:%S", "day/month/year"),                     # 22/12: the day
    ((2025, 12, 22, 10, 40), "%m/%d/%Y %H:%M:%S", "month/day/year"),
    ((2025, 5, 6, 23, 50), "%m/%d/%Y %H:%M:%S", "month/day/year"),     # 05/06 -> 05/07 at midnight
    ((2025, 5, 6, 23, 50), "%d/%m/%Y %H:%M:%S", "day/month/year"),     # 06/05 -> 07/05
    ((2025, 6, 5, 10, 40), "%d/%m/%Y %H:%M:%S", "day/month/year: day and month could be either"),
])
def test_dates_with_slashes_are_read_where_the_file_tells_day_from_month(tests, tmp_path, start, form, read):
    # 12/22/2025 10:40:00 AM and 22/12/2025 10:40:00 were refused as ambiguous; the file tells which: a
    # 12-hour clock is the US form, a field above 12 is the day, and a record through midnight runs forward
    # evenly only one way; within days 1-12 of one month the intervals are the same either way, and it says so
    import datetime

    t0 = datetime.datetime(*start)
    e = tests[0]
    stamps = [(t0 + datetime.timedelta(seconds=float(v))).strftime(form) for v in e.time]
    (p,) = _files(tmp_path, [e], **{e.source: {"stamps": stamps}})
    rec = load_recording(p, **IO)
    (got,) = rec.segments
    assert rec.warnings == () and got.dt == 1.0
    np.testing.assert_allclose(got.time, e.time)
    assert got.notes[0].startswith(f"starts {t0:%Y-%m-%d %H:%M:%S} (its time read as {read}")


def test_parquet_and_dataframe_with_a_datetime_index(tests, clean_score, tmp_path):
    pd = pytest.importorskip("pandas")
    frames, paths = [], []
    for e in tests:
        idx = pd.DatetimeIndex(START + (e.time * 1000).astype("timedelta64[ms]"))
        df = pd.DataFrame(np.column_stack([e.u, e.y]), columns=COLUMNS, index=idx)
        frames.append(df)
        paths.append(tmp_path / f"{e.source}.data")  # a Parquet file is known by its content, not its name
        df.rename_axis("time").reset_index().to_parquet(paths[-1])
    from_parquet, said = _segments(paths)
    assert said == []
    from_frames = [Experiment.from_dataframe(df, **IO) for df in frames]
    for a, b, e in zip(from_parquet, from_frames, tests):
        np.testing.assert_array_equal(a.y, e.y)
        np.testing.assert_array_equal(b.u, e.u)
        assert a.dt == b.dt == 1.0
    assert abs(_score(from_frames) - clean_score) < 1e-6
    gappy = frames[0].copy()
    gappy.iloc[300:320] = np.nan              # bridged (the valve held through it): one record
    assert Experiment.from_dataframe(gappy, **IO).missing.sum() == 20
    gappy.iloc[300:700] = np.nan              # beyond BRIDGE_SHARE of the record: split
    with pytest.raises(DataError, match="erakit.load_recording\\(frame, ...\\) returns its segments"):
        Experiment.from_dataframe(gappy, **IO)
    # load_recording's default time column, absent from a frame: its DatetimeIndex is the time (it was
    # refused: "no column named 'time'"); an index that only counts rows is no time, and is refused
    assert load_recording(frames[0], **IO).segments[0].dt == 1.0
    with pytest.raises(DataError, match="its index counts rows .* give the frame a DatetimeIndex"):
        load_recording(frames[0].reset_index(drop=True), **IO)
    rows = load_recording(frames[0].reset_index(drop=True), **IO, time=None).segments[0]   # asked for: seconds
    np.testing.assert_array_equal(rows.y, tests[0].y)


@pytest.mark.parametrize("text,match", [
    ("time,valve,speed,superheat,power\n0,1_000,55,8,1500\n1,40,55,8,1500\n",
     "row 2, column 'valve' has a non-numeric value '1_000'"),
    ("time,valve,speed,superheat,power\n0,\u0664\u0660,55,8,1500\n1,40,55,8,1500\n", "non-numeric value"),
    ("time,valve,speed,superheat,power\n0,40,55,8,1500\n1,40,55,8,1e400\n", "row 3, column 'power' is infinite"),
    ("time,valve,valve,speed,superheat,power\n0,40,40,55,8,1500\n", "names column 'valve' 2 times"),
    ("time,valve,speed,superheat,power\nnoon,40,55,8,1500\n1pm,40,55,8,1500\n",
     "holds neither seconds nor timestamps erakit reads"),
    # slashes in a form neither day nor month first reads
    ("time,valve,speed,superheat,power\n13/13/2026 12:00:00,40,55,8,1500\n13/14/2026 12:00:01,40,55,8,1500\n",
     "holds neither seconds nor timestamps erakit reads .e.g. '13/13/2026 12:00:00'.*01.03.2026 12:00:05"),
    ("time,valve,speed,superheat,power\n2026-03-01T12:00:00+01:00,40,55,8,1500\n2026-03-01T12:00:01,40,55,8,1500\n",
     "some with a zone"),
    ("time,valve,speed,superheat,power\n,40,55,8,1500\n1,40,55,8,1500\n", "row 2 has no time"),
    ("valve,speed,superheat,power\n" + "x" * 70000 + "\n", "no column named 'time'"),
    ("time," + "x" * 70000 + "\n", "header line is longer than 64 KiB"),
])
def test_strict_reader_names_row_and_column(tmp_path, text, match):
    p = tmp_path / "r.csv"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(DataError, match=match):
        load_recording(p, **IO)


def test_only_regular_text_files_are_read(tmp_path):
    import os

    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    with pytest.raises(DataError, match="not a regular file"):  # at once: no writer is waited for
        load_recording(fifo, **IO)
    with pytest.raises(DataError, match="not a regular file"):
        load_recording("/dev/zero", **IO)
    with pytest.raises(DataError, match="is a folder"):
        load_recording(tmp_path, **IO)
    p = tmp_path / "u16.csv"
    p.write_text("time,valve\n0,1\n", encoding="utf-16")
    with pytest.raises(DataError, match="UTF-16"):
        load_recording(p, **IO)


def test_compare_scores_a_gapped_log_per_segment_and_over_all(tmp_path, capsys):
    from erakit.benchmark import simulate_random_binary_test
    from erakit.cli import main

    e = simulate_random_binary_test(level=0.02, seed=1, n_samples=1200)
    rows = np.column_stack([e.time, e.u, e.y])
    keep = np.r_[0:500, 530:1200]  # the logger lost 30 rows
    p = tmp_path / "day2.csv"
    p.write_text("time," + ",".join(COLUMNS) + "\n" + "\n".join(",".join(f"{v:.10g}" for v in r) for r in rows[keep]))
    model = tmp_path / "plant.json"
    cooling_plant(dt=e.dt).save(model)
    assert main(["compare", str(model), str(p), "-o", str(tmp_path / "fit.csv")]) == 0
    out = capsys.readouterr().out
    assert "day2.csv rows 2-501: simulation fit" in out and "day2.csv rows 502-1171: simulation fit" in out
    assert "simulation fit over its 2 segments" in out and "warning: " in out and "a gap after row 501" in out
    import re

    overall = [float(v) for v in re.findall(r"(\d+\.\d+) %", out.split("over its 2 segments")[1].splitlines()[0])]
    from erakit.validation import compare

    whole = compare(cooling_plant(dt=e.dt), e).fit  # the same log without its gap
    np.testing.assert_allclose(overall, whole, atol=1.0)
    assert len((tmp_path / "fit.csv").read_text().splitlines()) == 1 + keep.size


# ------------------------------------------------------------------ gaps bridged
def test_a_gap_in_a_step_response_is_bridged_and_the_model_is_the_whole_records(tests, clean_score, tmp_path):
    """A logger that loses a minute in the middle of the valve step's transient (samples 80-139, the step at
    50 s): the valve is held through it, so the record stays one, the missing outputs are left out of the
    fit, and the model is the whole records' (split at the gap, the transient after it was dropped with its
    segment and the model missed the truth by hundreds of points)."""
    paths = _files(tmp_path, tests, step_valve={"drop": set(range(80, 140))})
    exps, said = _segments(paths)
    assert [e.n_samples for e in exps] == [1500, 1500] and len(said) == 1
    assert "a gap after row 81 (t=79 s) until row 82 (t=140 s)" in said[0]
    assert "bridged: the inputs are known through it (held at their level on both sides), the outputs of its " \
           "60 sample(s) left out of the fit" in said[0]
    assert np.flatnonzero(exps[0].missing).tolist() == list(range(80, 140)) and exps[1].missing is None
    assert "the outputs of 60 sample(s) not measured (1 gap(s) bridged), left out of the fit" in exps[0].notes[-1]
    np.testing.assert_array_equal(exps[0].u, tests[0].u)          # the inputs held through the gap, as they were
    assert abs(_score(exps) - clean_score) < 1.0
    # load_csv takes a bridged record as one record
    assert load_csv(paths[0], **IO).missing.sum() == 60


def test_what_a_gap_holds_does_not_change_the_model(tests):
    """Outputs not measured may be given as anything (NaN, garbage): the record fills them in as the straight
    line between its measured samples, so the identification is the same whatever they were."""
    miss = np.zeros(1500, bool)
    miss[200:260] = True
    models = []
    for fill in (np.nan, 1e3):
        y = tests[0].y.copy()
        y[miss] = fill
        e = Experiment(tests[0].time, tests[0].u, y, inputs=tests[0].inputs, outputs=tests[0].outputs, missing=miss)
        np.testing.assert_allclose(e.y[230], (tests[0].y[199] * 30 + tests[0].y[260] * 31) / 61)
        models.append(identify([e, tests[1]]))
    a, b = models
    np.testing.assert_array_equal(a.model.A, b.model.A)
    np.testing.assert_array_equal(a.fits, b.fits)


@pytest.mark.parametrize("domain", ["raw", "differenced"])
def test_the_fit_weighs_the_measured_samples_only(tests, domain):
    """The likelihood of a record with a bridged gap is that of its measured samples: the refined model's
    residual rms per output and its count of residuals are those of its own simulation on the measured
    samples alone (computed here apart, from the model and its fitted offsets)."""
    from erakit.data import Records
    from erakit.refine import FitProblem

    miss = np.zeros(1500, bool)
    miss[120:200] = True
    miss[900] = True
    y = tests[0].y.copy()
    y[miss] = 0.0
    holed = Experiment(tests[0].time, tests[0].u, y, inputs=tests[0].inputs, outputs=tests[0].outputs, missing=miss)
    records = Records.analyze([holed, tests[1]])
    start = identify(tests, refine=False).model
    ref = FitProblem(records, domain).fit(start, budget=60)
    ok = [holed.measured, tests[1].measured]
    errs = []
    for k, (e, i) in enumerate(records):
        sim = ref.model.simulate(e.u - i.u0, deviation=True)
        r = e.y - sim
        if domain == "raw":
            r = (r - ref.y0[k])[ok[k]]
        else:
            r = np.diff(r, axis=0)[ok[k][1:] & ok[k][:-1]]
        errs.append(r)
    both = np.vstack(errs)
    assert ref.n_residuals == both.size
    np.testing.assert_allclose(ref.residual_rms, np.sqrt(np.mean(both ** 2, axis=0)), rtol=1e-6)


def test_a_gap_the_input_may_have_moved_in_is_not_bridged(tests, tmp_path):
    """A gap across a step (the input differs on its two sides: when it moved is unknown) still splits the
    record; so does one longer than BRIDGE_SHARE of the record."""
    u = tests[0].u.copy()
    u[700:, 0] += 1.0                      # a second step on the valve, inside the gap below
    twice = Experiment(tests[0].time, u, tests[0].y, inputs=tests[0].inputs, outputs=tests[0].outputs,
                       source="step_valve")
    paths = _files(tmp_path, [twice, tests[1]], step_valve={"drop": set(range(690, 710))},
                   step_speed={"blank": slice(300, 700)})
    exps, said = _segments(paths)
    assert not any("bridged" in w for w in said)
    assert sum("the record is identified as separate segments" in w for w in said) == 2
    assert [e.n_samples for e in exps] == [690, 300]        # after each gap no input moves: dropped
    assert sum("segment dropped" in w for w in said) == 2


def test_a_random_binary_record_with_empty_output_cells_stays_whole(tmp_path):
    """Sporadic empty output cells on a random binary record (the inputs logged in those rows) are bridged
    whatever the inputs do; missing rows are bridged only where the inputs hold for longer than the gap
    everywhere in the record (its shortest hold between changes), else the record is split there."""
    from erakit.benchmark import simulate_random_binary_test
    from erakit.data import BRIDGE_SHARE

    assert 0 < BRIDGE_SHARE < 1
    e = simulate_random_binary_test(level=0.02, seed=1, n_samples=1200, hold_samples=(10, 40))
    rows = np.column_stack([e.time, e.u, e.y])
    text = ["time," + ",".join(COLUMNS)]
    for k, r in enumerate(rows):
        cells = [f"{v:.10g}" for v in r]
        if k % 97 == 5:
            cells[4] = ""            # power lost in a few rows: inputs logged
        if 600 <= k < 606 or 900 <= k < 950:
            continue                 # rows lost: 6 (shorter than every hold) and 50 (longer than some)
        text.append(",".join(cells))
    p = tmp_path / "rbs.csv"
    p.write_text("\n".join(text) + "\n")
    rec = load_recording(p, **IO)
    assert [s.n_samples for s in rec.segments] == [900, 250]
    first = rec.segments[0]
    assert first.missing.sum() == len([k for k in range(900) if k % 97 == 5]) + 6
    np.testing.assert_array_equal(first.u, e.u[:900])
    assert rec.segments[1].missing.sum() == len([k for k in range(950, 1200) if k % 97 == 5])
    assert len(rec.left_out) == len([k for k in range(1200) if k % 97 == 5 and not 900 <= k < 950]) + 1
    assert sum("identified as separate segments" in w for w in rec.warnings) == 1


def test_missing_samples_travel_with_the_record(tests, tmp_path):
    miss = np.zeros(1500, bool)
    miss[[3, 700, 701]] = True
    e = Experiment(tests[0].time, tests[0].u, tests[0].y, inputs=tests[0].inputs, outputs=tests[0].outputs,
                   missing=miss)
    head, tail = e.split(0.4)
    assert np.flatnonzero(head.missing).tolist() == [3] and np.flatnonzero(tail.missing).tolist() == [100, 101]
    assert e.part(10, 600).missing is None
    # written with empty output cells, read back with the same samples missing
    p = e.to_csv(tmp_path / "holes.csv")
    back = load_csv(p, **IO)
    np.testing.assert_array_equal(back.missing, miss)
    np.testing.assert_array_equal(back.u, e.u)
    with pytest.raises(DataError, match="missing must be one bool per sample"):
        Experiment(tests[0].time, tests[0].u, tests[0].y, missing=miss[:-1])
    with pytest.raises(DataError, match="at most 1498 of its 1500 samples may be missing"):
        Experiment(tests[0].time, tests[0].u, tests[0].y, missing=np.ones(1500, bool))


def test_compare_leaves_out_what_was_not_measured(tests):
    from erakit.validation import compare

    model = identify(tests).model
    y = tests[0].y.copy()
    miss = np.zeros(1500, bool)
    miss[400:450] = True
    y[miss] += 50.0                       # garbage where nothing was measured
    holed = Experiment(tests[0].time, tests[0].u, y, inputs=tests[0].inputs, outputs=tests[0].outputs, missing=miss)
    got = compare(model, holed).fit
    clean = compare(model, tests[0])
    want = 100 * (1 - np.linalg.norm((tests[0].y - clean.simulated)[~miss], axis=0)
                  / np.linalg.norm(tests[0].y[~miss] - tests[0].y[~miss].mean(axis=0), axis=0))
    np.testing.assert_allclose(got, want, atol=0.05)


def test_a_logger_glitch_is_left_out_and_said(tests, clean_score, tmp_path):
    """A spike (a bit error) and a last row cut off mid-number: load_recording leaves those samples out of
    the fit, with a warning naming them (an Experiment built with them is refused, the fix named:
    mark them missing); the model is the clean records'."""
    e = tests[0]
    y = e.y.copy()
    y[700, 1] = 1e6
    y[-1, 1] = 156.0
    glitchy = Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="step_valve")
    with pytest.raises(DataError, match=r"spike.*mark those samples missing \(Experiment\(..., missing=...\)"):
        analyze_experiment(glitchy)
    paths = _files(tmp_path, [glitchy, tests[1]])
    exps, said = _segments(paths)
    assert len(said) == 1 and "output 'power' has 2 glitch(es)" in said[0]
    assert "at t = 700 s (1e+06), t = 1499 s (156): those samples are left out of the fit" in said[0]
    assert np.flatnonzero(exps[0].missing).tolist() == [700, 1499]
    assert "the outputs of 2 sample(s) not measured (2 in glitches or repeats)" in exps[0].notes[-1]
    assert abs(_score(exps) - clean_score) < 1.0
    assert load_csv(paths[0], **IO).missing.sum() == 2


@pytest.mark.parametrize("inputs", ["commanded", "read back"])
@pytest.mark.parametrize("fault", ["dropout", "frozen"])
def test_a_sensor_dropout_or_a_held_reading_is_left_out_and_said(tests, clean_score, tmp_path, fault, inputs):
    """The power reading drops to 0 for 10 samples in the transient (a logger's communication loss), or the
    logger holds its last value for 40 samples: load_recording leaves those samples out of the fit, with a
    warning naming them (an Experiment built with them is refused, the fix named); the model is the clean
    records'. Before, the dropout went into the fit (a step fit of -311 % with 42 states) and the held
    reading cost 13 points (10 states). Also where the inputs are read back by noisy sensors: their noise
    changed them at every sample, every sample counted as next to an input's move, and no glitch was found."""
    e = tests[0]
    if inputs == "read back":
        rng = np.random.default_rng(7)
        e = Experiment(e.time, e.u + rng.normal(size=e.u.shape) * [0.02, 0.05], e.y, inputs=e.inputs,
                       outputs=e.outputs, source=e.source)
    y = e.y.copy()
    where = np.arange(120, 130) if fault == "dropout" else np.arange(120, 160)
    y[where, 1] = 0.0 if fault == "dropout" else y[119, 1]
    faulty = Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs, source="step_valve")
    said_fix = r"dropout.*mark those samples missing" if fault == "dropout" else r"frozen .*mark the repeats missing"
    with pytest.raises(DataError, match=said_fix):
        analyze_experiment(faulty)
    exps, said = _segments(_files(tmp_path, [faulty, tests[1]]))
    assert len(exps) == 2 and len(said) == 1 and "output 'power'" in said[0]
    named = "has 1 glitch(es)" if fault == "dropout" else f"repeats {y[119, 1]:.6g} for 40 sample(s) from t = 120 s"
    assert named in said[0] and ("at t = 120-129 s (0, ..)" in said[0] or fault == "frozen")
    assert np.flatnonzero(exps[0].missing).tolist() == where.tolist()
    assert abs(_score(exps) - clean_score) < 1.0


@pytest.mark.parametrize("unit", [1e3, 1e6])
def test_unix_time_in_milliseconds_is_read_as_a_date(tests, tmp_path, unit):
    """A historian's export with its time as Unix milliseconds (or microseconds): read as seconds it spanned
    thousands of years and the sample time was 1000 s; it is the date it says, the record's seconds from
    its start (CSV and DataFrame)."""
    import pandas as pd

    e = tests[0]
    start = 1766400000.0                               # 2025-12-22 10:40:00 UTC
    ticks = np.round((start + e.time) * unit).astype(np.int64)
    frame = pd.DataFrame({"time": ticks, "valve": e.u[:, 0], "speed": e.u[:, 1], "superheat": e.y[:, 0],
                          "power": e.y[:, 1]})
    path = tmp_path / "ms.csv"
    frame.to_csv(path, index=False)
    for source in (path, frame):
        rec = load_recording(source, **IO)
        got = rec.segments[0]
        assert got.dt == 1.0 and got.time[0] == 0.0 and got.time[-1] == e.time[-1]
        assert got.notes == (f"starts 2025-12-22 10:40:00 UTC (its time read as Unix "
                             f"{'milliseconds' if unit == 1e3 else 'microseconds'})",)
    # seconds from another origin stay seconds
    frame["time"] = 1e6 + e.time
    assert load_recording(frame, **IO).segments[0].dt == 1.0


def test_a_rounding_logger_loses_no_samples_as_glitches(tmp_path):
    """A logger that rounds (100 steps over each output's range, the noise below a step: a slow rise reads in
    single steps, their changes without spread): no sample is taken for a glitch and left out, and the model
    is the rounded arrays' (read from the file or not)."""
    recs = simulate_step_tests(noise="measurement", level=0.005, seed=3)
    step = np.max([np.ptp(e.y, axis=0) for e in recs], axis=0) / 100
    rounded = [Experiment(e.time, e.u, np.round(e.y / step) * step, inputs=e.inputs, outputs=e.outputs,
                          source=e.source) for e in recs]
    exps, said = _segments(_files(tmp_path, rounded))
    assert not [w for w in said if "glitch" in w]
    assert all(e.missing is None for e in exps)
    assert abs(_score(exps) - _score(rounded)) < 0.1


def test_a_rounding_loggers_runs_of_one_reading_are_no_freeze():
    """A random binary record rounded to 200 steps over its range holds one reading for up to 12 samples
    wherever the power moves slowly, and repeats follow repeats three times as often as chance: those runs
    are the rounding's (they were taken for a logger holding its last value and the record refused); the
    same record with a 40-sample freeze in a live, unrounded reading is still told."""
    from erakit.benchmark import simulate_random_binary_test

    e = simulate_random_binary_test(level=0.005, seed=1)
    step = np.ptp(e.y, axis=0) / 200
    rounded = Experiment(e.time, e.u, np.round(e.y / step) * step, inputs=e.inputs, outputs=e.outputs)
    same = np.diff(rounded.y[:, 1]) == 0
    assert 10 <= max(len(r) for r in "".join("x" if v else " " for v in same).split()) < 20
    analyze_experiment(rounded)                       # no freeze, no refusal
    y = e.y.copy()
    y[1000:1040, 1] = y[999, 1]
    with pytest.raises(DataError, match=r"'power' is frozen at .* \(41 identical samples\)"):
        analyze_experiment(Experiment(e.time, e.u, y, inputs=e.inputs, outputs=e.outputs))


@pytest.mark.parametrize("change", ["ends", "begins"])
def test_a_local_clock_through_daylight_saving_time_is_named(tests, tmp_path, change):
    """Local timestamps without a zone repeat an hour when daylight saving time ends (refused: the order is
    lost) and skip one when it begins (split, never bridged: the plant saw no such hour); both name the
    cause and the fix (a log in UTC, or with its zone)."""
    shift = np.where(np.arange(1500) >= 800, 3600.0 if change == "begins" else -3600.0, 0.0)
    e = tests[0]
    t = START + ((e.time + shift) * 1000).astype("timedelta64[ms]")
    stamps = [str(v).replace("T", " ") for v in t.astype("datetime64[s]")]
    paths = _files(tmp_path, [e], step_valve={"stamps": stamps})
    if change == "ends":
        with pytest.raises(DataError, match=r"the clock went back an hour \(daylight saving time ended\?\): export"):
            load_recording(paths[0], **IO)
        return
    rec = load_recording(paths[0], **IO)
    assert "an hour exactly: daylight saving time began? A log exported in UTC" in rec.warnings[0]
    assert not rec.left_out and [s.n_samples for s in rec.segments] == [800]


def test_a_gap_of_no_whole_number_of_samples_splits(tests, tmp_path):
    """A gap of 1.6 sample times (a logger whose clock jumped) cannot be bridged on the record's grid: it
    splits the record as before bridging existed (it must not end in a refusal of the whole file)."""
    e = tests[0]
    t = e.time + np.where(np.arange(1500) >= 700, 0.6, 0.0)
    paths = _files(tmp_path, [e], step_valve={"stamps": [f"{v:.6g}" for v in t]})
    rec = load_recording(paths[0], **IO)
    assert not rec.left_out and "(0.6 s without a complete row): the record is identified as separate" in rec.warnings[0]
    assert [s.n_samples for s in rec.segments] == [700]


def test_a_gap_in_a_jittered_log_is_bridged_on_the_resampled_grid(tests, clean_score, tmp_path):
    """4 % jitter and 40 rows lost in the valve step's transient: resampled and bridged, one record whose
    samples not measured are the gap's (and the one the interpolation reaches across its edge); the model
    is the clean records'."""
    paths = []
    for k, (e, (t, u, y)) in enumerate(zip(tests, _jittered(tests, 0.04))):
        p = tmp_path / f"{e.source}.csv"
        p.write_text(_text(Experiment(np.arange(t.size), u, y), stamps=[f"{v:.4f}" for v in t],
                           drop=set(range(90, 130)) if k == 0 else ()))
        paths.append(p)
    exps, said = _segments(paths)
    # (the resampled grid ends within a sample of the last jittered time)
    assert all(abs(e.n_samples - 1500) <= 1 for e in exps) and len(said) == 1 and "bridged" in said[0]
    lost = np.flatnonzero(exps[0].missing)
    assert 40 <= lost.size <= 42 and lost[0] >= 89 and lost[-1] <= 130
    assert "resampled onto a uniform 1 s grid" in exps[0].notes[0]
    assert abs(_score(exps) - clean_score) < 1.0
