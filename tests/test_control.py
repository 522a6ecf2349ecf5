"""Pairing analysis, controller design and closed-loop verification.

The closed-loop target test designs on a 4-state reduction and closes the loop on the
true 6-state plant with its 7 s / 3 s sensor dead times, the issue's setting (the
identified-model version is in benchmarks/control_issue.py).
"""

import json

import numpy as np
import pytest

from erakit import ModelError, ParameterError, StateSpaceModel
from erakit.benchmark import cooling_plant
from erakit.closed_loop import (Scenario, capacity_step, control_study, linearize_mpc, loop_margins,
                                simulate_loop)
from erakit.control import Limits, design_lqi, design_mpc, design_pi, interaction
from erakit.reduction import reduce


@pytest.fixture(scope="module")
def plant73():
    return cooling_plant(dt=1.0, output_delay_s=(7.0, 3.0))


@pytest.fixture(scope="module")
def rom4(plant73):
    return reduce(plant73, 4, method="dc-matched").model


def test_rga_formula_rows_sum_to_one_and_pairing():
    G = cooling_plant(dt=1.0)
    ia = interaction(G)
    g = G.dc_gain()
    lam11 = g[0, 0] * g[1, 1] / (g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0])
    assert ia.rga_dc[0, 0] == pytest.approx(lam11, rel=1e-12)
    np.testing.assert_allclose(ia.rga.sum(axis=1), 1.0, atol=1e-10)   # rows and columns of an RGA sum to 1
    np.testing.assert_allclose(ia.rga.sum(axis=2), 1.0, atol=1e-10)
    assert ia.pairing == (0, 1)
    s = np.linalg.svd(g, compute_uv=False)
    assert ia.condition_number == pytest.approx(s[0] / s[1])
    np.testing.assert_allclose(np.abs(g @ ia.weak_input), s[1] * np.abs(ia.weak_output), rtol=1e-10)


def test_rga_picks_the_off_diagonal_pairing_when_the_diagonal_is_negative():
    m = StateSpaceModel(0.9 * np.eye(2), [[1, 2], [3, 1]], np.eye(2) * 0.1, np.zeros((2, 2)), dt=1.0)
    ia = interaction(m)
    assert ia.rga_dc[0, 0] < 0 and ia.pairing == (1, 0)


def test_rga_refuses_non_square():
    m = StateSpaceModel([[0.9]], [[1.0, 1.0]], [[1.0]], [[0.0, 0.0]], dt=1.0)
    with pytest.raises(ModelError, match="square"):
        interaction(m)


def test_simc_tuning_on_an_exact_fopdt_channel(plant73):
    pi = design_pi(plant73)
    loop = pi.details["loops"][0]  # valve -> superheat = -5.6 e^{-7s} / (45 s + 1), sampled
    assert loop["K"] == pytest.approx(-5.6, rel=1e-4)
    assert loop["tau_s"] == pytest.approx(45.0, rel=1e-3)
    assert loop["theta_s"] == pytest.approx(7.5, abs=0.05)  # 7 s + half a sample for the hold
    assert loop["Kc"] == pytest.approx(45 / (-5.6 * 15), rel=5e-3)
    assert loop["tau_I_s"] == pytest.approx(45.0, rel=1e-3)


@pytest.fixture(scope="module")
def capacity_runs(plant73, rom4):
    sc = capacity_step(plant73, seed=3)
    lim, ys = sc.limits_for(rom4), sc.y_scale()
    out = {"pi": simulate_loop(design_pi(rom4), plant73, sc, design_model=rom4),
           "lqi": simulate_loop(design_lqi(rom4, limits=lim, y_scale=ys), plant73, sc, design_model=rom4),
           "mpc": simulate_loop(design_mpc(rom4, limits=lim, y_scale=ys), plant73, sc, design_model=rom4)}
    return sc, out


