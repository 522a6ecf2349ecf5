"""The contract on hostile input: a result or erakit's own one-line error, never a traceback, a hang,
or a partial or lost file. Draws from ``erakit.benchmark.malformed``; ``benchmarks/hardening.py``
runs thousands of them."""

import hashlib
import os
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from erakit import ErakitError, analyze_experiment, load_model, load_recording
from erakit.benchmark import cooling_plant
from erakit.benchmark.malformed import malformed_csv, malformed_model
from erakit.cli import main

IO = dict(inputs=["valve", "speed"], outputs=["superheat", "power"])
SEEDS = st.integers(0, 2 ** 32 - 1)
FUZZ = settings(max_examples=300, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@FUZZ
@given(seed=SEEDS)
def test_csv_reader_gives_records_or_its_own_error(tmp_path, seed):
    data, family = malformed_csv(np.random.default_rng(seed))
    p = tmp_path / f"r{seed}.csv"
    p.write_bytes(data)
    try:
        rec = load_recording(p, **IO)
    except ErakitError as exc:
        assert str(exc) and "\n" not in str(exc), (family, str(exc))
        return
    for e in rec.segments:
        assert np.all(np.isfinite(e.u)) and np.all(np.isfinite(e.y)) and e.dt > 0, family
        try:
            analyze_experiment(e)
        except ErakitError as exc:
            assert "\n" not in str(exc), (family, str(exc))


@FUZZ
@given(seed=SEEDS)
def test_model_reader_gives_a_model_or_its_own_error(tmp_path, seed):
    base = cooling_plant(dt=1.0, output_delay_s=(2.0, 0.0)).to_dict()
    data, family = malformed_model(np.random.default_rng(seed), base)
    p = tmp_path / f"m{seed}.json"
    p.write_bytes(data)
    try:
        m = load_model(p)
    except ErakitError as exc:
        assert str(exc) and "\n" not in str(exc), (family, str(exc))
        return
    assert m.n_states <= 2000 and np.all(m.output_delay <= 10_000), family


def _digest(paths):
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths if p.is_file()}


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(out=st.sampled_from(["new", "model", "record", "same", "folder", "nofolder", "dev", "readonly"]),
       rep=st.sampled_from([None, "new2", "model", "same", "record"]))
def test_cli_outputs_never_overwrite_inputs_or_leave_partial_files(tmp_path_factory, out, rep, capsys):
    d = tmp_path_factory.mktemp("paths")
    model = d / "model.json"
    cooling_plant(dt=1.0).save(model)
    record = d / "rec.csv"
    from erakit.benchmark import simulate_step_tests

    simulate_step_tests(noise="measurement", level=0.02, n_samples=300)[0].to_csv(record)
    ro = d / "ro"
    ro.mkdir()
    names = {"new": d / "fit.csv", "new2": d / "r.html", "model": model, "record": record, "same": d / "fit.csv",
             "folder": d, "nofolder": d / "missing" / "x.csv", "dev": "/dev/null", "readonly": ro / "x.csv"}
    os.chmod(ro, 0o500)
    before = _digest([model, record])
    listing = set(os.listdir(d))
    argv = ["compare", str(model), str(record), "-o", str(names[out])]
    if rep is not None:
        argv += ["--report", str(names[rep])]
    try:
        code = main(argv)
    finally:
        os.chmod(ro, 0o700)
    _, err = capsys.readouterr()
    assert _digest([model, record]) == before  # inputs untouched, whatever happened
    leftovers = {f for f in os.listdir(d) if f.endswith(".tmp")} | {f for f in os.listdir(ro) if f.endswith(".tmp")}
    assert not leftovers
    writable = ("new", "new2", "same") + (("readonly",) if os.geteuid() == 0 else ())  # root writes through 0500
    fine = out in writable and (rep is None or rep in writable and names[rep] != names[out])
    assert (code == 0) == fine, (out, rep, err)
    if code == 0:
        assert all(Path(names[k]).is_file() for k in (out, rep) if k is not None)
    else:
        assert code == 2 and err.count("\n") == 1 and err.startswith("erakit: error: "), err
        assert set(os.listdir(d)) == listing and not os.listdir(ro)  # nothing was written
    if out == "same" and rep == "same":
        assert code == 2 and "same file" in err


def test_identify_refuses_what_it_cannot_use_in_one_line(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for _ in range(25):
        data, family = malformed_csv(rng)
        p = tmp_path / "r.csv"
        p.write_bytes(data)
        code = main(["identify", str(p), "--inputs", "valve,speed", "--outputs", "superheat,power",
                     "-o", str(tmp_path / "m.json"), "--no-refine"])
        _, err = capsys.readouterr()
        if code == 0:
            (tmp_path / "m.json").unlink()
        else:
            assert code == 2 and err.count("\n") == 1 and err.startswith("erakit: error: "), (family, err)
            assert not (tmp_path / "m.json").exists()



def test_the_draws_that_once_broke_identify_now_keep_the_contract(tmp_path, capsys):
    # benchmarks/hardening.py (seed 0) found these: a step test ending 4 samples after its step (the
    # end-of-record check indexed past it) and a fit whose gain ratio overflowed the damping update
    rng = np.random.default_rng(0)
    for k in range(1668):
        data, family = malformed_csv(rng)
        if k not in (344, 1146, 1667):
            continue
        p = tmp_path / f"draw{k}.csv"
        p.write_bytes(data)
        code = main(["identify", str(p), "--inputs", "valve,speed", "--outputs", "superheat,power",
                     "-o", str(tmp_path / f"m{k}.json")])
        _, err = capsys.readouterr()
        assert code in (0, 2) and (code == 0 or err.count("\n") == 1), (k, family, err)
