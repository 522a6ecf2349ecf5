"""The cooling-system benchmark plant and its test simulators.

The plant is the vapor-compression machine of Machado (1996) used by the
founding paper (continuous time, seconds)::

    G11 = -5.6 / (45 s + 1)                 G12 = 2.5 / (60 s + 1)
    G21 = 34 (-36 s + 1) / ((26 s + 1)(68 s + 1))
    G22 = 22 (630 s + 1) / ((80 s + 1)(90 s + 1))

Inputs: ``valve`` (expansion-valve opening, %), ``speed`` (compressor speed, %);
outputs: ``superheat`` (K) and ``power`` (cooling power, W). McMillan degree 6.

Two noise settings, never to be confused (``benchmark.md``):

* ``"paper"``: Gaussian noise of std ``level`` (default 0.10) x the RMS of each
  channel's impulse response over the post-step record, added to the Markov
  parameters after differencing (the founding paper's "10 % white noise");
* ``"measurement"``: Gaussian noise on the measured outputs, std ``level`` x the
  largest steady step change of that output over the step tests, added before
  anything else (what a real plant gives; 0.02 is a good sensor, 0.10 a poor one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike, NDArray

from .._validation import check_choice, check_int, check_positive
from ..data import Experiment
from ..exceptions import ParameterError
from ..models import StateSpaceModel

__all__ = [
    "COOLING_INPUTS", "COOLING_OUTPUTS", "COOLING_OPERATING_POINT", "COOLING_TIME_CONSTANTS_S",
    "cooling_entries", "cooling_plant", "simulate_closed_loop_test", "simulate_impulse_tests", "simulate_random_binary_test",
    "simulate_staggered_test", "simulate_step_tests", "stack_channels",
]

COOLING_INPUTS = ("valve", "speed")
COOLING_OUTPUTS = ("superheat", "power")
#: (valve %, speed %) and (superheat K, power W) at the benchmark's operating point.
COOLING_OPERATING_POINT = ((40.0, 55.0), (8.0, 1500.0))
#: The plant's six time constants in seconds.
COOLING_TIME_CONSTANTS_S = (26.0, 45.0, 60.0, 68.0, 80.0, 90.0)


def cooling_entries() -> dict[tuple[int, int], tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """The four transfer functions as ``{(output, input): (num, den)}``, polynomials in s."""
    return {
        (0, 0): (np.array([-5.6]), np.array([45.0, 1.0])),
        (0, 1): (np.array([2.5]), np.array([60.0, 1.0])),
        (1, 0): (34.0 * np.array([-36.0, 1.0]), np.polymul([26.0, 1.0], [68.0, 1.0])),
        (1, 1): (22.0 * np.array([630.0, 1.0]), np.polymul([80.0, 1.0], [90.0, 1.0])),
    }


def stack_channels(blocks: dict[tuple[int, int], tuple[NDArray, ...]], p: int,
                   q: int) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``(A, B, C, D)`` of the channels' realizations ``blocks[(output, input)] = (a, b, c, d)``
    (SISO each, e.g. ``scipy.signal.tf2ss``) stacked block-diagonally, channels in sorted order."""
    n = sum(b[0].shape[0] for b in blocks.values())
    A = np.zeros((n, n))
    B = np.zeros((n, q))
    C = np.zeros((p, n))
    D = np.zeros((p, q))
    i = 0
    for (r, c), (a, b, cc, d) in sorted(blocks.items()):
        k = a.shape[0]
        A[i:i + k, i:i + k], B[i:i + k, c:c + 1], C[r:r + 1, i:i + k] = a, b, cc
        D[r, c] = d[0, 0]
        i += k
    return A, B, C, D


