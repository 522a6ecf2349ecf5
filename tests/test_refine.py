from dataclasses import replace

import numpy as np
import pytest

from erakit import Experiment, StateSpaceModel, analyze_experiment, identify, step_fit
from erakit.benchmark import simulate_step_tests
from erakit.markov import noise_domain
from erakit.refine import refine


def first_order_tests(seed, noise=0.02, n=400):
    """SISO z = 0.95, gain 2: a cheap plant for mechanism tests."""
    m = StateSpaceModel([[0.95]], [[0.1]], [[1.0]], [[0.0]], dt=1.0, u0=[0.0], y0=[3.0])
    t = np.arange(n, dtype=float)
    u = np.where(t >= 20, 1.0, 0.0)[:, None]
    rng = np.random.default_rng(seed)
    y = m.simulate(u) + noise * 2.0 * rng.standard_normal((n, 1))
    return m, Experiment(t, u, y)


def test_refinement_recovers_known_model():
    truth, e = first_order_tests(0)
    rough = StateSpaceModel([[0.9]], [[0.15]], [[1.0]], [[0.0]], dt=1.0, u0=[0.0], y0=[3.0])
    ref = refine(rough, [e], [analyze_experiment(e)], domain="raw")
    assert ref.cost < ref.initial_cost
    assert ref.model.poles()[0].real == pytest.approx(0.95, abs=2e-3)
    assert ref.model.dc_gain()[0, 0] == pytest.approx(2.0, rel=5e-3)
    assert ref.y0[0, 0] == pytest.approx(3.0, abs=0.01)


def test_interval_coverage_on_a_cheap_model():
    # 40 seeds: the 95 % intervals of tau and gain should hold the truth about 38 times
    hits_tau = hits_gain = 0
    tau_true = -1 / np.log(0.95)
    rough = StateSpaceModel([[0.93]], [[0.12]], [[1.0]], [[0.0]], dt=1.0, u0=[0.0], y0=[3.0])
    for seed in range(40):
        _, e = first_order_tests(seed, noise=0.05)
        ref = refine(rough, [e], [analyze_experiment(e)], domain="raw")
        tau, hw = ref.time_constant_interval()
        g, gh = ref.dc_gain_interval()
        hits_tau += abs(tau[0] - tau_true) <= hw[0]
        hits_gain += abs(g[0, 0] - 2.0) <= gh[0, 0]
    # binomial(40, 0.95): 34..40 holds with probability > 0.99
    assert 34 <= hits_tau <= 40 and 34 <= hits_gain <= 40


def test_noise_domain_detection():
    rng = np.random.default_rng(0)
    e = rng.standard_normal((2000, 1, 1))
    assert noise_domain(e) == "differenced"  # white noise on the Markov parameters
    assert noise_domain(np.diff(e, axis=0)) == "raw"  # differenced white output noise


def test_paper_noise_identification_is_refined(plant_d):
    ident = identify(simulate_step_tests(noise="paper", level=0.1, seed=0, n_samples=2051))
    assert ident.refinement is not None and ident.refinement.domain == "differenced"
    # one seed; the 10-seed median is measured by benchmarks/foundation.py
    assert step_fit(ident.model, plant_d).min() > 85.0
    g, hw = ident.refinement.dc_gain_interval()
    assert np.all(hw > 0) and g.shape == (2, 2)


def test_refine_can_be_switched_off():
    ident = identify(simulate_step_tests(noise="paper", level=0.1, seed=0, n_samples=2051), refine=False)
    assert ident.refinement is None


def test_step_deficit_sequence_is_exact_on_clean_data(plant_d):
    from erakit import markov_from_experiments
    from erakit.era import era_step_deficit
    from erakit.markov import step_deficit
    tests = simulate_step_tests(n_samples=3000)  # long enough that s_inf is reached to 1e-12
    est = markov_from_experiments(tests)
    g = step_deficit(est, tests)
    A, B, C = plant_d.A, plant_d.B, plant_d.C
    want = C @ np.linalg.matrix_power(A, 5) @ np.linalg.solve(np.eye(6) - A, B)
    np.testing.assert_allclose(g[5], want, atol=1e-9)
    m = era_step_deficit(est, g, order=6).model
    np.testing.assert_allclose(m.markov_parameters(200), plant_d.markov_parameters(200), atol=1e-8)


def test_measurement_noise_steps_take_the_deficit_path(plant_d):
    ident = identify(simulate_step_tests(noise="measurement", level=0.02, seed=0))
    assert ident.refinement is not None and ident.refinement.domain == "raw"
    assert ident.model.provenance["markov"] == "step deficit"
    # one seed; the 10-seed medians are measured by benchmarks/measurement_noise.py
    assert step_fit(ident.model, plant_d).min() > 90.0


def _simulator_case(raw, general, delays=True, white=None, d_free=((True, False), (False, False))):
    """Two records of a 2x2 model with a real mode, a pair, D and dead times (step or random inputs;
    ``general="mixed"``: one of each; ``"staircase"``: both inputs moving a few times from a first sample
    off zero, beside a step); ``white``: each output's whitening filter; ``d_free``: the free D entries."""
    from erakit._modal import layout_from
    from erakit._simulator import Simulator

    A = np.array([[0.9, 0, 0], [0, 0.8, -0.3], [0, 0.3, 0.8]])
    B = np.array([[1.0, 0.5], [0.4, -0.2], [0.1, 0.3]])
    C = np.array([[1.0, 0.5, -0.3], [0.2, 1.0, 0.7]])
    m = StateSpaceModel(A, B, C, [[0.1, 0], [0, 0]], dt=1.0, input_delay_s=[2.0, 0.0] if delays else [0.0, 0.0],
                        output_delay_s=[0.0, 3.0] if delays else [0.0, 0.0])
    rng = np.random.default_rng(1)
    n = 120
    steps = [np.outer(np.arange(n) >= 10, [1.0, 0]), np.outer(np.arange(n - 20) >= 5, [0, 2.0])]
    if general == "mixed":
        us = [rng.standard_normal((n, 2)), steps[1]]
    elif general == "staircase":      # piecewise constant: each change at its channel's dead time
        k = np.arange(n)[:, None]
        us = [0.5 + (k >= 15) * [1.0, 0.0] + (k >= 40) * [-2.0, 1.5] + (k >= 70) * [0.5, -1.0], steps[1]]
    elif general:
        us = [rng.standard_normal((n, 2)), rng.standard_normal((n - 20, 2))]
    else:
        us = steps
    ys = [m.simulate(u, deviation=True) + [1.0, -2.0] for u in us]
    lay, th, _ = layout_from(m, np.array(d_free), 2)
    if raw:
        th = np.concatenate([th, [1.0, -2.0, 1.0, -2.0]])
    return Simulator(lay, us, ys, m.input_delay, m.output_delay, raw, white=white), th


