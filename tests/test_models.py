import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from erakit import ModelError, ModelFileError, StateSpaceModel, load_model
from erakit.models import model_from_dict


def random_stable(rng, n, p, q, dt=1.0):
    A = rng.normal(size=(n, n))
    A = 0.9 * A / max(1e-9, np.max(np.abs(np.linalg.eigvals(A))))
    return StateSpaceModel(A, rng.normal(size=(n, q)), rng.normal(size=(p, n)), rng.normal(size=(p, q)), dt=dt)


def test_shapes_are_checked():
    with pytest.raises(ModelError, match=r"B has shape"):
        StateSpaceModel(np.eye(2), np.ones((3, 1)), np.ones((1, 2)), [[0.0]], dt=1.0)
    with pytest.raises(ModelError, match="dt"):
        StateSpaceModel([[0.5]], [[1]], [[1]], [[0]], dt=-1.0)
    with pytest.raises(ModelError, match="NaN"):
        StateSpaceModel([[np.nan]], [[1]], [[1]], [[0]], dt=1.0)


def test_markov_simulate_and_step_agree(rng):
    m = random_stable(rng, 4, 2, 3)
    h = m.markov_parameters(30)
    np.testing.assert_allclose(h[0], m.D, rtol=1e-12)
    np.testing.assert_allclose(h[3], m.C @ m.A @ m.A @ m.B, rtol=1e-12)
    u = np.zeros((30, 3))
    u[0, 1] = 1.0
    np.testing.assert_allclose(m.simulate(u), h[:, :, 1], atol=1e-12)
    np.testing.assert_allclose(m.step_response(30), np.cumsum(h, axis=0), atol=1e-12)


def test_dc_gain_and_integrator_refusal():
    m = StateSpaceModel([[0.5]], [[1.0]], [[1.0]], [[0.0]], dt=1.0)
    assert m.dc_gain()[0, 0] == pytest.approx(2.0, rel=1e-14)
    integ = StateSpaceModel([[1.0]], [[1.0]], [[1.0]], [[0.0]], dt=1.0)
    with pytest.raises(ModelError, match="integrator"):
        integ.dc_gain()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 5))
def test_d2c_c2d_round_trip(seed, n):
    rng = np.random.default_rng(seed)
    # continuous, stable, distinct poles
    A = -np.diag(rng.uniform(0.05, 2.0, n)) + 0.1 * rng.normal(size=(n, n))
    c = StateSpaceModel(A - 0.5 * np.eye(n) * (np.max(np.linalg.eigvals(A).real) > -0.05), rng.normal(size=(n, 2)),
                        rng.normal(size=(2, n)), np.zeros((2, 2)), dt=0.0)
    d = c.c2d(0.5)
    back = d.d2c()
    f = [0.01, 0.1, 0.5]
    np.testing.assert_allclose(back.frequency_response(f), c.frequency_response(f), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.sort_complex(back.poles()), np.sort_complex(c.poles()), rtol=1e-8, atol=1e-10)


def test_d2c_refuses_aliased_and_integrator_poles():
    with pytest.raises(ModelError, match="negative real"):
        StateSpaceModel([[-0.5]], [[1]], [[1]], [[0]], dt=1.0).d2c()
    with pytest.raises(ModelError, match="z = 1"):
        StateSpaceModel([[1.0]], [[1]], [[1]], [[0]], dt=1.0).d2c()


def test_modal_table_time_constants_and_pairs():
    s = np.array([-1 / 45, -1 / 90])
    w, z = 2 * np.pi * 2.0, 0.02
    A = np.zeros((4, 4))
    A[0, 0], A[1, 1] = s
    A[2:, 2:] = [[0, 1], [-w * w, -2 * z * w]]
    c = StateSpaceModel(A, np.ones((4, 1)), np.ones((1, 4)), [[0.0]], dt=0.0)
    for m in (c, c.c2d(0.01)):
        modes = m.modes()
        assert [x.kind for x in modes] == ["real", "real", "complex"]
        np.testing.assert_allclose(modes.time_constants_s, [45, 90], rtol=1e-9)
        assert modes[2].frequency_hz == pytest.approx(2.0, rel=1e-9)
        assert modes[2].damping_ratio == pytest.approx(0.02, rel=1e-8)
    assert "tau = 90" in str(modes) or "90" in str(modes)


