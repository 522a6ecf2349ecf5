import json
from pathlib import Path

import numpy as np
import pytest

from erakit import Experiment, load_model
from erakit.benchmark import simulate_step_tests
from erakit.cli import main

IO = ["--inputs", "valve,speed", "--outputs", "superheat,power"]


@pytest.fixture
def step_files(tmp_path):
    return [str(e.to_csv(tmp_path / f"{e.source}.csv")) for e in simulate_step_tests()]


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_identify_auto_order(step_files, tmp_path, capsys):
    out = tmp_path / "model.json"
    rep = tmp_path / "r.html"
    code, stdout, err = run(["identify", *step_files, *IO, "--order", "auto", "-o", str(out),
                             "--report", str(rep)], capsys)
    assert code == 0, err
    m = load_model(out)
    assert m.n_states == 6 and m.inputs == ("valve", "speed")
    obj = json.loads(out.read_text())
    assert obj["provenance"]["input_files"] == step_files and len(obj["modes"]) == 6
    assert "order 6" in stdout and rep.read_text().startswith("<!DOCTYPE html>")


def test_simulate_round_trip(step_files, tmp_path, capsys):
    model = tmp_path / "m.json"
    assert main(["identify", *step_files, *IO, "-o", str(model)]) == 0
    out = tmp_path / "sim.csv"
    code, _, err = run(["simulate", str(model), step_files[0], "-o", str(out)], capsys)
    assert code == 0, err
    from erakit import load_csv
    sim = load_csv(out, inputs=["valve", "speed"], outputs=["superheat", "power"])
    meas = load_csv(step_files[0], inputs=["valve", "speed"], outputs=["superheat", "power"])
    np.testing.assert_allclose(sim.y, meas.y, atol=1e-6)


def one_line_error(code, out_path, err, match):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("erakit: error: "), err
    assert match in lines[0], lines[0]
    assert out_path is None or not out_path.exists()


def _csv(tmp_path, name, t, u, y):
    return str(Experiment(t, u, y, inputs=["valve", "speed"], outputs=["superheat", "power"]).to_csv(tmp_path / name))


@pytest.mark.parametrize("case,match", [
    ("nan", "no row has every named column filled"), ("text", "non-numeric"), ("column", "no column named 'power'"),
    ("nonuniform", "sampling interval varies by up to 50 %"), ("decreasing", "not strictly increasing"),
    ("single", "1 sample"), ("constant", "no input moves"),
    ("general", "speed never move in any record: OKID cannot tell their effect; add a record that excites them, "
                "or leave them out of the inputs"),
    ("fewsamples", "too few samples"),
    ("short", "needs 2001 Markov parameters"), ("missing", "cannot read"), ("order", "--order"),
])
def test_identify_bad_input(case, match, step_files, tmp_path, capsys):
    files = list(step_files)
    text = Path(files[0]).read_text()
    bad = tmp_path / "bad.csv"
    extra = []
    if case == "nan":  # the valve logger lost every sample
        lines = text.splitlines()
        bad.write_text("\n".join([lines[0]] + [",".join([r.split(",")[0], "", *r.split(",")[2:]]) for r in lines[1:]]))
    elif case == "text":
        lines = text.splitlines()
        lines[5] = lines[5].rsplit(",", 1)[0] + ",hot"
        bad.write_text("\n".join(lines))
    elif case == "column":
        bad.write_text(text.replace(",power", ",pwr", 1))
    elif case == "nonuniform":
        bad.write_text(text.replace("\n10,", "\n10.5,", 1))
    elif case == "decreasing":
        bad.write_text(text.replace("\n10,", "\n8,", 1))
    elif case == "single":
        bad.write_text("\n".join(text.splitlines()[:2]))
    elif case == "constant":
        t = np.arange(100.0)
        files = [_csv(tmp_path, "c.csv", t, np.tile([40.0, 55.0], (100, 1)), np.zeros((100, 2)))]
    elif case == "general":  # the valve moves twice, the speed never: OKID cannot see the speed
        t = np.arange(300.0)
        u = np.c_[np.where((t > 50) & (t < 150), 42.0, 40.0) + np.where(t > 200, 1.0, 0.0), np.full(300, 55.0)]
        files = [_csv(tmp_path, "g.csv", t, u, np.random.default_rng(0).normal(size=(300, 2)))]
    elif case == "fewsamples":  # a general record far too short for any observer
        t = np.arange(12.0)
        u = np.c_[40 + (t % 3 == 0), 55 + (t % 2 == 0)]
        files = [_csv(tmp_path, "f.csv", t, u, np.random.default_rng(0).normal(size=(12, 2)))]
    elif case == "short":
        extra = ["--rows", "1000", "--cols", "1000"]
    elif case == "missing":
        files = [str(tmp_path / "nothere.csv")]
    elif case == "order":
        extra = ["--order", "six"]
    if bad.exists():
        files = [str(bad), files[1]]
    out = tmp_path / "model.json"
    code, _, err = run(["identify", *files, *IO, "-o", str(out), *extra], capsys)
    one_line_error(code, out, err, match)