def cooling_plant(*, dt: float = 0.0, output_delay_s: ArrayLike = (0.0, 0.0),
                  operating_point: bool = True, entrywise_discretization: bool = False) -> StateSpaceModel:
    """The benchmark plant as a state-space model.

    Each of the four entries is realized on its own in controller-canonical form
    (``scipy.signal.tf2ss``) and the four are stacked block-diagonally: the
    realization that reproduces the paper's Table 1.

    Parameters
    ----------
    dt : float
        0.0 (default) for the continuous plant, else the ZOH sample time in seconds.
    output_delay_s : array_like
        Sensor dead times (superheat, power) in seconds.
    operating_point : bool
        Attach the benchmark operating point (valve 40 %, speed 55 %, 8 K, 1500 W).
    entrywise_discretization : bool
        For ``dt > 0``: ZOH-discretize each entry's transfer function first and then
        realize it (the paper's discrete Table 1 realization) instead of
        discretizing the stacked continuous realization. Same input-output map.

    Examples
    --------
    >>> from erakit.benchmark import cooling_plant
    >>> import numpy as np
    >>> np.round(cooling_plant().dc_gain(), 6).tolist()
    [[-5.6, 2.5], [34.0, 22.0]]
    """
    dt = check_positive(dt, "dt", allow_zero=True)
    entries = cooling_entries()
    if dt > 0 and entrywise_discretization:
        blocks = {}
        for key, (num, den) in entries.items():
            nd, dd, _ = sig.cont2discrete((num, den), dt, method="zoh")
            nd = np.squeeze(nd)
            # ZOH leaves a leading numerator coefficient at rounding level: drop it
            while nd.size > 1 and abs(nd[0]) <= 1e-12 * np.max(np.abs(nd)):
                nd = nd[1:]
            blocks[key] = sig.tf2ss(nd, dd)
        A, B, C, D = stack_channels(blocks, 2, 2)
        cont = None
    else:
        A, B, C, D = stack_channels({k: sig.tf2ss(*v) for k, v in entries.items()}, 2, 2)
        cont = StateSpaceModel(A, B, C, D, dt=0.0)
    u0, y0 = COOLING_OPERATING_POINT if operating_point else ((0.0, 0.0), (0.0, 0.0))
    kw = dict(inputs=COOLING_INPUTS, outputs=COOLING_OUTPUTS, u0=u0, y0=y0,
              output_delay_s=output_delay_s, provenance={"method": "benchmark plant (Machado 1996)"})
    if cont is None:
        return StateSpaceModel(A, B, C, D, dt=dt, **kw)
    model = cont.replace(**kw)
    return model.c2d(dt) if dt > 0 else model


@dataclass(frozen=True)
class _Noise:
    kind: str
    level: float


def _check_noise(noise: str, level: float | None) -> _Noise:
    check_choice(noise, "noise", ("none", "paper", "measurement"))
    if noise == "none":
        return _Noise("none", 0.0)
    lvl = (0.10 if noise == "paper" else 0.02) if level is None else check_positive(level, "level", allow_zero=True)
    return _Noise(noise, lvl)


def simulate_step_tests(*, noise: str = "none", level: float | None = None, seed: int | None = 0,
                        n_samples: int = 1500, step_time_s: float = 50.0,
                        amplitudes: Sequence[float] = (2.0, 5.0), dt: float = 1.0,
                        output_delay_s: ArrayLike = (0.0, 0.0),
                        operating_point: tuple[Sequence[float], Sequence[float]] | None = None,
                        plant: StateSpaceModel | None = None) -> list[Experiment]:
    """Step tests of the benchmark plant, one per input (the paper's protocol).

    Parameters
    ----------
    noise : {"none", "paper", "measurement"}
        Noise setting (see the module notes).
    level : float, optional
        Noise level: 0.10 by default for ``"paper"``, 0.02 for ``"measurement"``.
    seed : int or None
        Seed of the noise generator.
    n_samples : int
        Samples per test (the record includes the rest period).
    step_time_s : float
        Time of the step (the rest period before it gives the operating point).
    amplitudes : sequence of float
        Step size on each input, in input units.
    dt : float
        Sample time in seconds.
    output_delay_s : array_like
        Sensor dead times of (superheat, power), whole multiples of dt.
    operating_point : (u0, y0), optional
        Offsets (default the benchmark's: valve 40, speed 55, 8 K, 1500 W).
    plant : StateSpaceModel, optional
        Another continuous or discrete plant to test instead (its own dt must match).

    Returns
    -------
    list of Experiment
        One record per input, named ``step_<input>``.
    """
    spec = _check_noise(noise, level)
    n_samples = check_int(n_samples, "n_samples", minimum=3)
    dt = check_positive(dt, "dt")
    model = _discrete_plant(plant, dt, output_delay_s, operating_point)
    q = model.n_inputs
    amps = _amplitudes(amplitudes, q, "amplitudes")
    k0 = int(round(step_time_s / dt))
    if not 1 <= k0 < n_samples - 1:
        raise ParameterError(f"step_time_s={step_time_s} must leave rest samples before and after the step "
                             f"within {n_samples} samples of {dt} s")
    rng = np.random.default_rng(seed)
    t = np.arange(n_samples) * dt
    exps = []
    gain = model.dc_gain()
    meas_scale = np.max(np.abs(gain * amps[None, :]), axis=1)  # largest steady change per output
    for j in range(q):
        u = np.tile(model.u0, (n_samples, 1))
        u[k0:, j] += amps[j]
        if spec.kind == "paper":
            h = model.markov_parameters(n_samples - k0)[:, :, j]
            rms = np.sqrt(np.mean(h ** 2, axis=0))
            h_noisy = h + spec.level * rms[None, :] * rng.standard_normal(h.shape)
            y = np.tile(model.y0, (n_samples, 1))
            y[k0:] += amps[j] * np.cumsum(h_noisy, axis=0)
        else:
            y = model.simulate(u)
            if spec.kind == "measurement":
                y = y + spec.level * meas_scale[None, :] * rng.standard_normal(y.shape)
        exps.append(Experiment(t, u, y, inputs=model.inputs, outputs=model.outputs,
                               source=f"step_{model.inputs[j]}"))
    return exps