@pytest.mark.parametrize("raw", [True, False])
@pytest.mark.parametrize("general", [True, False, "mixed", "staircase"])
@pytest.mark.parametrize("delays", [True, False])
def test_simulator_reproduces_the_model_and_its_jacobian(raw, general, delays):
    sim, th = _simulator_case(raw, general, delays)
    # the modal parameters of the true model (and its offsets): the records are reproduced exactly
    assert np.abs(sim.residuals(th)).max() < 1e-10
    _assert_jacobian(sim, th + 0.01)


@pytest.mark.parametrize("general", [True, False])
@pytest.mark.parametrize("d_free", [((False, False), (False, False)), ((True, False), (True, False))])
def test_outputs_on_the_same_regressors_are_solved_at_once(general, d_free):
    """Shared modes without dead times, whitening or gaps, and the same free D columns on every output: one
    factorization solves all outputs' linear parameters (and projects the Jacobian); the numbers are the
    per-output solves' to rounding, the fit's optimum too."""
    from erakit._simulator import project, solve
    sim, th = _simulator_case(True, general, delays=False, d_free=d_free)
    assert sim.row_groups == [[0, 1]]
    at = th + 0.01
    got = project(sim, at)
    nonlin = np.flatnonzero(~sim.lin)
    fit = solve(sim, at, nonlin, np.ones((2, 2)), 30, 1e-12, 1e-12)
    sim.row_groups = [[0], [1]]
    want = project(sim, at)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got[3], want[3], rtol=1e-10, atol=1e-12)
    for b_got, b_want in zip(got[2], want[2]):      # the same row space
        np.testing.assert_allclose(b_got.T @ b_got, b_want.T @ b_want, atol=1e-10)
    alone = solve(sim, at, nonlin, np.ones((2, 2)), 30, 1e-12, 1e-12)
    np.testing.assert_allclose(fit[0], alone[0], rtol=1e-7, atol=1e-9)
    # with a dead time, or D free on one output only, the outputs' regressors differ: solved apart
    assert _simulator_case(True, general)[0].row_groups == [[0], [1]]
    assert _simulator_case(True, general, delays=False)[0].row_groups == [[0], [1]]


@pytest.mark.parametrize("case", ["shared", "apart", "whitened", "weighted"])
def test_projected_normal_matrix_is_that_of_the_projected_jacobian(case):
    """The solver's normal matrix and gradient, formed without the projected Jacobian, against that Jacobian
    formed explicitly (each output's model derivative weighted, minus its part in the regressors' span)."""
    from erakit._simulator import project, projected_normal, row_weights, weigh
    white = [np.array([1.0, -0.9]), np.array([1.0, -0.5])] if case == "whitened" else None
    d_free = ((False, False), (False, False)) if case in ("shared", "weighted") else ((True, False), (False, False))
    sim, th = _simulator_case(True, True, delays=case == "apart", white=white, d_free=d_free)
    scale = np.array([[0.3, 2.0], [0.3, 2.0]]) if case != "weighted" else np.array([[0.3, 2.0], [0.6, 1.0]])
    W = row_weights(sim, scale)
    at = th + 0.01
    nonlin = np.flatnonzero(~sim.lin)
    full, _, bases, R = project(sim, at, W)
    r = weigh(R, scale, W).ravel()
    G, g = projected_normal(sim, full, bases, nonlin, scale, W, r)
    D = sim.nonlinear(full, nonlin)
    D = D * W[None] if W is not None else D / scale[0][None, :, None]
    J = -np.concatenate([(D[:, a] - (D[:, a] @ V.T) @ V).T for a, V in enumerate(bases)], axis=0)
    assert (case == "shared") == all(b is bases[0] for b in bases)
    np.testing.assert_allclose(G, J.T @ J, rtol=1e-9, atol=1e-9 * np.abs(G).max())
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-8, atol=1e-9 * np.abs(g).max())


def test_least_squares_rows_takes_several_right_hand_sides():
    from erakit._numerics import least_squares_rows
    rng = np.random.default_rng(4)
    Phi, Y = rng.standard_normal((4, 50)), rng.standard_normal((3, 50))
    x = least_squares_rows(Phi, Y)[0]
    assert x.shape == (4, 3)
    for a in range(3):
        np.testing.assert_allclose(x[:, a], least_squares_rows(Phi, Y[a])[0], rtol=1e-12)
        np.testing.assert_allclose(x[:, a], np.linalg.lstsq(Phi.T, Y[a], rcond=None)[0], rtol=1e-10)
    # a dependent row: the SVD branch, the same minimum-norm solutions
    Phi[3] = Phi[0] + Phi[1]
    x = least_squares_rows(Phi, Y)[0]
    np.testing.assert_allclose(x, np.linalg.lstsq(Phi.T, Y.T, rcond=None)[0], rtol=1e-8, atol=1e-10)