def test_simulate_bad_model_file(step_files, tmp_path, capsys):
    bad = tmp_path / "m.json"
    bad.write_text(json.dumps({"format": "erakit-model/1", "dt": 1.0}))
    out = tmp_path / "o.csv"
    code, _, err = run(["simulate", str(bad), step_files[0], "-o", str(out)], capsys)
    one_line_error(code, out, err, "missing field(s)")


def test_usage_errors_are_one_line(capsys):
    code, _, err = run(["identify", "x.csv"], capsys)
    one_line_error(code, None, err, "required")
    code, _, err = run(["bogus"], capsys)
    one_line_error(code, None, err, "invalid choice")


def test_demo_writes_report(tmp_path, capsys):
    code, out, err = run(["demo", "--out", str(tmp_path / "d")], capsys)
    assert code == 0, err
    page = (tmp_path / "d" / "report.html").read_text()
    for sid in ("data", "singular-values", "modes", "model-vs-data", "step-responses", "paper"):
        assert f'id="{sid}"' in page
    for k in range(4, 13):
        assert f"Figure {k}." in page
    assert "8.6478e+04" in page and "1.9499e+09" in page
    assert load_model(tmp_path / "d" / "model.json").n_states == 6
    # noise-free tests fit to rounding: the residual table does not call rounding errors coloured (it read
    # "white: NO", Ljung-Box p = 0, beside fits of 100.00 % and no warning)
    assert "n/a (exact fit)" in page and "<td>NO</td>" not in page


def test_identify_with_validation_and_report_sections(tmp_path, capsys):
    from erakit.report import SECTIONS
    fit = [str(e.to_csv(tmp_path / f"fit_{e.source}.csv"))
           for e in simulate_step_tests(noise="measurement", level=0.02, seed=0, output_delay_s=(7, 3))]
    held = str(simulate_step_tests(noise="measurement", level=0.02, seed=1, output_delay_s=(7, 3))[0]
               .to_csv(tmp_path / "held.csv"))
    out, rep = tmp_path / "m.json", tmp_path / "r.html"
    code, stdout, err = run(["identify", *fit, *IO, "-o", str(out), "--report", str(rep), "--validate", held],
                            capsys)
    assert code == 0, err
    assert "validation on" in stdout
    page = rep.read_text()
    for sid in SECTIONS:
        assert f'id="{sid}"' in page, sid
    obj = json.loads(out.read_text())
    assert obj["output_delay"] == [7, 3] and "dc_gain_ci95" in obj["uncertainty"]
    # the per-channel model won on BIC: the modes table names each mode's channel
    assert set(obj["uncertainty"]["time_constant_channels"]) == {
        "valve -> superheat", "speed -> superheat", "valve -> power", "speed -> power"}
    assert "<th>channel</th>" in page and "<td>valve -&gt; power</td>" in page
    # a refined model's modes have no ERA indicators: no empty columns for them, and a note why
    assert "<th>EMAC</th>" not in page and "belong to its realization" in page
    # measured tests: the residual tests apply
    assert "n/a (exact fit)" not in page and "Ljung-Box p" in page
    shared = tmp_path / "shared.json"
    code, stdout, err = run(["identify", *fit, *IO, "-o", str(shared), "--structure", "shared"], capsys)
    assert code == 0, err
    assert not any(json.loads(shared.read_text())["uncertainty"]["time_constant_channels"])