def simulate_impulse_tests(*, noise: str = "none", level: float | None = None, seed: int | None = 0,
                           n_samples: int = 1500, pulse_time_s: float = 50.0,
                           areas: Sequence[float] = (2.0, 5.0), dt: float = 1.0,
                           output_delay_s: ArrayLike = (0.0, 0.0),
                           operating_point: tuple[Sequence[float], Sequence[float]] | None = None,
                           plant: StateSpaceModel | None = None) -> list[Experiment]:
    """One-sample pulse tests, one per input; ``noise`` as in :func:`simulate_step_tests`.

    With ``"measurement"`` noise the std is ``level`` x the peak of each output's
    pulse responses; with ``"paper"`` noise it is ``level`` x the RMS of the Markov
    parameters, as for steps.
    """
    spec = _check_noise(noise, level)
    n_samples = check_int(n_samples, "n_samples", minimum=3)
    dt = check_positive(dt, "dt")
    model = _discrete_plant(plant, dt, output_delay_s, operating_point)
    q = model.n_inputs
    areas = _amplitudes(areas, q, "areas")
    k0 = int(round(pulse_time_s / dt))
    if not 1 <= k0 < n_samples - 1:
        raise ParameterError(f"pulse_time_s={pulse_time_s} must leave samples before and after the pulse")
    rng = np.random.default_rng(seed)
    t = np.arange(n_samples) * dt
    h = model.markov_parameters(n_samples - k0)
    peak = np.max(np.abs(h * areas[None, None, :]), axis=(0, 2))
    exps = []
    for j in range(q):
        u = np.tile(model.u0, (n_samples, 1))
        u[k0, j] += areas[j]
        hj = h[:, :, j]
        if spec.kind == "paper":
            rms = np.sqrt(np.mean(hj ** 2, axis=0))
            hj = hj + spec.level * rms[None, :] * rng.standard_normal(hj.shape)
        y = np.tile(model.y0, (n_samples, 1))
        y[k0:] += areas[j] * hj
        if spec.kind == "measurement":
            y = y + spec.level * peak[None, :] * rng.standard_normal(y.shape)
        exps.append(Experiment(t, u, y, inputs=model.inputs, outputs=model.outputs,
                               source=f"impulse_{model.inputs[j]}"))
    return exps