def test_delays_shift_markov_and_simulation(rng):
    m = random_stable(rng, 3, 2, 2)
    md = m.replace(input_delay_s=[2.0, 0.0], output_delay_s=[0.0, 3.0])
    h, hd = m.markov_parameters(40), md.markov_parameters(40)
    np.testing.assert_allclose(hd[2:, 0, 0], h[:-2, 0, 0])
    np.testing.assert_allclose(hd[5:, 1, 0], h[:-5, 1, 0])
    np.testing.assert_allclose(hd[3:, 1, 1], h[:-3, 1, 1])
    assert np.all(hd[:3, 1, 1] == 0)
    u = rng.normal(size=(40, 2))
    y = md.simulate(u, deviation=True)
    y_conv = np.array([sum(hd[i] @ u[k - i] for i in range(k + 1)) for k in range(40)])
    np.testing.assert_allclose(y, y_conv, atol=1e-10)
    aug = md.with_delays_as_states()
    assert not aug.has_delays and aug.n_states == 3 + 2 + 3
    np.testing.assert_allclose(aug.markov_parameters(40), hd, atol=1e-12)
    with pytest.raises(ModelError, match="whole multiples"):
        m.replace(input_delay_s=[0.5, 0.0])


def test_frequency_response_includes_delay():
    m = StateSpaceModel([[0.5]], [[1.0]], [[1.0]], [[0.0]], dt=1.0, output_delay_s=[2.0])
    f = np.array([0.1])
    z = np.exp(2j * np.pi * 0.1)
    np.testing.assert_allclose(m.frequency_response(f)[0, 0, 0], z ** -2 / (z - 0.5), rtol=1e-12)


def test_control_round_trip(rng):
    control = pytest.importorskip("control")
    m = random_stable(rng, 3, 2, 2).replace(inputs=["a", "b"], outputs=["x", "y"])
    sys = m.to_control()
    assert sys.dt == 1.0 and list(sys.input_labels) == ["a", "b"]
    back = StateSpaceModel.from_control(sys)
    np.testing.assert_allclose(back.markov_parameters(10), m.markov_parameters(10), atol=1e-12)
    delayed = m.replace(output_delay_s=[1.0, 0.0])
    np.testing.assert_allclose(StateSpaceModel.from_control(delayed.to_control()).markov_parameters(12),
                               delayed.markov_parameters(12), atol=1e-12)
    with pytest.raises(ValueError, match="dt"):
        StateSpaceModel.from_control(control.ss([[0.5]], [[1]], [[1]], [[0]], True))


def test_json_round_trip(tmp_path, rng):
    m = random_stable(rng, 3, 2, 2).replace(u0=[1, 2], y0=[3, 4], output_delay_s=[2.0, 0.0],
                                            provenance={"method": "test"})
    path = m.save(tmp_path / "m.json")
    obj = json.loads(path.read_text())
    assert obj["format"] == "erakit-model/1" and obj["output_delay"] == [2, 0]
    back = load_model(path)
    np.testing.assert_allclose(back.markov_parameters(15), m.markov_parameters(15), atol=1e-12)
    np.testing.assert_allclose(back.y0, [3, 4])


@pytest.mark.parametrize("field", ["format", "dt", "A", "B", "C", "D", "u0", "y0", "inputs", "outputs",
                                   "input_delay", "output_delay", "modes", "provenance", "hankel_singular_values"])
def test_model_file_missing_field(field, rng):
    obj = random_stable(rng, 2, 1, 1).to_dict()
    del obj[field]
    with pytest.raises(ModelFileError, match=repr(field)):
        model_from_dict(obj)


@pytest.mark.parametrize("field,value,match", [
    ("format", "other/1", "format"), ("dt", 0, "dt"), ("B", [[1.0]], "'B' has shape"),
    ("u0", [1, 2, 3], "u0"), ("input_delay", [0.5], "whole numbers"), ("A", [[1, 2], [3]], "A"),
])
def test_model_file_bad_field(field, value, match, rng):
    obj = random_stable(rng, 2, 1, 1).to_dict()
    obj[field] = value
    with pytest.raises(ModelFileError, match=match):
        model_from_dict(obj)


