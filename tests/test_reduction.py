"""Model reduction: the a-priori bounds, DC matching, the H-infinity norm, the domain kept.

Bounds are checked with a relative slack of 1e-7 (the n-1 case attains 2 sigma_n exactly).
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from erakit import ModelError, StateSpaceModel
from erakit.benchmark import cooling_plant
from erakit.reduction import error_system, hankel_singular_values, hinf_norm, reduce

SLACK = 1e-7


def random_stable(seed, n, p, q, discrete):
    """A random stable model with poles over two decades, some complex, in a non-modal basis."""
    rng = np.random.default_rng(seed)
    A = np.zeros((n, n))
    i = 0
    while i < n:
        if i + 1 < n and rng.random() < 0.4:
            if discrete:
                r, th = rng.uniform(0.3, 0.97), rng.uniform(0.05, 2.5)
                re, im = r * np.cos(th), r * np.sin(th)
            else:
                re, im = -rng.uniform(0.01, 1.0), rng.uniform(0.05, 5.0)
            A[i:i + 2, i:i + 2] = [[re, -im], [im, re]]
            i += 2
        else:
            A[i, i] = rng.uniform(-0.9, 0.98) if discrete else -10 ** rng.uniform(-2, 0.5)
            i += 1
    T = rng.normal(size=(n, n)) + 3 * np.eye(n)
    A = T @ A @ np.linalg.inv(T)
    B, C, D = rng.normal(size=(n, q)), rng.normal(size=(p, n)), rng.normal(size=(p, q))
    return StateSpaceModel(A, B, C, D, dt=1.0 if discrete else 0.0)


def grid_hinf(m):
    """max sigma over a log grid, then over a fine grid around the best point (a sharp peak falls between)."""
    f = np.concatenate([[0.0], np.geomspace(1e-5, 0.5 if m.is_discrete else 100.0, 4000)])
    sig = [np.linalg.norm(g, 2) for g in m.frequency_response(f)]
    k = int(np.argmax(sig))
    fine = np.linspace(f[max(k - 1, 0)], f[min(k + 1, f.size - 1)], 4001)
    return max(max(sig), max(np.linalg.norm(g, 2) for g in m.frequency_response(fine)))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(2, 8), p=st.integers(1, 3), q=st.integers(1, 3),
       discrete=st.booleans(), method=st.sampled_from(["balanced", "dc-matched"]), data=st.data())
def test_balanced_bounds_hold_on_random_models(seed, n, p, q, discrete, method, data):
    G = random_stable(seed, n, p, q, discrete)
    r = data.draw(st.integers(0, n - 1))
    red = reduce(G, r, method=method)
    hsv = hankel_singular_values(G)
    assert red.model.n_states == r and red.model.dt == G.dt
    assert red.lower_bound == pytest.approx(hsv[r])
    assert red.error_bound == pytest.approx(2 * hsv[r:].sum())
    e = red.hinf_error.value
    # the error is a difference of two nearly equal models: its rounding is relative to the model's
    # own size (sigma_1), and a realization with Gramians 12 decades apart reaches about 1e-9 of it
    tol = 1e-8 * hsv[0]
    assert hsv[r] * (1 - SLACK) - tol <= e <= red.error_bound * (1 + SLACK) + tol
    if method == "dc-matched":
        np.testing.assert_allclose(red.model.dc_gain(), G.dc_gain(), rtol=1e-8, atol=1e-8 * np.abs(G.dc_gain()).max())


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 7), discrete=st.booleans())
@example(seed=1210, n=4, discrete=True)   # the bilinear map's rounding put the norm 1.7e-9 below the grid
def test_hinf_norm_matches_a_dense_grid_and_is_never_below_it(seed, n, discrete):
    G = random_stable(seed, n, 2, 2, discrete)
    hn = hinf_norm(G)
    h, g = hn.value, grid_hinf(G)
    assert h >= g * (1 - 1e-9)
    assert h == pytest.approx(g, rel=2e-3)  # the grid can only miss a sharp peak by a little
    peak = np.linalg.norm(G.frequency_response([hn.frequency_hz])[0], 2) if np.isfinite(hn.frequency_hz) else h
    assert peak == pytest.approx(h, rel=1e-9)  # and the norm is attained where it says


def test_hinf_peak_frequency_of_a_resonance():
    wn, zeta, dt = 2 * np.pi * 0.05, 0.01, 1.0
    c = StateSpaceModel([[0, 1], [-wn ** 2, -2 * zeta * wn]], [[0], [wn ** 2]], [[1, 0]], [[0]], dt=0.0)
    hc = hinf_norm(c)
    assert hc.value == pytest.approx(1 / (2 * zeta * np.sqrt(1 - zeta ** 2)), rel=1e-8)
    assert hc.frequency_hz == pytest.approx(0.05 * np.sqrt(1 - 2 * zeta ** 2), rel=1e-6)
    d = c.c2d(dt)
    f = np.linspace(0.045, 0.055, 20001)
    peak = max(np.linalg.norm(g, 2) for g in d.frequency_response(f))
    assert hinf_norm(d).value == pytest.approx(peak, rel=1e-7)


def test_cooling_plant_hankel_values_and_bounds_on_every_order():
    G = cooling_plant(dt=1.0)
    hsv = hankel_singular_values(G)
    np.testing.assert_allclose(hsv, [46.22, 34.57, 6.429, 0.8461, 0.01601, 0.004925], rtol=1e-3)
    for r in range(6):
        for method in ("balanced", "dc-matched", "modal"):
            red = reduce(G, r, method=method)
            assert hsv[r] * (1 - SLACK) <= red.hinf_error.value <= red.error_bound * (1 + SLACK)


def test_discrete_stays_discrete_at_its_dt_unlike_balred():
    G = cooling_plant(dt=2.0, output_delay_s=(8.0, 4.0))
    red = reduce(G, 4)
    assert red.model.is_discrete and red.model.dt == 2.0 and red.model.n_states == 4
    np.testing.assert_array_equal(red.model.output_delay_s, [8.0, 4.0])
    assert red.model.provenance["reduction"]["from_order"] == 6
    # dead times are all-pass: the error with them equals the error without
    f = np.geomspace(1e-4, 0.25, 500)
    with_delays = max(np.linalg.norm(a - b, 2) for a, b in zip(G.frequency_response(f), red.model.frequency_response(f)))
    assert with_delays <= red.hinf_error.value * (1 + 1e-9)


def test_modal_truncation_keeps_poles_and_bounds_by_discarded_terms():
    G = cooling_plant(dt=1.0)
    red = reduce(G, 4, method="modal")
    kept = np.sort(red.model.poles().real)
    assert all(np.min(np.abs(G.poles() - z)) < 1e-10 for z in kept)
    assert red.hinf_error.value <= red.error_bound * (1 + SLACK)


def test_hinf_of_the_error_agrees_with_the_error_system_norm():
    G = cooling_plant()
    red = reduce(G, 3)
    assert red.hinf_error.value == pytest.approx(hinf_norm(error_system(G, red.model)).value, rel=1e-12)


def test_bad_requests_raise_model_errors():
    G = cooling_plant(dt=1.0)
    with pytest.raises(ModelError, match="stable"):
        reduce(G.replace(A=G.A * 1.02), 2)
    with pytest.raises(ModelError, match="6 states"):
        reduce(G, 7)
    with pytest.raises(ModelError, match="split a complex pair"):
        reduce(StateSpaceModel([[0.9, 0.2], [-0.2, 0.9]], [[1], [0]], [[1, 0]], [[0]], dt=1.0), 1, method="modal")
    with pytest.raises(Exception, match="method"):
        reduce(G, 2, method="hankel")


def test_a_weak_direction_keeps_its_hankel_value_and_the_bound_holds():
    # this model's observability Gramian spans 8 decades: formed explicitly (then factored) its
    # weakest direction drowned in rounding (s_7 came out 8e-14 instead of 1.2e-3) and balanced
    # truncation to 6 states broke its own bound (error 1.4e-3 against 1.6e-13)
    from erakit.hankel import block_hankel

    G = random_stable(4810, 7, 1, 3, True)
    hsv = hankel_singular_values(G)
    s = np.linalg.svd(block_hankel(G.markov_parameters(801), 400, 400), compute_uv=False)[:7]
    # the Hankel matrix's own singular values, to the accuracy the factors' iteration reaches on this
    # conditioning (a few 1e-9 relative, BLAS-dependent); the failure this guards against was 1e10 off
    np.testing.assert_allclose(hsv, s, rtol=1e-7, atol=1e-9 * s[0])
    # on this conditioning the balanced realization's weakest direction is known to about 1e-5 relative
    # (BLAS-dependent), and the bound of a truncation to 6 states is tight: a slack to match
    slack = 1e-4
    for r in range(7):
        for method in ("balanced", "dc-matched"):
            red = reduce(G, r, method=method)
            assert hsv[r] * (1 - slack) <= red.hinf_error.value <= red.error_bound * (1 + slack) + 1e-12
        np.testing.assert_allclose(red.model.dc_gain(), G.dc_gain(), rtol=1e-10, atol=1e-10 * np.abs(G.dc_gain()).max())