def simulate_staggered_test(*, level: float = 0.02, seed: int | None = 0, n_samples: int = 2400,
                            step_times_s: Sequence[float] = (100.0, 1200.0), amplitudes: Sequence[float] = (2.0, 5.0),
                            dt: float = 1.0, output_delay_s: ArrayLike = (0.0, 0.0),
                            operating_point: tuple[Sequence[float], Sequence[float]] | None = None,
                            plant: StateSpaceModel | None = None) -> Experiment:
    """One record with a step on each input at its own time (valve at 100 s, speed at 1200 s).

    Measurement noise of ``level`` x the largest steady step change of each output,
    as for :func:`simulate_step_tests`.
    """
    model = _discrete_plant(plant, check_positive(dt, "dt"), output_delay_s, operating_point)
    amps = _amplitudes(amplitudes, model.n_inputs, "amplitudes")
    n_samples = check_int(n_samples, "n_samples", minimum=3)
    u = np.tile(model.u0, (n_samples, 1))
    for j, ts in enumerate(step_times_s):
        k = int(round(ts / dt))
        if not 1 <= k < n_samples:
            raise ParameterError(f"step time {ts} s is outside the record of {n_samples} samples of {dt} s")
        u[k:, j] += amps[j]
    return _measured(model, u, amps, level, seed, "staggered_steps")


def simulate_random_binary_test(*, level: float = 0.05, seed: int | None = 0, n_samples: int = 3000,
                                dt: float = 2.0, hold_samples: tuple[int, int] = (5, 60),
                                amplitudes: Sequence[float] = (2.0, 5.0), output_delay_s: ArrayLike = (0.0, 0.0),
                                operating_point: tuple[Sequence[float], Sequence[float]] | None = None,
                                plant: StateSpaceModel | None = None) -> Experiment:
    """A random binary test on all inputs at once: each input switches between its rest level and
    rest + amplitude, holding each level for a random number of samples in ``hold_samples``.

    The plant rests at the operating point before the record starts. Measurement noise
    of ``level`` x the largest steady change the amplitudes can cause on each output.
    """
    model = _discrete_plant(plant, check_positive(dt, "dt"), output_delay_s, operating_point)
    amps = _amplitudes(amplitudes, model.n_inputs, "amplitudes")
    n_samples = check_int(n_samples, "n_samples", minimum=3)
    lo, hi = hold_samples
    if not 1 <= lo <= hi:
        raise ParameterError(f"hold_samples must be (min, max) with 1 <= min <= max; got {hold_samples}")
    rng = np.random.default_rng(None if seed is None else seed + 7919)
    u = np.tile(model.u0, (n_samples, 1))
    for j in range(model.n_inputs):
        k, high = int(rng.integers(lo, hi + 1)), True  # a first rest segment, then switching
        while k < n_samples:
            hold = int(rng.integers(lo, hi + 1))
            if high:
                u[k:k + hold, j] += amps[j]
            high = not high
            k += hold
    return _measured(model, u, amps, level, seed, "random_binary")


