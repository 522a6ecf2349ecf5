"""Fit metrics: NRMSE fit of simulations against data and of step responses against a truth.

``fit = 100 (1 - ||y - yhat|| / ||y - mean(y)||)`` per signal, in percent (MATLAB
``compare``'s definition). :func:`simulation_fit` starts from rest at the record's
operating point (zero initial state), as a step test does; :func:`compare` judges a
record that starts anywhere, with the initial state estimated by least squares (MATLAB
``compare``'s convention).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter

from ._numerics import reached
from ._validation import check_int
from .data import Experiment
from .exceptions import DataError
from .models import StateSpaceModel

__all__ = ["Comparison", "ResidualTests", "compare", "fit_percent", "free_response", "measured_fit", "residual_tests",
           "simulation_fit", "step_fit"]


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


def measured_fit(experiment: Experiment, yhat: ArrayLike) -> NDArray[np.float64]:
    """:func:`fit_percent` of ``yhat`` (N, p) against a record's outputs over the samples measured (a bridged
    gap's fill-in, :attr:`~erakit.data.Experiment.missing`, is no measurement)."""
    yhat = np.asarray(yhat, dtype=float)
    if experiment.missing is None or yhat.shape != experiment.y.shape:
        return fit_percent(experiment.y, yhat)
    ok = experiment.measured
    return fit_percent(experiment.y[ok], yhat[ok])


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
    return measured_fit(experiment, y)


def free_response(model: StateSpaceModel, n: int) -> NDArray[np.float64]:
    """The outputs' response to each initial state, shape (n, p, n_states): ``C A^k`` (dead times applied,
    a delayed output showing ``C x0`` until it sees the state move)."""
    N, m = n, model.n_states
    O = np.empty((N, model.n_outputs, m))
    Ak = np.eye(m)
    for k in range(N):
        O[k] = model.C @ Ak
        Ak = model.A @ Ak
    for a, d in enumerate(model.output_delay):
        if d:
            O[:, a] = np.concatenate([np.repeat(O[:1, a], min(d, N), axis=0), O[: N - d, a]])[:N]
    return O


@dataclass(frozen=True, eq=False)
class Comparison:
    """A model against a record, the way MATLAB's ``compare`` judges it.

    Attributes
    ----------
    fit : ndarray, shape (p,)
        Fit in percent per output of the simulation from the estimated initial state.
    simulated : ndarray, shape (N, p)
        The simulated outputs (absolute, the model's operating point added).
    x0 : ndarray, shape (n,)
        The initial state estimated by least squares (zero if not estimated).
    horizon : int or None
        The prediction horizon asked for (samples), or None.
    predicted : ndarray, shape (N, p), or None
        The ``horizon``-step-ahead predictions: each sample from the outputs measured up to
        ``horizon`` samples before it, through the model's innovations form (its noise gain
        ``K``); a model without one (white measurement noise) predicts by simulating.
    prediction_fit : ndarray, shape (p,), or None
        Fit in percent per output of the predictions.
    y0 : ndarray, shape (p,), or None
        The output operating point the record was scored at: the model's, or with
        ``offset="estimate"`` the record's own, estimated with the initial state.
    """

    fit: NDArray[np.float64]
    simulated: NDArray[np.float64]
    x0: NDArray[np.float64]
    horizon: int | None = None
    predicted: NDArray[np.float64] | None = None
    prediction_fit: NDArray[np.float64] | None = None
    y0: NDArray[np.float64] | None = None