def test_validate_file_with_wrong_columns(step_files, tmp_path, capsys):
    bad = tmp_path / "v.csv"
    bad.write_text(Path(step_files[0]).read_text().replace("superheat", "sh", 1))
    out = tmp_path / "m.json"
    code, _, err = run(["identify", *step_files, *IO, "-o", str(out), "--validate", str(bad)], capsys)
    one_line_error(code, out, err, "no column named 'superheat'")


@pytest.fixture
def plant_file(tmp_path, capsys):
    path = tmp_path / "plant.json"
    code, out, err = run(["benchmark", "plant", "--dead-times", "7,3", "-o", str(path)], capsys)
    assert code == 0, err
    return path


def test_reduce_writes_a_discrete_model_of_the_asked_order(plant_file, tmp_path, capsys):
    out = tmp_path / "rom.json"
    code, stdout, err = run(["reduce", str(plant_file), "--order", "4", "--method", "dc-matched", "-o", str(out)],
                            capsys)
    assert code == 0, err
    rom, full = load_model(out), load_model(plant_file)
    assert rom.n_states == 4 and rom.dt == 1.0 and rom.output_delay_s.tolist() == [7.0, 3.0]
    np.testing.assert_allclose(rom.dc_gain(), full.dc_gain(), rtol=1e-10)
    assert "<= error <=" in stdout
    assert json.loads(out.read_text())["provenance"]["reduction"]["method"] == "dc-matched"


@pytest.mark.parametrize("args, match", [
    (["--order", "9"], "6 states"),
    (["--order", "2", "--method", "hankel"], "invalid choice"),
])
def test_reduce_bad_requests(plant_file, tmp_path, capsys, args, match):
    out = tmp_path / "rom.json"
    code, _, err = run(["reduce", str(plant_file), *args, "-o", str(out)], capsys)
    one_line_error(code, out, err, match)


def test_reduce_refuses_an_unstable_model(tmp_path, capsys):
    from erakit import StateSpaceModel

    bad = StateSpaceModel([[1.01]], [[1.0]], [[1.0]], [[0.0]], dt=1.0).save(tmp_path / "bad.json")
    out = tmp_path / "rom.json"
    code, _, err = run(["reduce", str(bad), "--order", "0", "-o", str(out)], capsys)
    one_line_error(code, out, err, "stable")


def test_control_lqi_writes_result_controller_and_report(plant_file, tmp_path, capsys):
    out, rep = tmp_path / "result.json", tmp_path / "control.html"
    code, stdout, err = run(["control", str(plant_file), "--design", "lqi", "--reduce", "4", "--plant",
                             str(plant_file), "-o", str(out), "--report", str(rep)], capsys)
    assert code == 0, err
    res = json.loads(out.read_text())
    ctrl = res["controller"]
    assert ctrl["format"] == "erakit-controller/1" and ctrl["dt"] == 1.0
    assert ctrl["controller_inputs"] == ["r_superheat", "r_power", "y_superheat", "y_power"]
    nk = len(ctrl["Ak"])
    assert np.array(ctrl["Bk"]).shape == (nk, 4) and np.array(ctrl["Ck"]).shape == (2, nk)
    assert res["stability"]["stable"] is True and res["design_model"]["order"] == 4
    assert "superheat IAE" in stdout and "pi" in stdout
    page = rep.read_text()
    for sid in ("control-summary", "closed-loop", "reduction", "controller", "interaction"):
        assert f'id="{sid}"' in page


def test_control_bad_input(plant_file, tmp_path, capsys):
    from erakit import StateSpaceModel

    other = load_model(plant_file).replace(outputs=("superheat", "capacity")).save(tmp_path / "other.json")
    out = tmp_path / "result.json"
    code, _, err = run(["control", str(plant_file), "--plant", str(other), "-o", str(out)], capsys)
    one_line_error(code, out, err, "signals")
    three = StateSpaceModel(0.9 * np.eye(3), np.eye(3), np.eye(3), np.zeros((3, 3)), dt=1.0,
                            y0=[1, 1, 1]).save(tmp_path / "three.json")
    code, _, err = run(["control", str(three), "-o", str(out)], capsys)
    one_line_error(code, out, err, "2 inputs")
    code, _, err = run(["benchmark", "plant", "--dead-times", "7.5,3", "-o", str(out)], capsys)
    one_line_error(code, out, err, "whole multiples")