def test_fir_is_the_filter_from_zero_history():
    from scipy.signal import lfilter

    from erakit._simulator import fir
    rng = np.random.default_rng(6)
    for c in ([1.0], [1.0, -0.9], [1.0, -1.2, 0.5, 0.1]):
        for shape in ((3, 2, 40), (40,), (2, 2)):
            x = rng.standard_normal(shape)
            np.testing.assert_allclose(fir(np.array(c), x), lfilter(c, [1.0], x, axis=-1), rtol=1e-13, atol=1e-14)


def _exact_whitening(c, r):
    """``r`` whitened by the inverse Cholesky factor of the full covariance of the autoregression ``c``
    (autocovariances from its impulse response), independently of the simulator's filter-and-start."""
    from scipy.linalg import cholesky, solve_triangular, toeplitz
    from scipy.signal import lfilter
    h = lfilter([1.0], c, np.r_[1.0, np.zeros(4999)])
    gamma = np.array([h[: h.size - j] @ h[j:] for j in range(r.size)])
    L = cholesky(toeplitz(gamma), lower=True)
    return solve_triangular(L, r, lower=True), 2 * np.sum(np.log(np.diag(L)))


@pytest.mark.parametrize("general", [True, False])
def test_whitened_simulator_is_the_exact_likelihood_of_autoregressive_noise(general):
    white = [np.array([1.0, -0.9]), np.array([1.0, -1.2, 0.5])]
    plain, th = _simulator_case(True, general)
    sim, _ = _simulator_case(True, general, white=white)
    at = th + 0.01
    # each output's residuals through the inverse Cholesky factor of its noise's covariance, record by
    # record: the exact Gaussian likelihood's whitening (log det included)
    parts = [[_exact_whitening(c, r[a]) for a, c in enumerate(white)] for r in plain.split(plain.residuals(at))]
    expect = np.hstack([np.vstack([w for w, _ in rec]) for rec in parts])
    assert np.abs(sim.residuals(at) - expect).max() < 1e-9
    from erakit._simulator import ar_start
    assert np.allclose([2 * ar_start(c)[1] for c in white], np.sum([[ld for _, ld in rec] for rec in parts], axis=0),
                       atol=1e-9)
    assert np.abs(sim.residuals(th)).max() < 1e-10       # the true model stays exact
    _assert_jacobian(sim, at)


def test_noise_autoregression_finds_the_colour_and_leaves_white_noise_white():
    from scipy.signal import lfilter

    from erakit.refine import noise_autoregression
    rng = np.random.default_rng(3)
    # two records; output 0 an AR(2), output 1 white: the order and coefficients of output 0 within their
    # sampling error (std about 1/sqrt(N) = 0.014), output 1 left white
    recs = []
    for n in (3000, 2000):
        e = rng.standard_normal((2, n))
        recs.append(np.vstack([lfilter([1.0], [1.0, -1.5, 0.7], e[0]), e[1]]))
    filters, gain = noise_autoregression(recs)
    assert filters[0].size == 3 and np.abs(filters[0] - [1.0, -1.5, 0.7]).max() < 0.05
    assert filters[1].tolist() == [1.0] and gain[1] < 10.0 and gain[0] > 1000.0


def test_noise_colour_is_the_long_run_over_the_changes_std():
    from scipy.signal import lfilter

    from erakit.refine import noise_colour
    e = np.random.default_rng(2).standard_normal(400_000)
    filters = [[1.0, -0.9], [1.0], [1.0, -1.6, 0.7]]
    got = noise_colour(filters, 3)
    assert got[1] == 1.0
    for k in (0, 2):
        # the long-run std sigma_e / |A(1)| over the std of the changes / sqrt(2), the latter simulated
        # (400,000 samples: within 0.5 %)
        v = lfilter([1.0], filters[k], e)
        assert abs(got[k] / (1 / abs(sum(filters[k])) / (np.std(np.diff(v)) / np.sqrt(2))) - 1) < 5e-3


def test_unit_root_statistic_tells_a_random_walk_from_a_slow_autoregression():
    from scipy.signal import lfilter

    from erakit.refine import unit_root_t
    rng = np.random.default_rng(5)
    # two records of 1,500 samples per output: a random walk (the Dickey-Fuller t-value is then above its
    # 1 % critical value -3.43 but for a few % of the draws: 5 of 200 seeds) and an AR(1) of 0.95 (-9 here)
    walk = [np.cumsum(rng.standard_normal((1, 1500)), axis=1) for _ in range(2)]
    ar = [lfilter([1.0], [1, -0.95], rng.standard_normal((1, 2500)), axis=1)[:, 1000:] for _ in range(2)]
    assert unit_root_t(walk, [0])[0] > -3.43
    assert unit_root_t(ar, [0])[0] < -5.0
    assert unit_root_t(ar, [2])[0] < -4.0          # augmented by lagged differences it needs none of


def _assert_jacobian(sim, at, skip=()):
    """The analytic Jacobian at ``at`` against central differences (whose error is O(h^2))."""
    J = sim.jacobian(at)
    h = 1e-6
    for k in range(at.size):
        if k in skip:
            continue
        step = np.zeros(at.size)
        step[k] = h
        fd = (sim.residuals(at + step) - sim.residuals(at - step)) / (2 * h)
        assert np.abs(fd - J[:, :, k]).max() <= 1e-6 * max(1.0, np.abs(J[:, :, k]).max()), k


def test_levenberg_marquardt_solves_rosenbrock():
    from erakit._numerics import levenberg_marquardt

    def fun(x):
        return np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])

    def jac(x):
        return np.array([[-20 * x[0], 10.0], [-1.0, 0.0]])

    x, nfev = levenberg_marquardt(fun, jac, np.array([-1.2, 1.0]), max_nfev=200, ftol=1e-15, xtol=1e-12)
    np.testing.assert_allclose(x, [1.0, 1.0], atol=1e-8)
    assert nfev < 200


