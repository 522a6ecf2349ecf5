"""The shared real records (DaISy, ../shared/data/daisy): accepted, identified, and validated as the
README's split prescribes. The full table against the anchors is benchmarks/real_records.py."""

import json
from pathlib import Path

import numpy as np
import pytest

import erakit as ek
from erakit.validation import compare, fit_percent

DAISY = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "daisy"
pytestmark = pytest.mark.skipif(not (DAISY / "datasets.json").exists(),
                                reason=f"the DaISy records are not at {DAISY} (they live in ../shared)")


def _meta(name):
    return next(m for m in json.loads((DAISY / "datasets.json").read_text()) if m["name"] == name)


@pytest.mark.parametrize("name, floor", [
    # floors a little under the validation fits this session measured (benchmarks/real_records.py),
    # and above every anchor's but ARX's best order on heating_system (89.9)
    ("exchanger", 60.0), ("CD_player_arm", 67.5), ("heating_system", 85.0), ("dryer2", -37.0)])
def test_general_records_validate_on_their_last_third(name, floor):
    m = _meta(name)
    e = ek.load_csv(DAISY / m["files"][0], inputs=m["inputs"], outputs=m["outputs"])
    train, val = e.split(2 / 3)
    ident = ek.identify(train)                       # an input moving every sample is no longer refused
    assert compare(ident.model, val).fit.min() >= floor


def test_step_tests_that_step_at_their_first_sample_are_accepted():
    m = _meta("distill2")
    recs = [ek.load_csv(DAISY / f, inputs=m["inputs"], outputs=m["outputs"]) for f in m["files"][1:]]
    ident = ek.identify([r.part(0, 167) for r in recs])
    assert all(t.at_first_sample for t in ident.tests)
    assert any("the step acts from the first sample" in w for w in ident.warnings)
    s = ident.model.step_response(251)
    fits = [fit_percent(r.y - r.y[0], s[:, :, int(np.argmax(r.u[0]))]) for r in recs]
    assert np.min(fits) >= 50.0      # extrapolated to 251 samples; the best anchor gets 35 %


def test_dryer_fits_do_not_fall_apart_on_data_no_sensor_could_tell_apart():
    # outputs scaled by 1 + 1e-9 N(0, 1): the search may end elsewhere (the figures spread), but no copy
    # may end with a drift that pays only with slow modes the record cannot determine (they cancel the
    # drift and each other within the record: seed 2 validated at -1382 % that way, -1.1 % median)
    m = _meta("dryer2")
    e = ek.load_csv(DAISY / m["files"][0], inputs=m["inputs"], outputs=m["outputs"])
    train, val = e.split(2 / 3)
    rng = np.random.default_rng(2)
    copy = ek.Experiment(train.time, train.u, train.y * (1 + 1e-9 * rng.standard_normal(train.y.shape)),
                         inputs=train.inputs, outputs=train.outputs)
    ident = ek.identify(copy)
    assert compare(ident.model, val).fit.min() >= -37.0          # the best anchor: ARX, -38.4 %
    tau, half = ident.refinement.time_constant_interval()
    if "linear drift" in ident.model.provenance["operating_point"]:
        assert np.all(np.isfinite(half[tau > train.n_samples * train.dt / 3]))