def test_identify_and_fleet_offer_the_same_options(capsys):
    # one option list for both commands (they build one IdentifyOptions): no drift
    import re

    flags = {}
    for name in ("identify", "fleet"):
        with pytest.raises(SystemExit):
            main([name, "--help"])
        flags[name] = set(re.findall(r"(--[a-z][a-z-]+)", capsys.readouterr().out))
    shared = {"--order", "--method", "--rows", "--cols", "--svd", "--max-order", "--no-refine", "--no-dead-times",
              "--structure"}
    assert shared <= flags["identify"] and shared <= flags["fleet"]


def test_fleet_bad_option_is_one_line(tmp_path, capsys):
    man = tmp_path / "m.csv"
    man.write_text("unit,files,inputs,outputs\nu1,a.csv,valve,superheat\n")
    code, _, err = run(["fleet", str(man), "-o", str(tmp_path / "out"), "--order", "0"], capsys)
    assert code == 2 and err.strip().count("\n") == 0 and "--order must be a positive integer" in err


def test_compare_scores_a_record_that_starts_anywhere(tmp_path, capsys):
    from erakit.benchmark import simulate_random_binary_test

    rec = simulate_random_binary_test(seed=0, n_samples=3000)
    f = str(rec.to_csv(tmp_path / "rbs.csv"))
    model = tmp_path / "m.json"
    code, out, err = run(["identify", f, *IO, "-o", str(model), "--split", "0.67"], capsys)
    assert code == 0, err
    assert "validation on" in out and "[2010:3000]" in out
    val = float(out.split("validation on")[1].split("power ")[1].split(" %")[0])
    assert val > 90.0     # the held-out third, from its estimated initial state
    mid = str(rec.part(1500).to_csv(tmp_path / "mid.csv"))
    fit_csv, rep = tmp_path / "fit.csv", tmp_path / "cmp.html"
    code, out, err = run(["compare", str(model), mid, "-o", str(fit_csv), "--report", str(rep)], capsys)
    assert code == 0, err
    assert "initial state estimated" in out and fit_csv.read_text().startswith(
        "time,superheat_measured,power_measured,superheat_simulated,power_simulated")
    assert rep.read_text().startswith("<!DOCTYPE html>") and "Fit per output" in rep.read_text()
    code, out, _ = run(["compare", str(model), mid, "--initial-state", "zero"], capsys)
    assert code == 0 and "from rest" in out
    # k-step predictions: the random binary record's noise is white, so the model carries no noise gain and
    # predicts by simulating (said); the CSV gets the prediction columns
    code, out, err = run(["compare", str(model), mid, "--horizon", "5", "-o", str(fit_csv)], capsys)
    assert code == 0, err
    assert "5-step prediction fit (no noise model: the simulation)" in out
    assert fit_csv.read_text().splitlines()[0].endswith("superheat_predicted_5,power_predicted_5")
    code, _, err = run(["compare", str(model), mid, "--horizon", "0"], capsys)
    assert code == 2 and "horizon" in err and err.count("\n") == 1
    # a record of another day, 3 K and 400 W above the model's levels: scored at the model's operating
    # point the levels swamp the fit; with --offset estimate the record's own levels are fitted and said
    day = rec.part(1500)
    day = Experiment(day.time, day.u, day.y + [3.0, 400.0], inputs=day.inputs, outputs=day.outputs)
    other = str(day.to_csv(tmp_path / "day2.csv"))
    code, out, err = run(["compare", str(model), other], capsys)
    assert code == 0, err
    held = float(out.split("superheat ")[1].split(" %")[0])
    code, out, err = run(["compare", str(model), other, "--offset", "estimate", "--report", str(rep)], capsys)
    assert code == 0, err
    assert "output offsets estimated" in out and "scored at output levels" in out
    own = float(out.split("superheat ")[1].split(" %")[0])
    code, out, err = run(["compare", str(model), mid, "--offset", "estimate"], capsys)
    same_day = float(out.split("superheat ")[1].split(" %")[0])
    # the offsets take the shift exactly (least squares is invariant to it): the other day scores as the same
    assert abs(own - same_day) <= 0.01 and own > held + 50.0, (held, own, same_day)
    assert "output level, estimated" in rep.read_text()
    code, _, err = run(["compare", str(model), other, "--offset", "guess"], capsys)
    assert code == 2 and err.startswith("erakit: error:") and "--offset" in err and err.count("\n") == 1