def test_screening_fit_without_covariance_claims_no_interval():
    truth, e = first_order_tests(0)
    rough = StateSpaceModel([[0.9]], [[0.15]], [[1.0]], [[0.0]], dt=1.0, u0=[0.0], y0=[3.0])
    full = refine(rough, [e], [analyze_experiment(e)], domain="raw")
    quick = refine(rough, [e], [analyze_experiment(e)], domain="raw", covariance=False)
    assert quick.cost == pytest.approx(full.cost, rel=1e-9)
    assert np.isfinite(full.time_constant_interval()[1]).all()
    assert np.isinf(quick.time_constant_interval()[1]).all() and np.isnan(quick.covariance).all()


def _channel_case():
    """A 2x2 transfer-function matrix: one pole in (0, 0), a pair in (0, 1), two real poles in (1, 0),
    and (1, 1) sharing (0, 0)'s pole value exactly; raw step records of both inputs, with dead times."""
    A = np.zeros((6, 6))
    A[0, 0], A[1:3, 1:3], A[3, 3], A[4, 4], A[5, 5] = 0.9, [[0.8, -0.3], [0.3, 0.8]], 0.95, 0.7, 0.9
    B = np.zeros((6, 2))
    B[0, 0], B[1:3, 1], B[3, 0], B[4, 0], B[5, 1] = 1.0, [0.4, 0.1], 0.5, -0.3, 0.2
    C = np.zeros((2, 6))
    C[0, 0], C[0, 1:3], C[1, 3], C[1, 4], C[1, 5] = 1.0, [1.0, 0.5], 1.0, 2.0, 1.5
    return StateSpaceModel(A, B, C, np.zeros((2, 2)), dt=1.0, output_delay_s=[1.0, 2.0])


def test_channel_structure_is_read_from_the_zeros_even_with_a_shared_pole_value():
    from erakit._modal import layout_from

    lay, th, fixed = layout_from(_channel_case(), np.zeros((2, 2), bool), 2)
    # every mode connects one input to one output, including the two modes with z = 0.9
    assert lay.outs.sum(axis=1).tolist() == [1] * 5 and lay.ins.sum(axis=1).tolist() == [1] * 5
    channels = sorted((int(np.argmax(o)), int(np.argmax(i)), k) for o, i, k in zip(lay.outs, lay.ins, lay.kinds))
    assert channels == [(0, 0, "real"), (0, 1, "pair"), (1, 0, "real"), (1, 0, "real"), (1, 1, "real")]
    # identifiable parameters: real mode 2 (pole, residue), pair 4, per output its 2 offsets
    assert lay.free_per_output().tolist() == [2 + 4 + 2, 2 + 2 + 2 + 2]
    # no input-vector entry is a parameter (the one nonzero is fixed for scale) and masked ones are fixed
    assert int((~fixed).sum()) == 5 + 1 + 5 + 1  # poles (a pair has two), one residue each (a pair two)


@pytest.mark.parametrize("raw", [True, False])
@pytest.mark.parametrize("general", [False, True])
def test_simulator_jacobian_of_a_channel_model(raw, general):
    from erakit._modal import layout_from
    from erakit._simulator import Simulator

    m = _channel_case()
    n = 150
    us = [np.outer(np.arange(n) >= 10, [1.0, 0]), np.outer(np.arange(n - 30) >= 5, [0, 2.0])]
    if general:     # both inputs moving at every sample: each channel's mode filters its own input only
        rng = np.random.default_rng(8)
        us = [rng.standard_normal((n, 2)), rng.standard_normal((n - 30, 2))]
    ys = [m.simulate(u, deviation=True) + [1.0, -2.0] for u in us]
    lay, th, fixed = layout_from(m, np.zeros((2, 2), bool), 2)
    if raw:
        th = np.concatenate([th, [1.0, -2.0, 1.0, -2.0]])
    sim = Simulator(lay, us, ys, m.input_delay, m.output_delay, raw)
    assert np.abs(sim.residuals(th)).max() < 1e-10
    # output 0 is linear in its two modes' residues only (and its offsets), not in output 1's modes
    assert sim.lin_cols[0].size == 3 + (2 if raw else 0)
    # masked and scale-fixed entries are not parameters: they stay put and are not checked
    at = th + 0.01 * ~np.concatenate([fixed, np.zeros(th.size - fixed.size, bool)])
    _assert_jacobian(sim, at, skip={k for k in range(fixed.size) if fixed[k] and not sim.lin[k]})


def test_channel_growth_offer_is_the_projected_fit():
    from erakit.reduction import channel_model
    from erakit.refine import extend_channels

    tests = simulate_step_tests(noise="measurement", level=0.02, seed=3)
    infos = [analyze_experiment(e) for e in tests]
    shared = identify(tests, structure="shared").model
    ref = refine(channel_model(shared, np.ones((2, 2))), tests, infos, domain="raw", covariance=False)
    offers = extend_channels(ref, tests, infos)
    assert sorted(offers) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for (a, j), g in offers.items():
        # the grown model, linear parameters solved and poles held (one evaluation), fits exactly as offered
        held = refine(g.model, tests, infos, domain="raw", scale=ref.noise_std, max_nfev=1, covariance=False)
        np.testing.assert_allclose(held.residual_rms, g.residual_rms, rtol=1e-9)
        assert g.residual_rms[a] <= ref.residual_rms[a] * (1 + 1e-12)
        assert np.array_equal(g.residual_rms[1 - a], ref.residual_rms[1 - a])
    # one pole cannot make speed -> power's lead-lag step response (it overshoots): a second pole
    # there helps far more than anywhere on superheat, whose channels are first order
    gain = {k: 1 - g.residual_rms[k[0]] / ref.residual_rms[k[0]] for k, g in offers.items()}
    assert gain[(1, 1)] > 0.2 and gain[(1, 1)] > 100 * max(gain[(0, 0)], gain[(0, 1)])