def test_model_file_not_json(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_model(p)
    with pytest.raises(ModelFileError, match="cannot read"):
        load_model(tmp_path / "missing.json")


def test_simulation_by_blocks_matches_the_sample_loop(rng):
    # modal blocks (real, pair), a Jordan block and a coupled 3-state block, from a nonzero state
    from scipy.linalg import block_diag

    A = block_diag([[0.97]], [[0.8, -0.3], [0.3, 0.8]], [[0.9, 1.0], [0.0, 0.9]], 0.4 * rng.standard_normal((3, 3)),
                   [[-0.5]])
    n = A.shape[0]
    B, C, D = rng.standard_normal((n, 2)), rng.standard_normal((2, n)), rng.standard_normal((2, 2))
    u, x0 = rng.standard_normal((400, 2)), rng.standard_normal(n)
    X, x = np.empty((400, n)), x0.copy()
    for k in range(400):
        X[k] = x
        x = A @ x + B @ u[k]
    y = X @ C.T + u @ D.T
    sim = StateSpaceModel(A, B, C, D, dt=1.0).simulate(u, x0=x0, deviation=True)
    np.testing.assert_allclose(sim, y, rtol=0, atol=1e-11 * np.abs(y).max())


def test_coupled_groups_are_the_connected_components(rng):
    from scipy.sparse.csgraph import connected_components

    from erakit.models import coupled_groups
    for n, density in ((1, 0.0), (7, 0.1), (60, 0.02), (300, 0.004)):
        A = (rng.random((n, n)) < density) * rng.standard_normal((n, n)) + np.diag(rng.random(n) < 0.5)
        n_comp, label = connected_components((A != 0) | (A.T != 0), directed=False)
        expected = sorted(tuple(np.flatnonzero(label == c)) for c in range(n_comp))
        assert sorted(tuple(g) for g in coupled_groups(A)) == expected


def test_innovations_gain_round_trips_and_is_dropped_with_the_basis(tmp_path, rng):
    m = random_stable(rng, 3, 2, 2)
    K = rng.normal(size=(3, 2))
    S = np.array([[2.0, 0.3], [0.3, 1.0]])
    mk = m.replace(noise_gain=K, innovations_covariance=S)
    back = load_model(mk.save(tmp_path / "k.json"))
    np.testing.assert_allclose(back.noise_gain, K)
    np.testing.assert_allclose(back.innovations_covariance, S)
    # the old format without the keys still loads, with no gain
    assert load_model(m.save(tmp_path / "plain.json")).noise_gain is None
    # a change of D keeps the gain; a new A (another basis, or c2d's meaning) drops it
    assert mk.replace(D=np.zeros((2, 2))).noise_gain is not None
    assert mk.replace(A=0.5 * m.A).noise_gain is None
    with pytest.raises(ModelError, match="noise_gain"):
        m.replace(noise_gain=np.ones((2, 2)))
    with pytest.raises(ModelError, match="positive semi-definite"):
        m.replace(noise_gain=K, innovations_covariance=[[1.0, 0.0], [0.0, -1.0]])
    obj = mk.to_dict()
    del obj["innovations_covariance"]
    with pytest.raises(ModelFileError, match="come together"):
        model_from_dict(obj)


@pytest.mark.parametrize("how,match", [
    ("utf16", "not UTF-8 text"), ("latin1", "not UTF-8 text"), ("pickle", "not UTF-8 text|not valid JSON"),
    ("deep", "nests deeper than 64 levels"), ("bigint", "integer of 4301 digits"),
    ("dt1e400", "'dt' must be a number of seconds"), ("delay1e400", "'output_delay' must hold"),
    ("delay1e6", "from 0 to 10000"), ("string", "numbers only"), ("bool", "numbers only"),
    ("duplicate", "'format' appear more than once"), ("nan", "NaN is not a JSON number"),
    ("states", "at most 2000 states"), ("fifo", "not a regular file"),
])
def test_model_file_hostile_inputs_get_one_clear_error(tmp_path, rng, how, match):
    import os
    import pickle

    m = random_stable(rng, 2, 1, 1)
    text = json.dumps(m.to_dict())
    p = tmp_path / "m.json"
    if how == "utf16":
        p.write_text(text, encoding="utf-16")
    elif how == "latin1":
        p.write_bytes(text.replace('"x"', '"\u00e9"').encode("latin-1") + b'\xe9')
    elif how == "pickle":
        p.write_bytes(pickle.dumps(m.to_dict()))
    elif how == "deep":
        p.write_text(text[:-1] + ', "x": ' + "[" * 5000 + "]" * 5000 + "}")
    elif how == "bigint":
        p.write_text(text.replace('"dt": 1.0', '"dt": ' + "9" * 4301))
    elif how == "dt1e400":
        p.write_text(text.replace('"dt": 1.0', '"dt": 1e400'))
    elif how == "delay1e400":
        p.write_text(text.replace('"output_delay": [0]', '"output_delay": [1e400]'))
    elif how == "delay1e6":
        p.write_text(text.replace('"output_delay": [0]', '"output_delay": [1000000]'))
    elif how == "string":
        obj = m.to_dict()
        obj["A"][0][0] = "0.5"
        p.write_text(json.dumps(obj))
    elif how == "bool":
        obj = m.to_dict()
        obj["D"][0][0] = True
        p.write_text(json.dumps(obj))
    elif how == "duplicate":
        p.write_text(text[:-1] + ', "format": "evil"}')
    elif how == "nan":
        p.write_text(text.replace('"dt": 1.0', '"dt": NaN'))
    elif how == "states":
        big = np.zeros((2001, 2001))
        obj = m.to_dict()
        obj.update(A=big.tolist(), B=np.zeros((2001, 1)).tolist(), C=np.zeros((1, 2001)).tolist())
        p.write_text(json.dumps(obj))
    elif how == "fifo":
        os.mkfifo(p)
    assert '"dt": 1.0' in text and '"output_delay": [0]' in text
    with pytest.raises(ModelFileError, match=match):
        load_model(p)


def test_delays_realized_as_states_are_bounded(rng):
    m = random_stable(rng, 2, 1, 1)
    assert m.replace(output_delay_s=[1000.0]).with_delays_as_states().n_states == 1002
    with pytest.raises(ModelError, match="would make 5002 states, above erakit's 2000"):
        m.replace(output_delay_s=[5000.0]).with_delays_as_states()


def test_modal_table_shows_indicators_only_where_era_gave_them():
    from erakit import identify
    from erakit.benchmark import simulate_step_tests

    tests = simulate_step_tests(noise="measurement", level=0.02)
    era_only, refined = identify(tests, refine=False).model, identify(tests).model
    assert "indicators" in str(era_only.modes()) and "EMAC=" in str(era_only.modes())
    # the refinement's modes carry intervals, not ERA's indicators: no empty column (the report's
    # modes table likewise: tests/test_cli.py)
    assert "indicators" not in str(refined.modes()) and not any(m.indicators for m in refined.modes())


def test_a_non_square_model_has_the_zeros_every_compression_keeps(rng):
    """A channel's own zero is no transmission zero of a non-square model: a 2x2 model with one output more
    has none (its channels' zeros, pooled, had been taken for its zeros, and a false right-half-plane warning
    came with them); where every output (input) shares a zero, it is the model's, to the pencil's accuracy."""
    from scipy.signal import tf2ss
    A = np.diag([0.9, 0.8, 0.7])
    B, C = rng.normal(size=(3, 2)), rng.normal(size=(2, 3))
    tall = StateSpaceModel(A, B, np.vstack([C, rng.normal(size=(1, 3))]), np.zeros((3, 2)), dt=1.0)
    assert tall.zeros().size == 0 and tall.is_minimum_phase()
    assert sum(z.size for row in tall.channel_zeros() for z in row) > 0     # the channels have zeros of their own
    wide = StateSpaceModel(A, np.hstack([B, rng.normal(size=(3, 1))]), C, np.zeros((2, 3)), dt=1.0)
    assert wide.zeros().size == 0
    # a zero at 1.5 (outside the unit circle) shared by both outputs, or both inputs, of a second-order channel
    a, b, c, d = tf2ss([1.0, -1.5], [1.0, -1.7, 0.72])
    for m in (StateSpaceModel(a, b, np.vstack([c, 2 * c]), np.vstack([d, 2 * d]), dt=1.0),
              StateSpaceModel(a, np.hstack([b, -3 * b]), c, np.hstack([d, -3 * d]), dt=1.0)):
        np.testing.assert_allclose(m.zeros(), [1.5], rtol=1e-8)
        assert not m.is_minimum_phase()
    # square models as before: the pencil's zeros, where the transfer matrix is singular
    sq = StateSpaceModel(A, B, C, np.zeros((2, 2)), dt=1.0)
    assert sq.zeros().size == 1
    for z in sq.zeros():
        G = C @ np.linalg.solve(z * np.eye(3) - A, B)
        assert abs(np.linalg.det(G)) < 1e-9 * np.linalg.norm(G) ** 2