@pytest.mark.parametrize("args, match", [
    (["--split", "1.5"], "split must be a fraction"),
    (["--split", "0.001"], "fewer than 2 samples"),
    # a step test's last third is its settled tail (it was refused as "no input moves in this record", a
    # record the user never made)
    (["--split", "0.67"], ("step_valve.csv[1005:1500] has no input change (a step test's settled tail: nothing "
                           "to score a model on); score step tests with --validate")),
])
def test_split_bad_values(step_files, tmp_path, capsys, args, match):
    code, _, err = run(["identify", *step_files, *IO, "-o", str(tmp_path / "m.json"), *args], capsys)
    assert code == 2 and match in err and err.count("\n") == 1 and not (tmp_path / "m.json").exists()


def test_compare_bad_input(step_files, tmp_path, capsys):
    model = tmp_path / "m.json"
    assert main(["identify", *step_files, *IO, "-o", str(model)]) == 0
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    bad.write_text("time,valve,speed\n0,1,2\n1,1,2\n")
    code, _, err = run(["compare", str(model), str(bad)], capsys)
    assert code == 2 and "superheat" in err and err.count("\n") == 1
    code, _, err = run(["compare", str(model), step_files[0], "-o", str(tmp_path / "x.csv"),
                        "--report", str(tmp_path / "x.csv")], capsys)
    assert code == 2 and "same file" in err and not (tmp_path / "x.csv").exists()


def test_a_wide_model_s_figures_are_laid_out_without_the_constrained_layout():
    # 30 panels: constrained layout took seconds per figure; fixed margins keep every panel and its
    # title inside the figure and below the figure's title (and raise no layout warning)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from erakit.plots import figure_png, plot_response_grid

    t = np.arange(50.0)
    y = np.tile(1 - np.exp(-t / 10), (6, 5, 1)).transpose(2, 0, 1)
    fig = plot_response_grid(t, [("model", y, "-")], [f"u{j}" for j in range(5)], [f"y{i}" for i in range(6)],
                             title="wide")
    assert figure_png(fig).startswith("data:image/png;base64,")
    renderer = FigureCanvasAgg(fig).get_renderer()
    top = fig._suptitle.get_window_extent(renderer).y0
    for ax in fig.axes:
        box = ax.get_position()
        assert 0 < box.x0 < box.x1 < 1 and 0 < box.y0 < box.y1 < 1
        assert ax.title.get_window_extent(renderer).y1 <= top


@pytest.mark.parametrize("values", [np.geomspace(50.0, 1.5, 12), np.geomspace(1e2, 1e-12, 22)])
def test_log_axes_label_their_decades_not_every_minor_tick(values):
    # a singular-value axis spanning 1.5 decades (the paper's Figure 10): matplotlib labelled its minor ticks
    # ("3x10^1 4x10^1 6x10^0 ..."), which ran into each other; the labels are major ticks, none overlapping
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from erakit.plots import plot_singular_values

    ax = plot_singular_values(values)
    renderer = FigureCanvasAgg(ax.figure).get_renderer()
    assert not any(t.get_text() for t in ax.yaxis.get_minorticklabels())
    shown = [t for t in ax.yaxis.get_majorticklabels() if t.get_text() and t.get_visible()
             and ax.get_ylim()[0] <= t.get_position()[1] <= ax.get_ylim()[1]]
    assert len(shown) >= 2
    boxes = sorted((t.get_window_extent(renderer) for t in shown), key=lambda b: b.y0)
    assert all(a.y1 <= b.y0 for a, b in zip(boxes, boxes[1:]))