def compare(model: StateSpaceModel, experiment: Experiment, *, initial_state: str = "estimate",
            horizon: int | None = None, offset: str = "model") -> Comparison:
    """Simulate ``model`` on a record's inputs and score it per output.

    The model maps ``u - u0`` to ``y - y0`` (its own operating point). With
    ``initial_state="estimate"`` (default) the state at the record's first sample is the
    least-squares fit of the free response to what the forced response leaves unexplained,
    so a record that starts anywhere is judged on the model's dynamics, not on its start (an output
    with a dead time shows the states before the record over its first samples: those are its delay
    line's contents, part of the initial state, and simulated as measured, as a model that carries the
    dead time as states would fit them); ``"zero"`` starts from rest. ``horizon`` (samples) also scores
    the ``horizon``-step-ahead predictions (:class:`Comparison`), the predictor started from that same
    state. ``offset="estimate"``: the outputs' operating point is the record's own, an offset per output
    fitted by least squares with the initial state (a record from another day, at another operating
    level: the model's own ``y0`` would score the level difference, not the dynamics); the default
    ``"model"`` holds the model's ``y0``. A level the model was not told costs it the offset's fit:
    ``Comparison.y0`` says what it was scored at.

    Examples
    --------
    >>> import numpy as np
    >>> from erakit import Experiment, StateSpaceModel
    >>> from erakit.validation import compare
    >>> m = StateSpaceModel([[0.9]], [[0.1]], [[1.0]], [[0.0]], dt=1.0)
    >>> u = np.sin(np.arange(200) / 7)[:, None]
    >>> y = m.simulate(u, x0=[3.0])                           # starts away from rest
    >>> bool(compare(m, Experiment(np.arange(200.0), u, y)).fit[0] > 99.99)
    True
    >>> other_day = Experiment(np.arange(200.0), u, y + 40.0)  # the same plant at another level
    >>> round(float(compare(m, other_day, offset="estimate").y0[0]), 6)
    40.0
    """
    if initial_state not in ("estimate", "zero"):
        raise DataError(f"initial_state must be 'estimate' or 'zero'; got {initial_state!r}")
    if offset not in ("model", "estimate"):
        raise DataError(f"offset must be 'model' (the model's operating point) or 'estimate' (the record's own, "
                        f"fitted); got {offset!r}")
    if len(experiment.inputs) != model.n_inputs or len(experiment.outputs) != model.n_outputs:
        raise DataError(f"{experiment.source} has {len(experiment.inputs)} input(s) and {len(experiment.outputs)} "
                        f"output(s); the model needs {model.n_inputs} ({', '.join(model.inputs)}) and "
                        f"{model.n_outputs} ({', '.join(model.outputs)})")
    forced = model.simulate(experiment.u - model.u0, deviation=True)
    x0 = np.zeros(model.n_states)
    y0 = np.array(model.y0, dtype=float)
    p, N = model.n_outputs, experiment.n_samples
    held = np.zeros(experiment.y.shape, bool)
    # the state and the offsets from what was measured, not from a gap's fill-in
    ok = np.ones(N, bool) if experiment.missing is None else experiment.measured
    if initial_state == "estimate" and model.n_states:
        # a delayed output's first samples show the states before the record, moved by inputs before it: the
        # delay line's contents, part of the initial state (as where the dead time is carried by states), are
        # those samples themselves, and the state at the first sample fits the rest (held at C x0 instead, a
        # 3x3 model with 5-sample sensor dead times read 84 % on a record's last third, 92 % simulated through)
        held = (np.arange(N)[:, None] < model.output_delay[None, :]) & ok[:, None]
    fit_rows = ok[:, None] & ~held
    free_state = initial_state == "estimate" and model.n_states > 0
    if free_state or offset == "estimate":
        # the columns: the free response of each initial state, and a constant per output for its offset
        O = free_response(model, N) if free_state else np.zeros((N, p, 0))
        if offset == "estimate":
            O = np.concatenate([O, np.broadcast_to(np.eye(p), (N, p, p))], axis=2)
        rest = experiment.y - y0 - forced
        # each output weighed by its own spread, so that units do not decide which output the state fits
        w = 1.0 / np.maximum(np.std(experiment.y[ok], axis=0), 1e-300)
        sol = np.linalg.lstsq((O * w[None, :, None])[fit_rows], (rest * w)[fit_rows], rcond=None)[0]
        forced = forced + O @ sol
        n_x = O.shape[2] - (p if offset == "estimate" else 0)
        x0 = sol[:n_x] if free_state else x0
        y0 = y0 + (sol[n_x:] if offset == "estimate" else 0.0)
    sim = forced + model.y0
    sim[held] = experiment.y[held]
    if horizon is None:
        return Comparison(measured_fit(experiment, sim), sim, x0, y0=y0)
    k = check_int(horizon, "horizon", minimum=1)
    pred = sim if model.noise_gain is None else _predictions(model.replace(y0=y0), experiment, x0, k)
    return Comparison(measured_fit(experiment, sim), sim, x0, k, pred, measured_fit(experiment, pred), y0=y0)