@pytest.mark.parametrize("design", ["lqi", "mpc"])
def test_capacity_step_targets_on_the_true_plant(capacity_runs, design):
    sc, runs = capacity_runs
    r, base = runs[design], runs["pi"]
    m = r.metrics
    assert r.stability["stable"] and r.stability["spectral_radius"] < 1
    assert m["power"]["settling_time_s"] is not None and m["power"]["settling_time_s"] <= 300
    after = r.t >= 100 + m["power"]["settling_time_s"]
    assert np.all(np.abs(r.y[after, 1] - 1650.0) <= 3.0)  # settled means: stays in the band to the end
    assert m["superheat"]["max_abs_error"] <= 1.0 and m["superheat"]["violations"] == 0
    assert r.y[:, 0].min() >= 3.0
    for u in ("valve", "speed"):
        assert m[u]["limit_violations"] == 0
    assert np.all(np.abs(np.diff(r.u[:, 1])) <= 0.5 + 1e-9) and np.all(np.abs(np.diff(r.u[:, 0])) <= 1 + 1e-9)
    assert m["superheat"]["iae"] <= 0.5 * base.metrics["superheat"]["iae"]


def test_mpc_solve_time_is_recorded_and_small(capacity_runs):
    m = capacity_runs[1]["mpc"].metrics
    assert m["qp_failures"] == 0
    assert m["qp_solve_ms_median"] < 100  # a 1 s sample leaves ample margin (measured: a few ms)


def _run_lti(ctrl, plant, r_abs, n):
    """Close the exported (Ak, Bk, Ck, Dk) around the plant by hand, no limits, no noise."""
    aug = plant.with_delays_as_states()
    x, s = np.zeros(aug.n_states), np.zeros(ctrl.Ak.shape[0])
    Y = np.zeros((n, plant.n_outputs))
    for k in range(n):
        y = aug.C @ x
        w = np.concatenate([r_abs[k] - ctrl.y0, y + plant.y0 - ctrl.y0])
        u = ctrl.Ck @ s + ctrl.Dk @ w
        s = ctrl.Ak @ s + ctrl.Bk @ w
        x = aug.A @ x + aug.B @ (u + ctrl.u0 - plant.u0)
        Y[k] = y + plant.y0
    return Y


def _free_scenario(plant, steps):
    return Scenario("free", 400.0, steps, np.full(2, -1e9), np.full(2, 1e9), np.full(2, 1e9),
                    np.full(2, -np.inf), np.zeros(2), np.array([1.0, 3.0]))


@pytest.mark.parametrize("design", ["pi", "lqi"])
def test_exported_controller_reproduces_the_simulated_loop(plant73, rom4, design, tmp_path):
    sc = _free_scenario(plant73, ((20.0, 1, 50.0), (150.0, 0, -0.5)))
    ctrl = design_pi(rom4) if design == "pi" else design_lqi(rom4, y_scale=[0.3, 30])
    res = simulate_loop(ctrl, plant73, sc, margins=False)
    Y = _run_lti(ctrl, plant73, res.reference, res.t.size)
    np.testing.assert_allclose(Y, res.y, atol=1e-8 * 1500)
    d = json.loads(ctrl.save(tmp_path / "ctrl.json").read_text())
    assert d["format"] == "erakit-controller/1" and np.array(d["Bk"]).shape[1] == 4
    np.testing.assert_array_equal(np.array(d["Ak"]), ctrl.Ak)


def test_unconstrained_mpc_equals_its_linearization(plant73, rom4):
    sc = _free_scenario(plant73, ((20.0, 1, 30.0),))
    mpc = design_mpc(rom4, limits=Limits.none(2, 2), y_scale=[0.3, 30])
    res = simulate_loop(mpc, plant73, sc, margins=False)
    lin = linearize_mpc(mpc)
    Y = _run_lti(lin, plant73, res.reference, res.t.size)
    np.testing.assert_allclose(Y, res.y, atol=1e-3)  # OSQP meets its optimum to ~1e-6 relative


def test_disk_margin_matches_the_siso_definition_on_a_grid():
    g = StateSpaceModel([[0.95]], [[1.0]], [[0.05]], [[0.0]], dt=1.0, output_delay_s=[3.0])
    ctrl = design_pi(g)
    st = loop_margins(ctrl, g)
    f = np.linspace(1e-6, 0.5, 20001)  # the PI's integrator sits at f = 0
    G = g.frequency_response(f)[:, 0, 0]
    Ak, Bky, Ck, Dky = ctrl.feedback()
    z = np.exp(2j * np.pi * f)
    K = np.array([(Ck @ np.linalg.solve(zi * np.eye(Ak.shape[0]) - Ak, Bky) + Dky)[0, 0] for zi in z])
    L = -K * G  # u = K y is positive feedback; L is the negative-feedback loop gain
    alpha = 1 / np.max(np.abs(1 / (1 + L) - 0.5))
    assert st["disk_margin"] == pytest.approx(alpha, rel=1e-4)


