"""Fit metrics: NRMSE fit of simulations against data and of step responses against a truth.

``fit = 100 (1 - ||y - yhat|| / ||y - mean(y)||)`` per signal, in percent (MATLAB
``compare``'s definition). Simulated responses start from rest at the model's
operating point (zero initial state), not from an estimated initial state.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .data import Experiment
from .exceptions import DataError
from .models import StateSpaceModel

__all__ = ["fit_percent", "simulation_fit", "step_fit"]


def fit_percent(y: ArrayLike, yhat: ArrayLike) -> NDArray[np.float64]:
    """NRMSE fit in percent of each column of ``yhat`` against ``y``, shape (columns,).

    Examples
    --------
    >>> from erakit import fit_percent
    >>> fit_percent([1.0, 2.0, 3.0], [1.0, 2.0, 3.5]).round(2).tolist()
    [64.64]
    """
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    if y.shape != yhat.shape:
        raise DataError(f"fit: shapes differ, {y.shape} against {yhat.shape}")
    y2 = y.reshape(y.shape[0], -1)
    e = np.linalg.norm(y2 - yhat.reshape(y2.shape), axis=0)
    d = np.linalg.norm(y2 - y2.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 100.0 * (1.0 - e / d)
    out = np.where(d > 0, out, np.where(e == 0, 100.0, -np.inf))
    return out.reshape(y.shape[1:]) if y.ndim > 1 else out


def step_fit(model: StateSpaceModel, truth: StateSpaceModel, *, duration_s: float = 1000.0) -> NDArray[np.float64]:
    """Fit (p, q) of the model's unit-step responses against the truth's, over ``duration_s``.

    Both are sampled at the model's dt (the truth is discretized if continuous),
    dead times included. This is the score of ``benchmark.md``.
    """
    dt = model.dt if model.is_discrete else 1.0
    n = int(round(duration_s / dt)) + 1
    ref = truth if truth.is_discrete else truth.c2d(dt)
    mod = model if model.is_discrete else model.c2d(dt)
    s_true = ref.step_response(n)
    s_hat = mod.step_response(n)
    return fit_percent(s_true.reshape(n, -1), s_hat.reshape(n, -1)).reshape(s_true.shape[1:])


def simulation_fit(model: StateSpaceModel, experiment: Experiment, *, u0: ArrayLike | None = None,
                   y0: ArrayLike | None = None) -> NDArray[np.float64]:
    """Fit per output of the model simulated on an experiment's inputs, shape (p,).

    ``u0``/``y0`` give the experiment's own operating point (default the model's),
    so records taken at slightly different rest points are each judged fairly.
    """
    u0 = model.u0 if u0 is None else np.asarray(u0, dtype=float)
    y0 = model.y0 if y0 is None else np.asarray(y0, dtype=float)
    y = model.simulate(experiment.u - u0, deviation=True) + y0
    return fit_percent(experiment.y, y)