def test_pole_at_the_clamp_has_no_finite_interval():
    from dataclasses import replace
    _, e = first_order_tests(0)
    rough = StateSpaceModel([[0.9]], [[0.15]], [[1.0]], [[0.0]], dt=1.0, u0=[0.0], y0=[3.0])
    ref = refine(rough, [e], [analyze_experiment(e)], domain="raw")
    assert np.isfinite(ref.time_constant_interval()[1][0])
    for r in (6.0, 8.0, -30.0):   # a pole at the origin, beyond it, and an integrator for all purposes
        th = ref.parameters.copy()
        th[0] = r
        # the map is flat past the clamp: the delta method would claim a zero-width interval
        assert np.isinf(replace(ref, parameters=th).time_constant_interval()[1][0])


def test_simulator_jacobian_with_initial_states():
    from erakit._modal import layout_from
    from erakit._simulator import Simulator

    # a real mode and a pair, D, offsets, and the initial states of two records of random inputs
    A = np.array([[0.9, 0, 0], [0, 0.8, -0.3], [0, 0.3, 0.8]])
    B = np.array([[1.0, 0.5], [0.4, -0.2], [0.1, 0.3]])
    C = np.array([[1.0, 0.5, -0.3], [0.2, 1.0, 0.7]])
    m = StateSpaceModel(A, B, C, [[0.1, 0], [0, 0]], dt=1.0)
    lay, th, _ = layout_from(m, np.array([[True, False], [False, False]]), 2, True)
    rng = np.random.default_rng(4)
    th = np.concatenate([th, [1.0, -2.0, 1.0, -2.0], rng.standard_normal(lay.n_x0)])
    us = [r.T for r in (rng.standard_normal((2, 120)), rng.standard_normal((2, 100)))]
    sim = Simulator(lay, us, [rng.standard_normal((u.shape[0], 2)) for u in us], m.input_delay,
                    m.output_delay, True)
    assert lay.n_x0 == 2 * 3 and sim.n_params == th.size
    _assert_jacobian(sim, th + 0.01)


def test_records_that_start_anywhere_are_fitted_exactly_with_their_initial_states():
    from erakit.data import Records
    from erakit.refine import FitProblem

    A = np.array([[0.9, 0, 0], [0, 0.8, -0.3], [0, 0.3, 0.8]])
    m = StateSpaceModel(A, [[1.0, 0.5], [0.4, -0.2], [0.1, 0.3]], [[1.0, 0.5, -0.3], [0.2, 1.0, 0.7]],
                        np.zeros((2, 2)), dt=1.0)
    rng = np.random.default_rng(1)
    us = [rng.standard_normal((300, 2)), rng.standard_normal((250, 2))]
    exps = [Experiment(np.arange(u.shape[0], dtype=float), u, m.simulate(u, x0=5 * rng.standard_normal(3)) + [1, -2])
            for u in us]
    records = Records.analyze(exps)
    assert not any(i.at_rest for i in records.tests)
    with_x0 = FitProblem(records, "raw", initial_states=True).fit(m, covariance=True)
    without = FitProblem(records, "raw").fit(m)
    assert with_x0.residual_rms.max() < 1e-9 < without.residual_rms.min()
    np.testing.assert_allclose(np.sort(np.abs(with_x0.model.poles())), np.sort(np.abs(m.poles())), atol=1e-9)
    # BIC counts the initial states: one per real mode and two per pair, per record
    assert with_x0.parameters_per_output().sum() == without.parameters_per_output().sum() + 2 * 3


def test_a_record_at_rest_beside_one_that_starts_anywhere_keeps_its_rest():
    # a step test from rest beside an operating record that starts mid-excitation: only the latter's
    # initial state is a parameter (freed, the step test's trades with the slow modes); the fit is exact
    # on noise-free records and counts the one record's states
    from erakit.data import Records
    from erakit.refine import FitProblem

    A = np.array([[0.9, 0, 0], [0, 0.8, -0.3], [0, 0.3, 0.8]])
    m = StateSpaceModel(A, [[1.0, 0.5], [0.4, -0.2], [0.1, 0.3]], [[1.0, 0.5, -0.3], [0.2, 1.0, 0.7]],
                        np.zeros((2, 2)), dt=1.0)
    rng = np.random.default_rng(1)
    step = np.zeros((300, 2))
    step[30:, 0] = 1.0
    u = rng.standard_normal((250, 2))
    exps = [Experiment(np.arange(300.0), step, m.simulate(step) + [1, -2]),
            Experiment(np.arange(250.0), u, m.simulate(u, x0=5 * rng.standard_normal(3)) + [1, -2])]
    records = Records.analyze(exps)
    assert [i.at_rest for i in records.tests] == [True, False]
    held = FitProblem(records, "raw", initial_states=True)
    assert held.held_states() == (True, False)
    fit = held.fit(m)
    assert fit.states_estimated == (False, True) and fit.residual_rms.max() < 1e-9
    freed_tests = tuple(replace(i, at_rest=False) for i in records.tests)
    freed = FitProblem(Records(exps, freed_tests), "raw", initial_states=True).fit(m)
    assert freed.states_estimated == (True, True)
    assert freed.parameters_per_output().sum() == fit.parameters_per_output().sum() + 3
    # the held record's state is zero, exactly (the last entries: one real mode and a pair per record)
    np.testing.assert_array_equal(fit.parameters[-6:-3], 0.0)
    assert np.all(fit.parameters[-3:] != 0)
    # a step test whose rest drifts (the plant still settling from elsewhere) is not held: its state is fitted
    moved = [Experiment(np.arange(300.0), step, m.simulate(step, x0=[0.5, 0.0, 0.0]) + [1, -2]), exps[1]]
    settling = FitProblem(Records.analyze(moved), "raw", initial_states=True)
    assert settling.held_states() == () and settling.fit(m).residual_rms.max() < 1e-9


