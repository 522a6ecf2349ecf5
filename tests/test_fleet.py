"""The fleet path on a real local Dask cluster: broken units reported, results as single runs, resumable."""

import contextlib
import json
import socket

import numpy as np
import pytest

from erakit import DataError, ParameterError
from erakit.benchmark.fleet import make_fleet
from erakit.cli import main
from erakit.fleet import identify_unit, read_manifest, run_fleet

OPTIONS = {}  # erakit identify's defaults


@contextlib.contextmanager
def _port_taken(port):
    """Port ``port`` in use while inside (held here where it was free)."""
    with socket.socket() as s:
        with contextlib.suppress(OSError):      # already in use: the same condition
            s.bind(("", port))
            s.listen()
        yield


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    # a good sensor (0.2 %) and short records keep the test short
    man = make_fleet(d / "in", units=6, broken_every=2, n_samples=600, seed=4, level=0.002)
    # a Dask dashboard already open on its default port must not stop a fleet (its cluster's HTTP server
    # warned and moved there, an error where warnings are errors; the fleet failed to start)
    with _port_taken(8787):
        res = run_fleet(man, d / "out", workers=2, options=OPTIONS, progress=False)
    return d, man, res


def test_broken_units_fail_with_their_reason_gaps_warn_and_the_others_succeed(fleet):
    _, man, res = fleet
    truth = json.loads((man.parent / "truth.json").read_text())
    reasons = {"frozen-sensor": "frozen", "no-step": "no input moves"}
    seen = set()
    for row in res.rows:
        kind = truth[row["unit"]]["broken"]
        seen.add(truth[row["unit"]]["expected"])
        if truth[row["unit"]]["expected"] == "failed":
            assert row["status"] == "failed" and reasons[kind] in row["error"], (kind, row["error"])
        else:
            assert row["status"] == "ok", row
            assert row["order"] >= 2 and row["fit_min_percent"] > 80, row
            assert ("a gap after row" in row["warning_messages"]) == (kind == "nan-gap"), row
    assert seen == {"ok", "warning", "failed"}
    assert res.n_ok == 4 and res.n_failed == 2


def test_fleet_rows_equal_a_single_identification(fleet):
    d, man, res = fleet
    units = {u.unit: u for u in read_manifest(man)}
    for row in [r for r in res.rows if r["status"] == "ok"][:1]:  # one is enough: the same function runs
        single = identify_unit(units[row["unit"]], OPTIONS)["row"]
        assert single["order"] == row["order"]
        assert abs(single["fit_min_percent"] - row["fit_min_percent"]) < 1e-9
        saved = json.loads((d / "out" / row["model_file"]).read_text())
        assert saved["format"] == "erakit-model/1"


def test_summary_tables_hold_every_unit(fleet):
    import pyarrow.parquet as pq

    d, _, res = fleet
    table = pq.read_table(d / "out" / "summary.parquet").to_pylist()
    assert [r["unit"] for r in table] == [r["unit"] for r in res.rows]
    assert {"status", "order", "fit_min_percent", "time_constants_s", "error", "dc_superheat_valve",
            "dead_time_power_s"} <= set(table[0])
    lines = (d / "out" / "summary.csv").read_text().splitlines()
    assert len(lines) == 7 and lines[0].startswith("unit,status")


def test_rerun_skips_done_units_and_redoes_a_missing_one(fleet):
    d, man, first = fleet
    again = run_fleet(man, d / "out", workers=1, options=OPTIONS, progress=False)
    assert again.n_done_now == 0 and again.n_skipped == 6
    ok = next(r["unit"] for r in first.rows if r["status"] == "ok")
    (d / "out" / "units" / f"{ok}.json").unlink()
    third = run_fleet(man, d / "out", workers=1, options=OPTIONS, progress=False)
    assert third.n_done_now == 1 and [r["unit"] for r in third.rows] == [r["unit"] for r in first.rows]


def test_bad_manifests(tmp_path, capsys):
    bad = tmp_path / "m.csv"
    bad.write_text("unit,files\nu1,a.csv\n")
    with pytest.raises(DataError, match="missing: inputs, outputs"):
        read_manifest(bad)
    bad.write_text("unit,files,inputs,outputs\nu1,a.csv,valve,superheat\nu1,b.csv,valve,superheat\n")
    with pytest.raises(DataError, match="twice"):
        read_manifest(bad)
    code = main(["fleet", str(tmp_path / "none.csv"), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "does not exist" in err[0]


def test_a_missing_data_file_fails_its_unit_only(tmp_path):
    man = make_fleet(tmp_path / "in", units=2, broken_every=0, n_samples=400, level=0.0)
    (tmp_path / "in" / "data" / "unit0001_speed.csv").unlink()
    rows = [identify_unit(u, OPTIONS)["row"] for u in read_manifest(man)]
    assert rows[0]["status"] == "ok" and np.isfinite(rows[0]["fit_min_percent"])
    assert rows[1]["status"] == "failed" and "unit0001_speed.csv" in rows[1]["error"]


def test_two_runs_on_one_folder_never_both_write(tmp_path):
    import fcntl

    man = make_fleet(tmp_path / "in", units=1, n_samples=300)
    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".erakit-fleet.lock", "a+") as held:  # as a running fleet holds it
        held.write("pid 1 on plant-server")
        held.flush()
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ParameterError, match=r"another erakit fleet run \(pid 1 on plant-server\) is writing"):
            run_fleet(man, out, workers=1, progress=False)
    assert not (out / "units").exists() or not any((out / "units").iterdir())
