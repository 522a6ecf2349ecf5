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