def test_records_with_their_own_noise_levels_are_weighed_apart():
    from erakit.data import Records
    from erakit.refine import FitProblem

    truth, e1 = first_order_tests(0, noise=0.002)
    _, e2 = first_order_tests(1, noise=0.05)
    _, e3 = first_order_tests(2, noise=0.0025)
    rough = StateSpaceModel([[0.9]], [[0.15]], [[1.0]], [[0.0]], dt=1.0, u0=[0.0], y0=[3.0])
    apart = FitProblem(Records.analyze([e1, e2]), "raw").fit(rough, covariance=True)
    # 25 x apart: each record weighed by its own level (ML with a variance per record)
    assert apart.weights.shape == (2, 1)
    np.testing.assert_allclose(apart.record_noise_std[:, 0], [0.004, 0.1], rtol=0.15)
    n = apart.n_residuals / 2
    expected = n * np.log(apart.record_rms[:, 0] ** 2).sum() + apart.parameters_per_output() * np.log(2 * n)
    np.testing.assert_allclose(apart.bic_per_output(), expected, rtol=1e-12)
    alike = FitProblem(Records.analyze([e1, e3]), "raw").fit(rough)
    assert alike.weights.shape == (1,)                               # alike within 2x: one weight
    # the quiet record decides: the pole is as good as from it alone
    alone = FitProblem(Records.analyze([e1]), "raw").fit(rough)
    assert abs(apart.model.poles()[0] - alone.model.poles()[0]) < 3e-4


# ------------------------------------------------------------ the innovations form (prediction error)
def _closed_loop_truth():
    import scipy.linalg as la

    from erakit.benchmark import cooling_plant, simulate_closed_loop_test
    plant = cooling_plant(dt=2.0)
    e = simulate_closed_loop_test(seed=0)
    # the record's noise as the simulator makes it: load noise with the inputs, white measurement noise
    Q = plant.B @ np.diag([0.3 ** 2, 0.75 ** 2]) @ plant.B.T
    R = np.diag([(0.01 * 2.0) ** 2, (0.01 * 300.0) ** 2])
    P = la.solve_discrete_are(plant.A.T, plant.C.T, Q, R)
    K = plant.A @ P @ plant.C.T @ np.linalg.inv(plant.C @ P @ plant.C.T + R)
    return plant, e, K, np.sqrt(np.diag(plant.C @ P @ plant.C.T + R))


@pytest.mark.parametrize("gap", [False, True])
@pytest.mark.parametrize("path", ["modal", "direct"])
@pytest.mark.parametrize("modes", ["real", "with a pair"])
def test_predictor_jacobian_matches_central_differences(path, modes, gap, monkeypatch):
    import erakit._predictor as predictor
    from erakit._modal import layout_from
    from erakit._predictor import Predictor
    if path == "direct":   # the sample loop that ill-conditioned eigenvectors (repeated poles) fall back to
        monkeypatch.setattr(predictor, "MAX_CONDITION", 0.0)
    from erakit.benchmark import cooling_plant
    plant = cooling_plant(dt=2.0) if modes == "real" else StateSpaceModel(
        [[0.9, 0, 0], [0, 0.8, -0.3], [0, 0.3, 0.8]], [[1.0, 0.5], [0.4, -0.2], [0.1, 0.3]],
        [[1.0, 0.5, -0.3], [0.2, 1.0, 0.7]], np.zeros((2, 2)), dt=2.0)
    lay, th, fixed = layout_from(plant, np.zeros((2, 2), bool), 2, initial_states=True, trend=True)
    rng = np.random.default_rng(0)
    # with a bridged gap in the first record: its samples' errors count zero, in the errors and the Jacobian
    measured = [np.r_[np.ones(50, bool), np.zeros(20, bool), np.ones(130, bool)], None] if gap else None
    pr = Predictor(lay, [rng.standard_normal((200, 2)) for _ in range(2)],
                   [rng.standard_normal((200, 2)) for _ in range(2)], [1, 0], [0, 2], True, measured)
    theta = np.concatenate([th, 0.01 * rng.standard_normal(pr.n_params - th.size)])
    cols = np.flatnonzero(np.r_[~fixed, np.ones(pr.n_params - th.size, bool)])
    J = pr.jacobian(theta, cols)
    if gap:   # output 1 is compared 2 samples late: its rows 48..67 are the gap's samples 50..69
        assert np.all(J[0, 50:70] == 0) and np.all(J[1, 48:68] == 0) and np.all(pr.residuals(theta)[1, 48:68] == 0)
        assert np.any(J[0, 70] != 0) and pr.counts.tolist() == [2 * 198 - 20, 2 * 198 - 20]
    for s, k in enumerate(cols):
        h = 1e-6 * max(1.0, abs(theta[k]))
        tp, tm = theta.copy(), theta.copy()
        tp[k] += h
        tm[k] -= h
        fd = (pr.residuals(tp) - pr.residuals(tm)) / (2 * h)
        assert np.abs(J[:, :, s] - fd).max() <= 1e-5 * max(np.abs(fd).max(), 1e-3), k


def test_prediction_error_fit_is_consistent_in_closed_loop_where_output_error_is_not():
    from erakit.data import Records
    from erakit.refine import FitProblem
    plant, e, K, innov_std = _closed_loop_truth()
    problem = FitProblem(Records.analyze([e]), "raw", feedthrough=np.zeros((2, 2), bool), initial_states=True)
    oe = problem.fit(plant, covariance=True)
    pem = problem.fit_innovations(plant, gain=K, covariance=True)
    # the loop fed the noise back into the inputs: the output-error optimum moves off the truth by more
    # than its own intervals say (they miss at least two of the four DC gains), the prediction-error
    # optimum's 95 % intervals hold all four, and its step responses are closer
    g_oe, h_oe = oe.dc_gain_interval()
    g, gh = pem.dc_gain_interval()
    assert np.sum(np.abs(g_oe - plant.dc_gain()) > h_oe) >= 2
    assert np.all(np.abs(g - plant.dc_gain()) <= gh)
    assert step_fit(pem.model, plant).min() > step_fit(oe.model, plant).min() + 5
    # its one-step prediction errors are the innovations (std from the true Kalman filter, within 3 %)
    np.testing.assert_allclose(pem.residual_rms, innov_std, rtol=0.03)
    assert pem.criterion == "prediction-error" and pem.model.noise_gain.shape == (6, 2)
    # BIC counts the gain: n entries per output beside the output-error fit's parameters
    assert np.array_equal(pem.parameters_per_output() - oe.parameters_per_output(), [6, 6])


