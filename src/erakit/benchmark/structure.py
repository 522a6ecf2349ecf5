"""A lightly damped 3-input, 3-output structure for modal (hammer) tests.

Four modes between 1 and 10 Hz with 1-3 % damping, three force inputs and
three displacement sensors, built in modal coordinates::

    eta_i'' + 2 zeta_i w_i eta_i' + w_i^2 eta_i = phi_i^T f,     y = Phi eta

and sampled with a zero-order hold (``dt = 0.02 s`` by default), so a one-sample
hammer pulse gives the exact Markov parameters.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from .._validation import check_int, check_positive
from ..data import Experiment
from ..models import StateSpaceModel

__all__ = ["STRUCTURE_DAMPING", "STRUCTURE_FREQUENCIES_HZ", "STRUCTURE_SHAPES", "simulate_hammer_tests", "structure_model"]

STRUCTURE_FREQUENCIES_HZ = (1.7, 3.9, 6.2, 8.8)
STRUCTURE_DAMPING = (0.010, 0.015, 0.020, 0.030)
#: Mode shapes at the three sensor / actuator locations (columns = modes).
STRUCTURE_SHAPES = np.array([[1.00, 0.85, 0.55, 0.30],
                             [0.75, -0.40, -0.95, -0.80],
                             [0.45, -0.90, 0.50, 1.00]])


def structure_model(*, dt: float = 0.02, frequencies_hz: Sequence[float] = STRUCTURE_FREQUENCIES_HZ,
                    damping: Sequence[float] = STRUCTURE_DAMPING, shapes: ArrayLike | None = None) -> StateSpaceModel:
    """The structure as a discrete model (``dt > 0``) or continuous (``dt = 0``)."""
    dt = check_positive(dt, "dt", allow_zero=True)
    f = np.asarray(frequencies_hz, dtype=float)
    z = np.asarray(damping, dtype=float)
    Phi = STRUCTURE_SHAPES[:, : f.size] if shapes is None else np.asarray(shapes, dtype=float)
    m = f.size
    s = Phi.shape[0]
    A = np.zeros((2 * m, 2 * m))
    B = np.zeros((2 * m, s))
    C = np.zeros((s, 2 * m))
    for i in range(m):
        w = 2 * np.pi * f[i]
        A[2 * i: 2 * i + 2, 2 * i: 2 * i + 2] = [[0, 1], [-w * w, -2 * z[i] * w]]
        B[2 * i + 1] = Phi[:, i]
        # scale displacement by w^2 so every mode has unit static compliance
        C[:, 2 * i] = Phi[:, i] * w * w
    names = [f"point{i + 1}" for i in range(s)]
    model = StateSpaceModel(A, B, C, np.zeros((s, s)), dt=0.0, inputs=[f"force{i + 1}" for i in range(s)],
                            outputs=[f"disp{i + 1}" for i in range(s)],
                            provenance={"method": "benchmark structure", "points": names})
    return model.c2d(dt) if dt > 0 else model


def simulate_hammer_tests(*, noise_level: float = 0.0, seed: int | None = 0, n_samples: int = 2000,
                          dt: float = 0.02, pulse_sample: int = 10, area: float = 1.0,
                          model: StateSpaceModel | None = None) -> list[Experiment]:
    """One hammer (one-sample pulse) test per input.

    Parameters
    ----------
    noise_level : float
        Output noise std as a fraction of each output's peak over the tests.
    n_samples : int
        Samples per test, including ``pulse_sample`` rest samples.
    """
    n_samples = check_int(n_samples, "n_samples", minimum=pulse_sample + 3)
    model = structure_model(dt=dt) if model is None else model
    rng = np.random.default_rng(seed)
    L = n_samples - pulse_sample
    h = model.markov_parameters(L) * area
    peak = np.max(np.abs(h), axis=(0, 2))
    t = np.arange(n_samples) * model.dt
    exps = []
    for j in range(model.n_inputs):
        u = np.zeros((n_samples, model.n_inputs))
        u[pulse_sample, j] = area
        y = np.zeros((n_samples, model.n_outputs))
        y[pulse_sample:] = h[:, :, j]
        y += noise_level * peak[None, :] * rng.standard_normal(y.shape)
        exps.append(Experiment(t, u, y, inputs=model.inputs, outputs=model.outputs, source=f"hammer_{j + 1}"))
    return exps
