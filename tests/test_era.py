import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from erakit import (DataError, RealizationError, era, hankel_svd, identify, markov_from_experiments, step_fit)
from erakit.benchmark import (COOLING_TIME_CONSTANTS_S, STRUCTURE_DAMPING, STRUCTURE_FREQUENCIES_HZ,
                              simulate_hammer_tests, simulate_step_tests)
from erakit.hankel import HankelOperator, block_hankel
from erakit.order import hankel_noise_floor, select_order


def test_clean_benchmark_steps(plant_d):
    ident = identify(simulate_step_tests())
    m = ident.model
    assert ident.era.order.order == 6 and ident.refinement is None  # noise-free: ERA is exact
    tp, ip = np.sort(plant_d.poles().real), np.sort(m.poles().real)
    assert np.max(np.abs(ip - tp) / tp) < 1e-6
    assert step_fit(m, plant_d).min() >= 99.99
    np.testing.assert_allclose(m.d2c().modes().time_constants_s, COOLING_TIME_CONSTANTS_S, rtol=1e-4)
    np.testing.assert_allclose(m.u0, [40, 55]) and np.testing.assert_allclose(m.y0, [8, 1500])
    assert all(f > 99.99 for f in ident.fits.ravel())


def test_paper_hankel_singular_values(plant_d):
    h = plant_d.markov_parameters(2002)
    s = hankel_svd(h, 1000, 1000, 8).s
    np.testing.assert_allclose(s[:6], [46.22, 34.57, 6.429, 0.8461, 0.01601, 0.004925], rtol=5e-4)
    assert s[6] < 1e-10


def test_structure_hammer_tests_exact():
    ident = identify(simulate_hammer_tests())
    modes = ident.model.modes()
    assert ident.era.order.order == 8 and [m.kind for m in modes] == ["complex"] * 4
    f = sorted(m.frequency_hz for m in modes)
    z = [m.damping_ratio for m in sorted(modes, key=lambda m: m.frequency_hz)]
    np.testing.assert_allclose(f, STRUCTURE_FREQUENCIES_HZ, rtol=1e-6)
    np.testing.assert_allclose(z, STRUCTURE_DAMPING, rtol=1e-6)
    for m in modes:  # exact data: every indicator says the mode is real
        assert m.indicators["EMAC"] > 0.999 and m.indicators["MPC"] > 0.999


@pytest.mark.parametrize("p,q", [(1, 1), (2, 3), (3, 2)])
def test_operator_matches_dense(p, q, rng):
    h = rng.normal(size=(40, p, q))
    for shift in (0, 1):
        H = block_hankel(h, 17, 21, shift)
        op = HankelOperator(h, 17, 21, shift)
        X, Y = rng.normal(size=(21 * q, 3)), rng.normal(size=(17 * p, 2))
        np.testing.assert_allclose(op.matmat(X), H @ X, atol=1e-11)
        np.testing.assert_allclose(op.rmatmat(Y), H.T @ Y, atol=1e-11)


def test_randomized_and_dense_agree(plant_d):
    h = plant_d.markov_parameters(1201)
    d = era(h, order=6, rows=600, cols=600, svd="dense")
    r = era(h, order=6, rows=600, cols=600, svd="randomized")
    assert r.svd_method == "randomized" and d.svd_method == "dense"
    np.testing.assert_allclose(r.singular_values[:6], d.singular_values[:6], rtol=1e-10)
    np.testing.assert_allclose(np.sort(r.model.poles().real), np.sort(d.model.poles().real), rtol=1e-9)


@pytest.mark.parametrize("fftw", [True, False])
def test_long_operator_products_with_and_without_fftw(fftw, rng, monkeypatch):
    # long enough for planned FFTW transforms (and several threads); rows picked at random
    import erakit.hankel as hk
    if not fftw:
        monkeypatch.setattr(hk, "_FFTW", None)
    elif hk._FFTW is None:
        pytest.skip("pyfftw is not installed")
    nb, p, q = 20_000, 2, 3
    h = rng.normal(size=(2 * nb + 1, p, q))
    op = HankelOperator(h, nb, nb)
    X, Y = rng.normal(size=(nb * q, 2)), rng.normal(size=(nb * p, 1))
    HX, HtY = op.matmat(X), op.rmatmat(Y)
    for i in rng.integers(0, nb, 3):
        row = np.concatenate([h[1 + i + j] for j in range(nb)], axis=1)       # block row i, (p, nb q)
        np.testing.assert_allclose(HX[i * p:(i + 1) * p], row @ X, atol=1e-9)
        col = np.concatenate([h[1 + i + j] for j in range(nb)], axis=0)       # block column i, (nb p, q)
        np.testing.assert_allclose(HtY[i * q:(i + 1) * q], col.T @ Y, atol=1e-9)