def test_white_noise_keeps_the_output_error_fit():
    from erakit.benchmark import simulate_random_binary_test
    from erakit.data import Records
    from erakit.refine import FitProblem
    from erakit.search import fit_noise_model
    e = simulate_random_binary_test(level=0.05, seed=1, n_samples=1500)
    ident = identify(e, noise_model="none")
    problem = FitProblem(Records(ident.experiments, ident.tests), "raw", initial_states=True)
    sel = fit_noise_model(problem, ident.refinement)
    assert not sel.changed and "white measurement noise" in sel.reason
    forced = fit_noise_model(problem, ident.refinement, forced=True)
    assert forced.changed and forced.refinement.bic() > ident.refinement.bic()


def test_predictor_recursion_of_a_pair_with_a_tiny_imaginary_part():
    # eig returns a near-repeated real pole as a complex pair with imaginary parts of 1e-13: only one
    # member is run, and it must count twice, as for any pair (the sample loop is the reference)
    from erakit._modal import layout_from
    from erakit._predictor import Predictor
    from erakit.benchmark import cooling_plant
    lay, _, _ = layout_from(cooling_plant(dt=2.0), np.zeros((2, 2), bool), 1, initial_states=True)
    pr = Predictor(lay, [np.zeros((60, 2))], [np.zeros((60, 2))], [0, 0], [0, 0], False)
    Ab = np.array([[0.9, -3e-13], [3e-13, 0.9]])
    G, x0 = np.random.default_rng(0).standard_normal((3, 2, 60)), np.ones((3, 2))
    modal = pr._modes(Ab)
    assert modal[0] == "modal"
    np.testing.assert_allclose(pr._filter(modal, G, x0), pr._filter(("direct", Ab), G, x0), atol=1e-12)