def _predictions(model: StateSpaceModel, e: Experiment, x0: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """``k``-step-ahead predictions of the innovations form: the one-step predictor's states, each
    carried ``k - 1`` samples further on the inputs alone."""
    if model.output_delay.any():
        raise DataError("predictions of a model with output dead times and a noise model are not supported; "
                        "compare its simulation (no horizon) instead")
    aug = model.with_delays_as_states()            # input dead times as shift registers, the plant first
    n, N = aug.n_states, e.n_samples
    K = np.zeros((n, model.n_outputs))
    K[: model.n_states] = model.noise_gain
    A, B, C, D = aug.A, aug.B, aug.C, aug.D
    v, z = e.u - model.u0, e.y - model.y0
    X = np.zeros((N, n))                             # X[t] = x(t | t-1)
    x = np.zeros(n)
    x[: model.n_states] = x0
    for t in range(N):
        X[t] = x
        x = A @ x + B @ v[t] + K @ (z[t] - C @ x - D @ v[t])
    for _ in range(min(k, N) - 1):                   # x(t | t-1-j) from x(t-1 | t-1-j), one sample on;
        # beyond the record's length every prediction starts from the first state: no more to do
        X = np.vstack([X[:1], X[:-1] @ A.T + v[:-1] @ B.T])
    return X @ C.T + v @ D.T + model.y0


@dataclass(frozen=True, eq=False)
class ResidualTests:
    """Whiteness and input cross-correlation of the residuals (simulation errors, or a noise model's one-step
    prediction errors).

    Attributes
    ----------
    lags : int
    whiteness_p : ndarray, shape (p,)
        Ljung-Box p-value per output (residual autocorrelation at lags 1..lags); below
        0.01 the residuals are not white: unmodelled dynamics or coloured noise.
    cross_max : ndarray, shape (p, q)
        Largest |normalised cross-correlation| between each output's residual and
        each input's deviation, lags 0..lags.
    cross_bound : float
        The 99 % bound ``2.58 / sqrt(N)``; above it the model misses part of that
        input's effect.
    """

    lags: int
    whiteness_p: NDArray[np.float64]
    cross_max: NDArray[np.float64]
    cross_bound: float

    @property
    def white(self) -> NDArray[np.bool_]:
        """Per output: residuals pass the whiteness test at the 1 % level."""
        return self.whiteness_p >= 0.01

    @property
    def uncorrelated(self) -> NDArray[np.bool_]:
        """Per channel: residual and input pass the cross-correlation test at the 1 % level."""
        return self.cross_max <= self.cross_bound


def residual_tests(model: StateSpaceModel, experiments: Sequence[Experiment],
                   operating_points: Sequence[tuple[ArrayLike, ArrayLike]] | None = None, *,
                   lags: int = 20, domain: str = "raw",
                   whitening: Sequence[ArrayLike] | None = None,
                   initial_state: str | Sequence[str] = "zero") -> ResidualTests:
    """Residual analysis over one or more records (residuals of each record pooled by lag).

    The residuals are the simulation errors; for a model with a noise gain (the innovations form)
    its one-step prediction errors, which are the ones that should be white.

    Parameters
    ----------
    operating_points : sequence of (u0, y0), optional
        Each record's own rest point (default the model's).
    domain : {"raw", "differenced"}
        Test the residuals as they are, or their first differences (when the noise
        is white on the differenced records, e.g. noise on Markov parameters).
    initial_state : {"zero", "estimate"} or sequence of them
        Simulate each record from rest, or from its least-squares initial state (:func:`compare`: for
        records that start anywhere, whose start a simulation from rest would leave in the residuals);
        one per record where they differ.
    whitening : sequence of array_like, optional
        A noise autoregression per output (the filters ``[1, -a_1, .., -a_k]`` of an output-error
        fit with coloured noise, :attr:`~erakit.refine.Refinement.whitening`): each record's
        residuals are tested through them, as the innovations the fit took them for.
    """
    from scipy.stats import chi2

    exps = list(experiments)
    states = list(initial_state) if isinstance(initial_state, (list, tuple)) else [initial_state] * len(exps)
    if len(states) != len(exps) or any(s not in ("estimate", "zero") for s in states):
        raise DataError(f"initial_state must be 'estimate' or 'zero', or one of them per record ({len(exps)}); "
                        f"got {initial_state!r}")
    ops = operating_points or [(model.u0, model.y0)] * len(exps)
    p, q = model.n_outputs, model.n_inputs
    num_auto = np.zeros((lags + 1, p))
    num_cross = np.zeros((lags + 1, p, q))
    ee = np.zeros(p)
    uu = np.zeros(q)
    N = 0
    for e, (u0, y0), state in zip(exps, ops, states):
        du = e.u - np.asarray(u0, dtype=float)
        if model.noise_gain is not None and not model.output_delay.any():
            at = model.replace(u0=u0, y0=y0)
            r = e.y - _predictions(at, e, compare(at, e).x0, 1)
        elif state == "estimate":
            r = e.y - compare(model.replace(u0=u0, y0=y0), e).simulated
        else:
            r = e.y - (model.simulate(du, deviation=True) + np.asarray(y0, dtype=float))
        ok = e.measured
        if domain == "differenced":
            r, du, ok = np.diff(r, axis=0), np.diff(du, axis=0), ok[1:] & ok[:-1]
        r = r - r[ok].mean(axis=0)
        if whitening is not None:
            r = np.column_stack([lfilter(np.asarray(c, float), [1.0], r[:, a]) for a, c in enumerate(whitening)])
            # a filtered residual is no measurement where its window reaches a sample not measured
            ok = ~reached(~ok, max(len(c) for c in whitening) - 1)
        # a sample not measured counts nowhere (its products are zero, and it is not counted)
        r = r * ok[:, None]
        n = r.shape[0]
        N += int(ok.sum())
        ee += np.sum(r * r, axis=0)
        uu += np.sum(du * du, axis=0)
        for k in range(lags + 1):
            num_auto[k] += np.sum(r[k:] * r[: n - k], axis=0)
            num_cross[k] += r[k:].T @ du[: n - k]
    rho = num_auto[1:] / np.where(ee > 0, ee, 1)[None, :]
    Q = N * (N + 2) * np.sum(rho ** 2 / (N - np.arange(1, lags + 1))[:, None], axis=0)
    pval = chi2.sf(Q, lags)
    cross = np.abs(num_cross) / np.sqrt(np.where(ee > 0, ee, 1)[None, :, None] * np.where(uu > 0, uu, 1)[None, None, :])
    return ResidualTests(lags, pval, cross.max(axis=0), 2.58 / np.sqrt(N))
