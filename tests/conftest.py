"""Shared fixtures: seeds and the benchmark plant (tests use fixed seeds; any seed must pass)."""

import numpy as np
import pytest

from erakit.benchmark import cooling_plant


@pytest.fixture(params=[0, 1])
def seed(request):
    return request.param


@pytest.fixture(scope="session")
def plant_d():
    return cooling_plant(dt=1.0)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def paired_multisine():
    """A factory: ``n`` samples of a lightly damped SISO plant (two pairs) under a multisine of 25 lines
    (an autoregression of order 50), 3 % white noise; returns (record, plant)."""
    from erakit import Experiment, StateSpaceModel

    def make(n):
        rng = np.random.default_rng(42)
        A = np.zeros((4, 4))
        for i, (r, w) in enumerate([(0.98, 0.3), (0.95, 1.1)]):
            A[2 * i: 2 * i + 2, 2 * i: 2 * i + 2] = r * np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
        plant = StateSpaceModel(A, [[1.0], [0.0], [0.5], [0.2]], [[1.0, 0.3, -0.8, 0.1]], np.zeros((1, 1)), dt=1.0)
        t = np.arange(n)
        u = sum(np.sin(2 * np.pi * f * t + rng.uniform(0, 6.28)) for f in np.linspace(0.005, 0.3, 25))[:, None]
        y = plant.simulate(u)
        y = y + np.random.default_rng(0).standard_normal(y.shape) * 0.03 * y.std(axis=0)
        return Experiment(t * 1.0, u, y), plant
    return make