def test_limits_and_scenario_errors(plant73):
    with pytest.raises(ParameterError, match="u_min"):
        Limits.absolute(plant73, u_min=[50, 0], u_max=[40, 100], rate_max=[1, 1])
    with pytest.raises(ParameterError, match="operating point"):
        Limits.absolute(plant73, u_min=[45, 0], u_max=[100, 100], rate_max=[1, 1])
    three = StateSpaceModel(0.9 * np.eye(3), np.eye(3), np.eye(3), np.zeros((3, 3)), dt=1.0, y0=[1, 1, 1])
    with pytest.raises(ModelError, match="2 inputs"):
        capacity_step(three)
    with pytest.raises(ModelError, match="operating point"):
        capacity_step(cooling_plant(dt=1.0, operating_point=False))
    other = plant73.replace(outputs=("superheat", "capacity"))
    with pytest.raises(ModelError, match="signals"):
        control_study(plant73, plant=other)
    with pytest.raises(ModelError, match="discrete"):
        design_lqi(cooling_plant())
    with pytest.raises(ModelError, match="unstable"):
        design_pi(plant73.replace(A=plant73.A * 1.05))


def test_control_study_result_file_is_json_and_complete(plant73):
    st = control_study(plant73, design="lqi", reduce_to=4, plant=plant73)
    d = json.loads(json.dumps(st.to_dict()))
    assert d["design_model"]["order"] == 4 and d["design_model"]["full_order"] == 6
    assert d["design_model"]["reduction"]["hinf_error"] <= d["design_model"]["reduction"]["error_bound"] * (1 + 1e-7)
    assert d["controller"]["format"] == "erakit-controller/1"
    assert set(d["baseline_pi"]["metrics"]) == {"superheat", "power", "valve", "speed"}
    assert "superheat IAE" in st.summary()


def test_designs_refuse_a_mode_the_sampling_cannot_resolve():
    import scipy.linalg as la

    G = cooling_plant(dt=1.0)
    r, th = 0.999, 2 * np.pi * 0.45  # a barely damped pair at 0.45 Hz, Nyquist 0.5 Hz: noise, not plant
    A = la.block_diag(G.A, r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]))
    ghost = G.replace(A=A, B=np.vstack([G.B, 0.01 * np.ones((2, 2))]), C=np.hstack([G.C, 0.01 * np.ones((2, 2))]))
    for design in (design_pi, design_lqi):
        with pytest.raises(ModelError, match="cannot resolve .*0.45 Hz"):
            design(ghost)


def _with_noise_model(model):
    """``model`` with the innovations form of load noise on its inputs and white sensor noise."""
    import scipy.linalg as la
    Q = model.B @ model.B.T * 0.05
    R = np.diag([0.01, 4.0])
    P = la.solve_discrete_are(model.A.T, model.C.T, Q, R)
    S = model.C @ P @ model.C.T + R
    return model.replace(noise_gain=model.A @ P @ model.C.T @ np.linalg.inv(S), innovations_covariance=S)


def test_designs_take_the_model_noise_gain_for_their_observer():
    plant = cooling_plant(dt=1.0)
    mk = _with_noise_model(plant)
    lqi = design_lqi(mk, y_scale=[0.3, 30])
    assert lqi.details["observer"].startswith("the model's innovations gain")
    # the controller's estimator is the model's own one-step predictor: A - K C
    n = plant.n_states
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(lqi.F[:n, :n])),
                               np.sort_complex(np.linalg.eigvals(plant.A - mk.noise_gain @ plant.C)), atol=1e-8)
    # noise_std given: the assumed noise model, as without K
    assert design_lqi(mk, y_scale=[0.3, 30], noise_std=[0.1, 2.0]).details["observer"].startswith("Kalman")
    # the MPC's estimator with the noise model's cross-covariance is still what its linearization says
    mpc = design_mpc(mk, limits=Limits.none(2, 2), y_scale=[0.3, 30])
    assert mpc.observer.startswith("the model's innovations gain") and np.abs(mpc.predictor_extra).max() > 0
    sc = _free_scenario(plant, ((20.0, 1, 30.0),))
    res = simulate_loop(mpc, plant, sc, margins=False)
    np.testing.assert_allclose(_run_lti(linearize_mpc(mpc), plant, res.reference, res.t.size), res.y, atol=1e-3)