def test_noisy_spectrum_goes_to_lanczos_and_agrees_with_dense(plant_d, rng):
    # a flat noise spectrum: the subspace iteration hands over to PROPACK's Lanczos
    h = plant_d.markov_parameters(1201) + 0.05 * rng.normal(size=(1201, 2, 2))
    dense = hankel_svd(h, 600, 600, 12, method="dense")
    fast = hankel_svd(h, 600, 600, 12, method="randomized")
    assert fast.method == "lanczos" and fast.residual < 1e-10
    np.testing.assert_allclose(fast.s, dense.s[:12], rtol=1e-10)
    # singular vectors agree up to sign where the values are separated
    sep = np.r_[np.inf, np.diff(-dense.s[:12])] > 1e-6 * dense.s[0]
    sep &= np.r_[np.diff(-dense.s[:12]), np.inf] > 1e-6 * dense.s[0]
    dots = np.abs(np.sum(fast.U * dense.U, axis=0))
    assert np.all(dots[sep] > 1 - 1e-8)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 6), p=st.integers(1, 3), q=st.integers(1, 3))
def test_exact_data_gives_exactly_n_singular_values(seed, n, p, q):
    rng = np.random.default_rng(seed)
    # well-separated poles and entries bounded away from 0: every mode is clearly in the data
    poles = (0.5 + 0.07 * rng.permutation(7)[:n]) * rng.choice([-1, 1], n)
    A = np.diag(poles)
    from erakit import StateSpaceModel

    def entries(shape):
        return rng.uniform(0.5, 1.5, shape) * rng.choice([-1, 1], shape)
    m = StateSpaceModel(A, entries((n, q)), entries((p, n)), np.zeros((p, q)), dt=1.0)
    h = m.markov_parameters(200)
    res = era(h, order="auto")
    s = res.singular_values
    assert np.sum(s > 1e-8 * s[0]) == n and res.order.order == n
    np.testing.assert_allclose(res.model.markov_parameters(40), m.markov_parameters(40), atol=1e-8 * np.abs(h).max())


def test_era_errors():
    with pytest.raises(RealizationError, match="all Markov parameters"):
        era(np.zeros((50, 2, 2)))
    h = np.zeros((30, 1, 1))
    h[1:, 0, 0] = 0.5 ** np.arange(29)
    with pytest.raises(RealizationError, match="needs 61 Markov parameters"):
        era(h, rows=30, cols=30)
    with pytest.raises(RealizationError, match="exceeds the rank"):
        era(h, order=20, rows=5, cols=5)
    with pytest.raises(DataError, match="shape"):
        era(np.zeros((10, 2)))
    with pytest.raises(DataError, match="NaN"):
        era(np.full((10, 1, 1), np.nan))


def test_noise_floor_tracks_pure_noise(rng):
    h = 0.01 * rng.standard_normal((801, 2, 2))
    floor = hankel_noise_floor(h, 200, 200)
    top = hankel_svd(h, 200, 200, 1).s[0]
    assert 0.7 * top < floor < 1.4 * top  # block bootstrap of the tail; stated 40 % band


def test_select_order_rules():
    assert select_order(np.array([10, 5, 1, 1e-9, 1e-10]), noise_floor=0, max_order=4).order == 3
    c = select_order(np.array([10, 5, 1, 0.5, 0.4]), noise_floor=0.6, max_order=4)
    assert c.order == 3 and "noise floor" in c.reason
    assert select_order(np.array([10, 5, 1.0]), noise_floor=0.1, max_order=3, order=2).rule == "user"


def test_paper_noise_order_beats_largest_gap():
    # with 10 % paper noise the gap rule stops at 2-3; 4 modes are above the noise (benchmark.md)
    tests = simulate_step_tests(noise="paper", level=0.1, seed=0, n_samples=2051)
    res = era(markov_from_experiments(tests))
    assert res.order.gap_order <= 3
    ident = identify(tests)
    assert ident.model.n_states >= 4


def test_svd_cache_answers_smaller_requests_from_a_larger_one():
    from erakit.hankel import SvdCache, hankel_svd

    h = np.random.default_rng(0).normal(size=(81, 2, 2))
    big = hankel_svd(h, 40, 40, 10)
    cache = SvdCache()
    first = hankel_svd(h, 40, 40, 10, cache=cache)
    again = hankel_svd(h, 40, 40, 4, cache=cache)
    assert np.shares_memory(again.U, first.U)                                # shared, not recomputed
    np.testing.assert_array_equal(again.s, first.s[:4])
    assert not again.U.flags.writeable
    more = hankel_svd(h, 40, 40, 12, cache=cache)                          # a larger request is computed
    assert not np.shares_memory(more.U, first.U) and more.s.size == 12
    other = hankel_svd(h + 1e-9, 40, 40, 4, cache=cache)                   # another matrix: no hit
    assert not np.shares_memory(other.U, first.U)
    outside = hankel_svd(h, 40, 40, 4)
    assert outside.U.flags.writeable                                       # no sharing without the cache
    np.testing.assert_allclose(outside.s, big.s[:4], rtol=1e-12)