def test_a_general_record_cannot_run_a_mode_out_to_an_integrator():
    # a drifting record and a start with a slow mode: unbounded, the fit runs that mode to z = 1 within
    # rounding (a gain of 1e13); with the problem's slowest_mode it stops at SLOWEST_BOUND record lengths,
    # and where a drift is estimated such a mode is reported as the drift's twin
    from erakit.data import Records
    from erakit.refine import SLOWEST_BOUND, FitProblem

    rng = np.random.default_rng(3)
    N = 400
    u = np.repeat(rng.choice([-1.0, 1.0], size=(N // 10, 1)), 10, axis=0)
    plant = StateSpaceModel([[0.8]], [[0.2]], [[1.0]], [[0.0]], dt=1.0)
    y = plant.simulate(u) + np.linspace(0, 5, N)[:, None] ** 2 + 0.01 * rng.standard_normal((N, 1))
    records = Records.analyze([Experiment(np.arange(N, dtype=float), u, y)])
    start = StateSpaceModel(np.diag([0.8, 0.9999]), [[0.2], [0.01]], [[1.0, 1.0]], [[0.0]], dt=1.0)
    free = FitProblem(records, "raw", initial_states=True).fit(start)
    bounded = FitProblem(records, "raw", initial_states=True, slowest_mode=1.0).fit(start)
    assert max(free.model.modes().time_constants_s) > 10 * SLOWEST_BOUND * N      # what the bound prevents
    taus = bounded.model.modes().time_constants_s
    assert N < max(taus) <= SLOWEST_BOUND * N * (1 + 1e-9)
    # within the bound, a candidate beyond slowest_mode (one record) is refused; with a drift estimated too
    beyond = sorted(t for t in taus if t > N)
    assert sorted(FitProblem(records, "raw", initial_states=True, slowest_mode=1.0).unresolved(bounded)) == beyond
    assert FitProblem(records, "raw", initial_states=True, slowest_mode=20.0).unresolved(bounded) == []
    drifting = FitProblem(records, "raw", initial_states=True, trend=True, slowest_mode=20.0)
    assert sorted(drifting.unresolved(bounded)) == beyond
    assert FitProblem(records, "raw").unresolved(free) == []     # no bound, nothing refused
    from erakit.exceptions import ParameterError
    with pytest.raises(ParameterError, match="slowest_mode must be a finite number > 0"):
        FitProblem(records, "raw", slowest_mode=0.0)


def test_a_pair_too_weak_for_era_is_grown_from_the_residual_spectrum():
    # hammer tests where the 6.2 Hz mode's shape is scaled to 0.38 (a Cramer-Rao std of 5 % on its
    # damping): ERA's noise floor hides it and growth by real modes cannot make a pair of it; the
    # pair placed at the residuals' spectral peak bounds the BIC below the real growth and refines to
    # the maximum-likelihood fit started from the truth (to 1e-6 of its BIC), and identify finds it
    from erakit.benchmark import STRUCTURE_SHAPES, simulate_hammer_tests, structure_model
    from erakit.data import Records
    from erakit.refine import FitProblem

    shapes = STRUCTURE_SHAPES.copy()
    shapes[:, 2] *= 0.38
    truth = structure_model(shapes=shapes)
    tests = simulate_hammer_tests(noise_level=0.02, seed=0, model=truth)
    three = identify(tests, order=6)
    assert sorted(round(m.frequency_hz, 1) for m in three.model.modes()) == [1.7, 3.9, 8.8]
    problem = FitProblem(Records.analyze(tests), three.refinement.domain)
    pair = problem.extend_pair(three.refinement)
    real = problem.extend(three.refinement)
    assert pair.bic.sum() < min(real.bic.sum(), three.refinement.bic()) - 1000      # a real mode hardly pays
    placed = [m for m in pair.model.modes() if abs(m.frequency_hz - 6.2) < 0.3]
    assert len(placed) == 1 and abs(placed[0].frequency_hz - 6.2) < 0.02 * 6.2
    grown = problem.fit(pair.model)
    ml = problem.fit(truth)
    assert grown.bic() == pytest.approx(ml.bic(), rel=1e-6)
    found = identify(tests).model
    z = [m.damping_ratio for m in found.modes() if m.kind == "complex" and abs(m.frequency_hz - 6.2) < 0.1]
    z_ml = [m.damping_ratio for m in ml.model.modes() if m.kind == "complex" and abs(m.frequency_hz - 6.2) < 0.1]
    assert len(z) == 1 and z[0] == pytest.approx(z_ml[0], rel=1e-3)


def test_a_settled_step_tail_is_one_row_and_the_fit_is_unchanged():
    """Long step records: the tail after every mode has decayed enters as one scaled row plus a constant.
    At the same parameters the compressed simulator gives the whole records' cost and Gauss-Newton matrix
    (to 1e-9 relative: the modes have decayed to SETTLE_TOL there, squared), and a fit whose slowest mode
    slows past the window it started with is redone on a longer one, ending where the whole records'
    optimum is."""
    from erakit._modal import layout_from
    from erakit._simulator import Simulator, settled_tails
    from erakit.data import Records
    from erakit.refine import FitProblem

    truth = StateSpaceModel([[0.9, 0], [0, 0.97]], [[0.2, 0.1], [0.05, 0.2]], [[1.0, 0.5], [0.3, 1.0]],
                            np.zeros((2, 2)), dt=1.0, output_delay_s=[0.0, 2.0])
    rng = np.random.default_rng(3)
    n = 6000
    exps = []
    for j in range(2):
        u = np.zeros((n, 2))
        u[100:, j] = 1.0
        y = truth.simulate(u) + [5.0, -1.0] + 0.01 * rng.standard_normal((n, 2))
        exps.append(Experiment(np.arange(n) * 1.0, u + [2.0, 3.0], y))
    records = Records.analyze(exps)
    dus, ys = records.input_deviations(), records.outputs()
    lay, th, _ = layout_from(truth, np.zeros((2, 2), bool), 2)
    th = np.concatenate([th + 0.01, [5.0, -1.0, 5.0, -1.0]])
    whole = Simulator(lay, dus, ys, truth.input_delay, truth.output_delay, True)
    window = 2 * int(np.ceil(np.log(1e6) * -1 / np.log(0.97)))
    c_du, c_y, tails = settled_tails(dus, ys, 2, window)
    assert tails is not None and all(m > 4000 for m, _ in tails)
    short = Simulator(lay, c_du, c_y, truth.input_delay, truth.output_delay, True, tails, window)
    assert short.n_full == whole.n_full and short.Y.shape[1] < whole.Y.shape[1] / 5
    assert short.settled(th)
    cost = np.sum(whole.residuals(th) ** 2)
    assert np.sum(short.residuals(th) ** 2) + short.tail_cost(np.ones((2, 2))) == pytest.approx(cost, rel=1e-9)
    Jw, Js = whole.jacobian(th), short.jacobian(th)
    Gw = np.einsum("arp,arq->pq", Jw, Jw)
    assert np.einsum("arp,arq->pq", Js, Js) == pytest.approx(Gw, rel=1e-9, abs=1e-9 * np.abs(Gw).max())

    # a start whose slow mode is three times too fast: its window is too short for the fitted mode
    start = truth.replace(A=np.diag([0.9, 0.97 ** 3]))
    problem = FitProblem(records, "raw")
    assert problem.simulator(lay, start, settle=-np.log(0.97 ** 3) / 2).window < 2 * window / 3
    fit = problem.fit(start)
    exact = problem.fit(truth)
    assert fit.n_residuals == 4 * n
    assert fit.cost == pytest.approx(exact.cost, rel=1e-6)
    assert np.sort(fit.model.poles().real) == pytest.approx(np.sort(exact.model.poles().real), abs=1e-5)

    # operating records are kept whole: their long order climbs would go elsewhere on the compressed
    # cost while a mode is slower than the window
    u = np.zeros((n, 2))
    u[100:, 0], u[900:, 1] = 1.0, 1.0
    y = truth.simulate(u) + 0.01 * rng.standard_normal((n, 2))
    general = Records.analyze([Experiment(np.arange(n) * 1.0, u, y)])
    assert general.tests[0].kind == "general"
    one, _, _ = layout_from(truth, np.zeros((2, 2), bool), 1)
    assert FitProblem(general, "raw").simulator(one, truth, settle=1.0).window is None


def test_own_cost_is_the_weighted_sum_of_squares_at_the_fits_weights():
    # a fit weighed by its own residual rms costs its number of residuals; one whose weights were fixed
    # at another fit's (half the noise here) costs what its residuals weigh at those, which is what the
    # dead-time walk compares its trials with
    from erakit.data import Records
    from erakit.refine import FitProblem
    tests = simulate_step_tests(noise="measurement", level=0.02, seed=0)
    problem = FitProblem(Records.analyze(tests), "raw")
    start = identify(tests, refine=False).model
    own = problem.fit(start)
    assert own.own_cost == pytest.approx(own.n_residuals, rel=1e-9)
    fixed = problem.weighted(own.weights / 2).fit(own.model, budget=5)
    n_rows = own.n_residuals / own.model.n_outputs
    by_hand = float(np.sum(n_rows * (fixed.residual_rms / (own.weights / 2)) ** 2))
    assert fixed.own_cost == pytest.approx(by_hand, rel=1e-9) and fixed.own_cost > 3 * own.n_residuals