def simulate_closed_loop_test(*, level: float = 0.01, load_noise: Sequence[float] = (0.3, 0.75),
                              seed: int | None = 0, n_samples: int = 4000, dt: float = 2.0,
                              dither: Sequence[float] = (1.0, 2.5), setpoint_steps: Sequence[float] = (2.0, 300.0),
                              hold_s: tuple[float, float] = (300.0, 800.0), pi_gains: Sequence[float] = (-0.1, 0.02),
                              pi_integral_s: Sequence[float] = (45.0, 85.0), output_delay_s: ArrayLike = (0.0, 0.0),
                              operating_point: tuple[Sequence[float], Sequence[float]] | None = None,
                              plant: StateSpaceModel | None = None) -> Experiment:
    """A record taken with the loops closed: output i held at its set point by input i.

    On the cooling plant: superheat by the valve, power by the speed. PI controllers act on the
    measured outputs (``u = u0 + Kc (e + dt/Ti sum e)``, ``e = r - y``, the input of a sample
    computed from that sample's measurement); each set point steps at random by up to
    ``setpoint_steps`` about the operating point, holding each value for a random time in
    ``hold_s``; a random binary dither of ``dither`` (input units) is added to the controller
    outputs. Disturbances: white load noise of std ``load_noise`` (input units) entering the plant
    with the inputs, so that it reaches the outputs coloured by the plant's dynamics, and white
    measurement noise of std ``level`` x the largest set-point step of each output.

    The inputs are correlated with past disturbances through the loop: output-error and subspace
    fits are biased on such a record; a prediction-error fit with a noise model is not.
    """
    model = _discrete_plant(plant, check_positive(dt, "dt"), output_delay_s, operating_point)
    p, q = model.n_outputs, model.n_inputs
    loops = min(p, q)
    if np.any(model.D):
        raise ParameterError("the closed-loop simulation needs a strictly proper plant (D = 0): with a "
                             "feedthrough the loop is algebraic")
    n_samples = check_int(n_samples, "n_samples", minimum=3)
    level = check_positive(level, "level", allow_zero=True)
    kc, ti = (np.asarray(v, dtype=float) for v in (pi_gains, pi_integral_s))
    amps_d, steps, load = (np.asarray(v, dtype=float) for v in (dither, setpoint_steps, load_noise))
    if kc.shape != (loops,) or ti.shape != (loops,) or steps.shape != (loops,):
        raise ParameterError(f"pi_gains, pi_integral_s and setpoint_steps must hold one value per loop ({loops})")
    if amps_d.shape != (q,) or load.shape != (q,):
        raise ParameterError(f"dither and load_noise must hold one value per input ({q})")
    rng = np.random.default_rng(None if seed is None else seed + 104729)
    hold = (max(1, int(hold_s[0] / dt)), max(1, int(hold_s[1] / dt)))
    r = np.tile(model.y0[:loops], (n_samples, 1))
    dith = np.zeros((n_samples, q))
    for a in range(loops):
        k = 0
        while k < n_samples:
            h = int(rng.integers(hold[0], hold[1] + 1))
            r[k:k + h, a] += steps[a] * rng.uniform(-1, 1)
            k += h
    for j in range(q):
        k, sign = 0, 1.0
        while k < n_samples:
            h = int(rng.integers(2, 12))
            dith[k:k + h, j] = sign * amps_d[j]
            sign, k = -sign, k + h
    w = load[None, :] * rng.standard_normal((n_samples, q))
    meas = level * np.abs(np.concatenate([steps, np.ones(p - loops)]))[None, :] * rng.standard_normal((n_samples, p))
    A, B, C = model.A, model.B, model.C
    dout = model.output_delay
    x = np.zeros(model.n_states)
    z = np.zeros((n_samples, p))                      # the plant's outputs before the sensor delays
    u, y = np.zeros((n_samples, q)), np.zeros((n_samples, p))
    s = np.zeros(loops)
    for k in range(n_samples):
        z[k] = C @ x
        y[k] = z[np.maximum(k - dout, 0), np.arange(p)] + model.y0 + meas[k]
        e = r[k] - y[k, :loops]
        s += e
        u[k] = model.u0 + dith[k]
        u[k, :loops] += kc * (e + dt / ti * s)
        x = A @ x + B @ (u[k] - model.u0 + w[k])
    t = np.arange(n_samples) * dt
    return Experiment(t, u, y, inputs=model.inputs, outputs=model.outputs, source="closed_loop")


def _amplitudes(values: Sequence[float], q: int, name: str) -> NDArray[np.float64]:
    amps = np.asarray(values, dtype=float)
    if amps.shape != (q,) or np.any(amps == 0):
        raise ParameterError(f"{name} must hold {q} nonzero values; got {list(values)}")
    return amps


def _measured(model: StateSpaceModel, u: NDArray[np.float64], amps: NDArray[np.float64], level: float,
              seed: int | None, source: str) -> Experiment:
    """Simulate and add measurement noise of ``level`` x each output's largest steady step change."""
    level = check_positive(level, "level", allow_zero=True)
    scale = np.max(np.abs(model.dc_gain() * amps[None, :]), axis=1)
    y = model.simulate(u)
    y = y + level * scale[None, :] * np.random.default_rng(seed).standard_normal(y.shape)
    t = np.arange(u.shape[0]) * model.dt
    return Experiment(t, u, y, inputs=model.inputs, outputs=model.outputs, source=source)


def _discrete_plant(plant: StateSpaceModel | None, dt: float, output_delay_s: ArrayLike,
                    operating_point) -> StateSpaceModel:
    if plant is None:
        model = cooling_plant(dt=dt, output_delay_s=output_delay_s)
    else:
        model = plant if plant.is_discrete else plant.c2d(dt)
        if abs(model.dt - dt) > 1e-12 * dt:
            raise ParameterError(f"plant has dt={model.dt} but dt={dt} was asked for")
        if np.any(np.asarray(output_delay_s, dtype=float)):
            model = model.replace(output_delay_s=output_delay_s)
    if operating_point is not None:
        model = model.replace(u0=operating_point[0], y0=operating_point[1])
    return model
