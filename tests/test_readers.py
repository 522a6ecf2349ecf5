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


def test_one_missing_row_splits_the_record_and_is_named(tests, clean_score, tmp_path):
    paths = _files(tmp_path, tests, step_valve={"stamps": _stamps(tests[0]), "drop": {700}})
    exps, said = _segments(paths)
    # file rows: the header is row 1, so sample 699 is row 701 and sample 701 (now) row 702
    assert "a gap after row 701 (2026-03-01 12:11:39) until row 702 (2026-03-01 12:11:41) (1 s without" in said[0]
    # after the gap the valve is held: that segment alone says nothing of the inputs (dropped, said)
    assert "rows 702-1500: no input moves between these gaps, segment dropped" in said[1]
    assert [e.n_samples for e in exps] == [700, 1500]
    assert abs(_score(exps) - clean_score) < 1.0


def test_ten_minutes_of_empty_cells(tests, clean_score, tmp_path):
    paths = _files(tmp_path, tests, step_speed={"blank": slice(850, 1450)})
    exps, said = _segments(paths)
    assert "a gap after row 851 (t=849 s) until row 1452 (t=1450 s) (600 s without a complete row)" in said[0]
    assert "rows 1452-1501: no input moves between these gaps, segment dropped" in said[1]
    assert [e.n_samples for e in exps] == [1500, 850]
    with pytest.raises(DataError, match="gap-free record: split the file at the gap .*erakit.load_recording"):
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
    gappy.iloc[300:320] = np.nan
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
    # day or month first with slashes cannot be told apart: not guessed
    ("time,valve,speed,superheat,power\n01/03/2026 12:00:00,40,55,8,1500\n01/03/2026 12:00:01,40,55,8,1500\n",
     "holds neither seconds nor timestamps erakit reads .e.g. '01/03/2026 12:00:00'.*01.03.2026 12:00:05"),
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
