"""Pairing analysis and MIMO controllers designed on a (reduced) identified model.

Everything works in deviation variables about the model's operating point
(``u0``/``y0``) and at the model's sample time; dead times are realized as shift
registers for the design, so the controllers predict through them.

* :func:`interaction`: relative gain array at DC and over frequency, condition number,
  strong and weak directions, and the pairing the RGA recommends.
* :func:`design_pi`: decentralized PI on the RGA pairing, tuned by Skogestad's SIMC rules
  on a first-order-plus-dead-time fit of each paired channel: what industry runs.
* :func:`design_lqi`: LQR with integral action on the input moves (a rate penalty), and a
  Kalman filter whose measurement noise is the identification's residual level.
* :func:`design_mpc`: offset-free MPC (output-disturbance estimator) with input limits,
  input rate limits and soft output minimums, solved by OSQP, warm-started.

The linear designs are :class:`LinearController` objects: a discrete state-space map from
``[references; measured outputs]`` to plant inputs that can be written to a file
(``erakit-controller/1``) and closed around any simulator.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import permutations
from typing import Any

import numpy as np
import scipy.linalg as la
import scipy.optimize as opt
from numpy.typing import ArrayLike, NDArray

from ._validation import check_positive, write_atomic
from .exceptions import ModelError, ParameterError
from .models import StateSpaceModel

__all__ = ["Interaction", "Limits", "LinearController", "MpcController", "design_lqi", "design_mpc",
           "design_pi", "interaction", "CONTROLLER_FORMAT"]

CONTROLLER_FORMAT = "erakit-controller/1"


# ------------------------------------------------------------------ analysis
@dataclass(frozen=True, eq=False)
class Interaction:
    """Interaction measures of a square plant.

    Attributes
    ----------
    rga_dc : ndarray (p, p)
        Relative gain array at DC, ``G(0) * inv(G(0)).T``.
    frequency_hz : ndarray
    rga : ndarray (nf, p, p), complex
        The RGA over frequency (dead times included).
    pairing : tuple of int
        ``pairing[i]`` is the input paired with output ``i``: the permutation with the
        smallest RGA number ``sum |RGA - I_pairing|`` at DC among those with no negative
        paired relative gain.
    rga_number : float
        Of that pairing at DC.
    condition_number : float
        ``sigma_max / sigma_min`` of ``G(0)``.
    singular_values : ndarray
        Of ``G(0)``.
    strong_input, weak_input, strong_output, weak_output : ndarray
        The input and output singular directions of ``G(0)`` for the largest and smallest
        singular value: the weak direction is what the plant barely moves.
    """

    rga_dc: NDArray[np.float64]
    frequency_hz: NDArray[np.float64]
    rga: NDArray[np.complex128]
    pairing: tuple[int, ...]
    rga_number: float
    condition_number: float
    singular_values: NDArray[np.float64]
    strong_input: NDArray[np.float64]
    weak_input: NDArray[np.float64]
    strong_output: NDArray[np.float64]
    weak_output: NDArray[np.float64]

    def to_dict(self) -> dict[str, Any]:
        return {"rga_dc": self.rga_dc.tolist(), "pairing": list(self.pairing), "rga_number": self.rga_number,
                "condition_number": self.condition_number, "singular_values": self.singular_values.tolist(),
                "strong_input": self.strong_input.tolist(), "weak_input": self.weak_input.tolist()}


def _rga(G: NDArray) -> NDArray:
    return G * np.linalg.inv(G).T


def interaction(model: StateSpaceModel, frequency_hz: ArrayLike | None = None) -> Interaction:
    """RGA, condition number, directions and the recommended pairing of a square model.

    Examples
    --------
    >>> from erakit.benchmark import cooling_plant
    >>> from erakit.control import interaction
    >>> ia = interaction(cooling_plant(dt=1.0))
    >>> ia.pairing, round(float(ia.rga_dc[0, 0]), 4)
    ((0, 1), 0.5917)
    """
    p, q = model.n_outputs, model.n_inputs
    if p != q:
        raise ModelError(f"the RGA needs a square plant; this one has {p} outputs and {q} inputs. "
                         "Pick as many outputs as inputs to control.")
    G0 = model.dc_gain()
    if np.linalg.cond(G0) > 1e12:
        raise ModelError("the DC gain matrix is singular: the inputs cannot set the outputs independently")
    if frequency_hz is None:
        fmax = 0.5 / model.dt if model.is_discrete else 1.0
        frequency_hz = np.geomspace(fmax * 1e-4, fmax, 200)
    f = np.asarray(frequency_hz, float)
    rga_f = np.array([_rga(G) for G in model.frequency_response(f)])
    lam = _rga(G0)
    best, best_num = None, np.inf
    for perm in permutations(range(p)):
        gains = np.array([lam[i, perm[i]] for i in range(p)])
        E = np.zeros((p, p))
        E[np.arange(p), perm] = 1
        num = float(np.abs(lam - E).sum())
        if np.all(gains > 0) and num < best_num:
            best, best_num = perm, num
    if best is None:
        raise ModelError("every pairing has a negative relative gain at DC: decentralized control would "
                         "lose integrity; use a multivariable design (lqi or mpc)")
    U, s, Vt = np.linalg.svd(G0)
    return Interaction(rga_dc=lam, frequency_hz=f, rga=rga_f, pairing=tuple(int(j) for j in best),
                       rga_number=best_num, condition_number=float(s[0] / s[-1]), singular_values=s,
                       strong_input=Vt[0], weak_input=Vt[-1], strong_output=U[:, 0], weak_output=U[:, -1])


# ------------------------------------------------------------------ limits
@dataclass(frozen=True)
class Limits:
    """Actuator and output limits in deviation units about the model's operating point.

    Parameters
    ----------
    u_min, u_max : array_like (q,)
        Input range (``-inf``/``inf`` for none).
    rate_max : array_like (q,)
        Largest input change per second (``inf`` for none).
    y_min : array_like (p,)
        Output minimums (``-inf`` for none); MPC treats them as soft constraints.
    """

    u_min: NDArray[np.float64]
    u_max: NDArray[np.float64]
    rate_max: NDArray[np.float64]
    y_min: NDArray[np.float64]

    @classmethod
    def none(cls, q: int, p: int) -> Limits:
        return cls(np.full(q, -np.inf), np.full(q, np.inf), np.full(q, np.inf), np.full(p, -np.inf))

    @classmethod
    def absolute(cls, model: StateSpaceModel, *, u_min: ArrayLike, u_max: ArrayLike, rate_max: ArrayLike,
                 y_min: ArrayLike | None = None) -> Limits:
        """Limits given in the data's absolute units, shifted to the model's operating point."""
        q, p = model.n_inputs, model.n_outputs

        def vec(v, n, name, default):
            a = np.full(n, default) if v is None else np.broadcast_to(np.asarray(v, float), (n,)).copy()
            if np.any(np.isnan(a)):
                raise ParameterError(f"{name} must not hold NaN")
            return a
        lim = cls(vec(u_min, q, "u_min", -np.inf) - model.u0, vec(u_max, q, "u_max", np.inf) - model.u0,
                  vec(rate_max, q, "rate_max", np.inf), vec(y_min, p, "y_min", -np.inf) - model.y0)
        if np.any(lim.u_min >= lim.u_max) or np.any(lim.rate_max <= 0):
            raise ParameterError("each u_min must be below u_max and each rate_max positive")
        if np.any(lim.u_min > 0) or np.any(lim.u_max < 0):
            raise ParameterError("the operating point u0 lies outside [u_min, u_max]")
        return lim

    def clip(self, u: NDArray, u_prev: NDArray, dt: float) -> NDArray:
        """What the actuator applies: the command held to the rate and range limits."""
        step = self.rate_max * dt
        return np.clip(np.clip(u, u_prev - step, u_prev + step), self.u_min, self.u_max)


# ----------------------------------------------------------- design models
@dataclass(frozen=True, eq=False)
class _DesignModel:
    """The delay-free discrete model a controller is designed on."""

    A: NDArray
    B: NDArray
    C: NDArray   # measured outputs (after the sensor dead times)
    Cp: NDArray  # the physical outputs (before the sensor dead times), for costs and constraints
    dt: float
    source: StateSpaceModel


def _design_model(model: StateSpaceModel) -> _DesignModel:
    if not model.is_discrete:
        raise ModelError("controllers are designed on a discrete model; use model.c2d(dt) first")
    if model.n_outputs != model.n_inputs:
        raise ModelError(f"the controllers need as many inputs as outputs; this model has "
                         f"{model.n_inputs} inputs and {model.n_outputs} outputs")
    if not model.is_stable():
        raise ModelError("the design model is unstable; controllers here assume a stable plant model "
                         "(identify a lower order or reduce it first)")
    ghosts = [m for m in model.modes().near_nyquist(model.dt) if m.kind != "real"]
    if ghosts:
        # an oscillation the sampling cannot resolve is noise or aliasing, and a controller that
        # believes in it (it may dominate the Hankel values) puts its gain there
        desc = ", ".join(m.describe() for m in ghosts)
        raise ModelError(f"the design model has mode(s) the sampling cannot resolve ({desc}; Nyquist "
                         f"{0.5 / model.dt:g} Hz): they are noise or aliasing, not plant dynamics. Identify with "
                         "the automatic order (or a lower one) before designing a controller")
    # a sampled plant has no direct feedthrough (an identified D is noise), and a D-free
    # model lets the controller act on the sample it has just measured
    model = model.replace(D=np.zeros_like(model.D))
    inner = model.replace(output_delay_s=None).with_delays_as_states()
    full = model.with_delays_as_states()
    Cp = np.zeros_like(full.C)
    Cp[:, :inner.n_states] = inner.C
    return _DesignModel(full.A, full.B, full.C, Cp, model.dt, model)


def _steady_state_map(dm: _DesignModel) -> tuple[NDArray, NDArray]:
    """Xr, Ur with x_ss = Xr r, u_ss = Ur r: the equilibrium where the outputs equal r."""
    n, q = dm.B.shape
    p = dm.C.shape[0]
    M = np.block([[np.eye(n) - dm.A, -dm.B], [dm.C, np.zeros((p, q))]])
    rhs = np.vstack([np.zeros((n, p)), np.eye(p)])
    sol = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return sol[:n], sol[n:]


def _noise_std(model: StateSpaceModel, noise_std: ArrayLike | None) -> NDArray:
    if noise_std is not None:
        v = np.broadcast_to(np.asarray(noise_std, float), (model.n_outputs,)).copy()
    elif "residual_std" in model.uncertainty:
        v = np.asarray(model.uncertainty["residual_std"], float)
    else:
        # no residuals known: 1 % of each output's largest DC response to a unit input
        v = 0.01 * np.abs(model.dc_gain()).max(axis=1)
    if v.shape != (model.n_outputs,) or np.any(~np.isfinite(v)) or np.any(v <= 0):
        raise ParameterError(f"noise_std must hold {model.n_outputs} positive values; got {v.tolist()}")
    return v


def _kalman(A, C, Qw, Rv, S=None) -> tuple[NDArray, NDArray]:
    """Kalman gains ``(M, Kp)``: the current estimate ``x(k|k) = x(k|k-1) + M e`` and the predictor
    ``x(k+1|k) = A x(k|k-1) + B u + Kp e``, ``e = y - C x(k|k-1)``, for process noise ``Qw``,
    measurement noise ``Rv`` and their cross-covariance ``S`` (``Kp = A M`` without one)."""
    P = la.solve_discrete_are(A.T, C.T, Qw, Rv, s=S)
    Re_inv = np.linalg.inv(C @ P @ C.T + Rv)
    M = P @ C.T @ Re_inv
    return M, A @ M + (0 if S is None else S @ Re_inv)


def _innovations_noise(model: StateSpaceModel, dm: _DesignModel) -> tuple[NDArray, NDArray, NDArray] | None:
    """The identified noise model on the design states: ``(Q, R, S)`` of ``x+ = A x + B u + K e``,
    ``y = C x + e`` (``Q = K Sigma K^T``, ``R = Sigma``, ``S = K Sigma``), the delay states unreached by
    the noise; None where the model carries no ``K`` or delays its outputs (the noise would then
    reach the measurement late, which this form does not say)."""
    K, Sig = model.noise_gain, model.innovations_covariance
    if K is None or model.output_delay.any():
        return None
    Kx = np.zeros((dm.A.shape[0], K.shape[1]))
    Kx[:K.shape[0]] = K           # the plant's states come first, the input-delay registers after
    return Kx @ Sig @ Kx.T, Sig, Kx @ Sig


def _plant_noise(model: StateSpaceModel, dm: _DesignModel, *, from_model: bool, sig: NDArray, span: NDArray,
                 disturbance: float) -> tuple[NDArray, NDArray, NDArray | None, bool]:
    """The observer's ``(Q, R, S)`` on the design states and whether they are the identified noise
    model's (``from_model`` and the model carries ``K``): else input disturbances of ``disturbance``
    x the input ``span`` and white measurement noise ``sig``, without cross-covariance."""
    n = dm.A.shape[0]
    noise = _innovations_noise(model, dm) if from_model else None
    if noise is None:
        return dm.B @ np.diag((disturbance * span) ** 2) @ dm.B.T + 1e-9 * np.eye(n), np.diag(sig ** 2), None, False
    Qn, Rn, Sn = noise
    return Qn + 1e-9 * np.eye(n), Rn, Sn, True


def _output_scales(model: StateSpaceModel, y_scale: ArrayLike | None) -> NDArray:
    if y_scale is None:
        # an output error worth one unit input step's worth of response
        return 0.05 * np.abs(model.dc_gain()).max(axis=1)
    v = np.broadcast_to(np.asarray(y_scale, float), (model.n_outputs,)).copy()
    if np.any(~np.isfinite(v)) or np.any(v <= 0):
        raise ParameterError(f"y_scale must be positive; got {v.tolist()}")
    return v


def _rate_scales(model: StateSpaceModel, limits: Limits) -> NDArray:
    step = limits.rate_max * model.dt
    default = 0.1 * np.ones(model.n_inputs)
    return np.where(np.isfinite(step), step, default)


# ------------------------------------------------------------ controllers
@dataclass(eq=False)
class LinearController:
    """A discrete linear controller with an anti-windup hook.

    With ``w = [r; y]`` (references, then measured outputs, deviation units) and state ``s``::

        u_cmd = Ck s + Dk w
        s+    = F s + G w + H u_applied

    where ``u_applied`` is what the actuator did (the command after the rate and range
    limits): the estimator and the input memory then see the truth, which is the
    anti-windup. Without limits ``u_applied = u_cmd`` and the controller is the LTI
    system ``(Ak, Bk, Ck, Dk) = (F + H Ck, G + H Dk, Ck, Dk)``.
    """

    design: str
    dt: float
    F: NDArray
    G: NDArray
    H: NDArray
    Ck: NDArray
    Dk: NDArray
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    u0: NDArray
    y0: NDArray
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.reset()

    @property
    def Ak(self) -> NDArray:
        return self.F + self.H @ self.Ck

    @property
    def Bk(self) -> NDArray:
        return self.G + self.H @ self.Dk

    def reset(self) -> None:
        """Back to rest at the operating point."""
        self.state = np.zeros(self.F.shape[0])

    def command(self, r: NDArray, y: NDArray) -> NDArray:
        """The input command (deviations) for references ``r`` and measurements ``y``."""
        self._w = np.concatenate([r, y])
        return self.Ck @ self.state + self.Dk @ self._w

    def commit(self, u_applied: NDArray) -> None:
        """Advance one sample, told what the actuator applied."""
        self.state = self.F @ self.state + self.G @ self._w + self.H @ u_applied

    def feedback(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """The measurement-feedback part ``y -> u`` as (A, B, C, D) (references set to zero)."""
        p = len(self.outputs)
        return self.Ak, self.Bk[:, p:], self.Ck, self.Dk[:, p:]

    def to_dict(self) -> dict[str, Any]:
        """The controller as a JSON-ready ``erakit-controller/1`` mapping."""
        return {
            "format": CONTROLLER_FORMAT, "design": self.design, "dt": self.dt,
            "Ak": self.Ak.tolist(), "Bk": self.Bk.tolist(), "Ck": self.Ck.tolist(), "Dk": self.Dk.tolist(),
            # the anti-windup form (the state update sees the applied input): what export --to c runs
            "F": self.F.tolist(), "G": self.G.tolist(), "H": self.H.tolist(),
            "controller_inputs": [f"r_{n}" for n in self.outputs] + [f"y_{n}" for n in self.outputs],
            "controller_outputs": [f"u_{n}" for n in self.inputs],
            "units": "deviations from the operating point", "u0": self.u0.tolist(), "y0": self.y0.tolist(),
            "details": self.details,
        }

    def save(self, path) -> Any:
        import json
        return write_atomic(path, json.dumps(self.to_dict(), indent=1))


def _fopdt(step: NDArray, dt: float) -> tuple[float, float, float]:
    """Gain, time constant and dead time of a first-order-plus-dead-time fit to one step response.

    Overshooting responses (a lead, as in the benchmark's speed-to-power channel) are fitted
    up to their peak, which is what a PI loop on them sees; others over the whole response.
    """
    n = step.size
    k_final = float(step[-1])
    peak = int(np.argmax(np.abs(step)))
    end = peak + 1 if abs(step[peak]) > 1.1 * abs(k_final) and peak > 3 else n
    t = np.arange(end) * dt
    y = step[:end]
    K0 = float(y[-1]) if end < n else k_final

    def model(th):
        K, tau, theta = th
        return np.where(t > theta, K * (1 - np.exp(-(t - theta) / tau)), 0.0)
    rise = np.abs(y) >= 0.63 * abs(K0)
    tau0 = max(dt, float(t[np.argmax(rise)]) if np.any(rise) else t[-1] / 3)
    res = opt.least_squares(lambda th: model(th) - y, [K0, tau0, dt],
                            bounds=([-np.inf, dt / 10, 0.0], [np.inf, 100 * t[-1] + dt, t[-1]]))
    K, tau, theta = res.x
    return float(K), float(tau), float(theta)


def design_pi(model: StateSpaceModel, *, pairing: Sequence[int] | None = None,
              tau_c: ArrayLike | None = None) -> LinearController:
    """Decentralized PI controllers on the RGA pairing, tuned by SIMC (Skogestad 2003).

    Each paired channel's step response (dead times included) is fitted by
    ``K e^{-theta s} / (tau s + 1)``; with half a sample added to theta for the hold,
    ``Kc = tau / (K (tau_c + theta))`` and ``tau_I = min(tau, 4 (tau_c + theta))``, with
    ``tau_c = theta`` (SIMC's "tight control", floored at ``tau / 10`` and two samples)
    unless given. The PI runs in velocity form,
    so a limited actuator does not wind it up.
    """
    _design_model(model)  # the checks every design makes
    p = model.n_outputs
    pairing = tuple(interaction(model).pairing if pairing is None else pairing)
    if sorted(pairing) != list(range(p)):
        raise ParameterError(f"pairing must be a permutation of 0..{p - 1}; got {list(pairing)}")
    horizon = _horizon(model)
    step = model.step_response(horizon)
    Kc, Ki, tunings = np.zeros((p, p)), np.zeros((p, p)), []
    tc = None if tau_c is None else np.broadcast_to(np.asarray(tau_c, float), (p,))
    for i, j in enumerate(pairing):
        K, tau, theta = _fopdt(step[:, i, j], model.dt)
        theta += model.dt / 2
        # SIMC's tight rule tau_c = theta, floored: with almost no dead time it would give a
        # near-deadbeat loop that passes the sensor noise to the actuator
        c = max(theta, tau / 10, 2 * model.dt) if tc is None else float(tc[i])
        kc = tau / (K * (c + theta))
        ti = min(tau, 4 * (c + theta))
        Kc[j, i], Ki[j, i] = kc, kc * model.dt / ti
        tunings.append({"output": model.outputs[i], "input": model.inputs[j], "K": K, "tau_s": tau,
                        "theta_s": theta, "tau_c_s": c, "Kc": kc, "tau_I_s": ti})
    q = p
    # velocity form: u = u_prev + Kc (e - e_prev) + Ki e, e = r - y;  s = [u_prev; e_prev]
    E = np.hstack([np.eye(p), -np.eye(p)])  # e = E w
    Ck = np.hstack([np.eye(q), -Kc])
    Dk = (Kc + Ki) @ E
    F = np.zeros((q + p, q + p))
    G = np.vstack([np.zeros((q, 2 * p)), E])
    H = np.vstack([np.eye(q), np.zeros((p, q))])
    return LinearController("pi", model.dt, F, G, H, Ck, Dk, model.inputs, model.outputs, model.u0, model.y0,
                            {"pairing": list(pairing), "tuning": "SIMC on FOPDT fits", "loops": tunings})


def _horizon(model: StateSpaceModel) -> int:
    """Samples for the slowest mode to settle to 0.1 % (at least 50), dead times included."""
    rho = float(np.max(np.abs(model.poles()))) if model.n_states else 0.0
    settle = np.log(1e-3) / np.log(rho) if 0 < rho < 1 else 50
    delay = float(np.max(model.input_delay, initial=0) + np.max(model.output_delay, initial=0))
    return int(min(max(50, settle + delay), 20000))


def design_lqi(model: StateSpaceModel, *, limits: Limits | None = None, y_scale: ArrayLike | None = None,
               integral_time: float | None = None, noise_std: ArrayLike | None = None,
               move_weight: float = 1.0, reference_time: float | None = None,
               disturbance: float = 3e-4) -> LinearController:
    """LQR with integral action on the input moves, and a Kalman filter.

    The design state is ``[x; u_prev; z]`` (delay-augmented model state, last input,
    integral of the output error) and the design input is the move ``du``. Bryson's
    rule sets the weights: an output error of ``y_scale`` costs as much as a move of
    one rate limit (``limits.rate_max * dt``) times ``move_weight``, and the integral
    has the weight of the output divided by ``integral_time`` squared (default: the
    slowest time constant / 3). The targets ``x_ss, u_ss`` for the reference come
    from the model's steady state, so a reference step acts at once, and the
    integrator removes what the model gets wrong.

    References pass a first-order prefilter with time constant ``reference_time``
    (default ``integral_time``) so that a step asks for moves the actuator can make.

    The Kalman filter assumes random-walk input disturbances of ``disturbance`` x the
    input range per sample and the measurement noise ``noise_std`` (default: the
    identification's residual level in ``model.uncertainty``): the ratio sets how much
    of the sensor noise reaches the actuators. A model that carries the innovations form's
    gain (``model.noise_gain``, from a prediction-error identification) gets that noise model's
    observer instead (its own one-step predictor), unless ``noise_std`` is given.
    """
    dm = _design_model(model)
    n, q = dm.B.shape
    p = dm.C.shape[0]
    limits = limits or Limits.none(q, p)
    ys = _output_scales(model, y_scale)
    rs = _rate_scales(model, limits) / np.sqrt(move_weight)
    if integral_time is None:
        tau = model.modes().time_constants_s
        integral_time = float(np.max(tau)) / 3 if tau.size else 20 * model.dt
    Ti = check_positive(integral_time, "integral_time")
    dt = dm.dt
    # augmented design model: x+ = A x + B (up + du); up+ = up + du; z+ = z + dt (r - C x)
    Aa = np.block([[dm.A, dm.B, np.zeros((n, p))],
                   [np.zeros((q, n)), np.eye(q), np.zeros((q, p))],
                   [-dt * dm.C, np.zeros((p, q)), np.eye(p)]])
    Ba = np.vstack([dm.B, np.eye(q), np.zeros((p, q))])
    Qy = np.diag(1 / ys ** 2)
    Q = la.block_diag(dm.Cp.T @ Qy @ dm.Cp, 1e-6 * np.diag(1 / rs ** 2), Qy / Ti ** 2)
    R = np.diag(1 / rs ** 2)
    P = la.solve_discrete_are(Aa, Ba, Q, R)
    K = np.linalg.solve(R + Ba.T @ P @ Ba, Ba.T @ P @ Aa)
    Kx, Ku, Kz = K[:, :n], K[:, n:n + q], K[:, n + q:]
    sig = _noise_std(model, noise_std)
    span = np.where(np.isfinite(limits.u_max - limits.u_min), limits.u_max - limits.u_min, 100.0)
    # with the identified noise model, the observer is the model's own predictor (gain K)
    Qw, Rv, S, identified = _plant_noise(model, dm, from_model=noise_std is None, sig=sig, span=span,
                                         disturbance=disturbance)
    M, Kp = _kalman(dm.A, dm.C, Qw, Rv, S)
    Xr, Ur = _steady_state_map(dm)
    if reference_time is None:
        reference_time = Ti
    a = float(np.exp(-dt / reference_time)) if reference_time > 0 else 0.0
    # controller state s = [x_hat(k|k-1); u_prev; z; r_f], w = [r; y]; r_f is the prefiltered
    # reference, so a reference step asks for moves the actuator can make
    IMC = np.eye(n) - M @ dm.C
    Ck = np.hstack([-Kx @ IMC, np.eye(q) - Ku, -Kz, Kx @ Xr + Ku @ Ur])
    Dk = np.hstack([np.zeros((q, p)), -Kx @ M])
    F = la.block_diag(dm.A - Kp @ dm.C, np.zeros((q, q)), np.eye(p), a * np.eye(p))
    F[n + q:n + q + p, n + q + p:] = dt * np.eye(p)
    G = np.vstack([np.hstack([np.zeros((n, p)), Kp]), np.zeros((q, 2 * p)),
                   np.hstack([np.zeros((p, p)), -dt * np.eye(p)]),
                   np.hstack([(1 - a) * np.eye(p), np.zeros((p, p))])])
    H = np.vstack([dm.B, np.eye(q), np.zeros((2 * p, q))])
    cl = np.linalg.eigvals(Aa - Ba @ K)
    return LinearController("lqi", dt, F, G, H, Ck, Dk, model.inputs, model.outputs, model.u0, model.y0,
                            {"y_scale": ys.tolist(), "move_scale": rs.tolist(), "integral_time_s": Ti,
                             "reference_time_s": float(reference_time),
                             "noise_std": sig.tolist(), "design_states": int(n + q + p),
                             "observer": "the model's innovations gain K" if identified else
                                         "Kalman filter for input disturbances and noise_std",
                             "state_feedback_spectral_radius": float(np.max(np.abs(cl)))})


# --------------------------------------------------------------------- MPC
class MpcController:
    """Offset-free linear MPC solved by OSQP (built by :func:`design_mpc`).

    At each sample: a Kalman filter on the delay-augmented model with a constant
    output disturbance per output updates the estimate; the steady-state target
    ``(x_s, u_s)`` makes the predicted physical outputs equal the references minus the
    disturbance; a QP over ``horizon`` samples penalizes output error (Bryson scales)
    and input moves, subject to the input range, the rate limits and soft output
    minimums (an L1 + L2 penalty on a slack keeps it feasible). The QP is sparse,
    set up once; each sample only updates vectors and warm-starts from the last
    solution.
    """

    design = "mpc"

    def __init__(self, model: StateSpaceModel, dm: _DesignModel, limits: Limits, ys: NDArray, rs: NDArray,
                 sig: NDArray, horizon: int, disturbance: float, noise_from_model: bool = True) -> None:
        import osqp
        import scipy.sparse as sp

        self.model, self.dm, self.limits, self.horizon = model, dm, limits, horizon
        self.dt = dm.dt
        self.inputs, self.outputs, self.u0, self.y0 = model.inputs, model.outputs, model.u0, model.y0
        n, q = dm.B.shape
        p = dm.C.shape[0]
        self.n, self.q, self.p = n, q, p
        # estimator on [x; d], y = C x + d
        self.Ae = la.block_diag(dm.A, np.eye(p))
        self.Be = np.vstack([dm.B, np.zeros((p, q))])
        self.Ce = np.hstack([dm.C, np.eye(p)])
        span = np.where(np.isfinite(limits.u_max - limits.u_min), limits.u_max - limits.u_min, 100.0)
        Qd = np.diag((0.05 * sig) ** 2 + (1e-3 * ys) ** 2)
        # the plant's noise (the identified model's where it has one), a random-walk output disturbance beside it
        Qw, Rv, S, identified = _plant_noise(model, dm, from_model=noise_from_model, sig=sig, span=span,
                                             disturbance=disturbance)
        self.M, Kp = _kalman(self.Ae, self.Ce, la.block_diag(Qw, Qd), Rv,
                             None if S is None else np.vstack([S, np.zeros((p, p))]))
        self.observer = "the model's innovations gain K" if identified else \
            "Kalman filter for input disturbances and noise_std"
        # the predictor's gain beyond A M (the noise model's cross-covariance), applied at commit
        self.predictor_extra = Kp - self.Ae @ self.M
        self._e = np.zeros(p)
        self.target = np.linalg.pinv(np.block([[np.eye(n) - dm.A, -dm.B], [dm.Cp, np.zeros((p, q))]]))
        N = horizon
        self.soft = np.isfinite(limits.y_min)
        ns = int(self.soft.sum())
        self.nx, self.nu = N * n, N * q
        nz = self.nx + self.nu + N * ns
        Qy = np.diag(1 / ys ** 2)
        Qx = dm.Cp.T @ Qy @ dm.Cp
        R = np.diag(1 / rs ** 2)
        # move penalty: sum (u_k - u_{k-1})' R (.), u_{-1} = u_prev given
        Dd = sp.eye(N) - sp.eye(N, k=-1)
        Pu = sp.kron(Dd.T @ Dd, R)
        rho_l2 = 1e3 * float(np.max(np.diag(Qy)))
        self.rho_l1 = 1e3 * float(np.max(1 / ys))
        # a small input-to-target weight keeps the QP strictly convex along flat directions
        Ru = 1e-6 * R
        Pz = sp.block_diag([sp.kron(sp.eye(N), Qx), Pu + sp.kron(sp.eye(N), Ru), rho_l2 * sp.eye(N * ns)]).tocsc()
        self._Qy, self._Ru, self._R = Qy, Ru, R
        # dynamics: x_{k+1} = A x_k + B u_k, k = 0..N-1, x_0 given
        Ax = sp.kron(sp.eye(N), -sp.eye(n)) + sp.kron(sp.eye(N, k=-1), sp.csc_matrix(dm.A))
        Bu = sp.kron(sp.eye(N), sp.csc_matrix(dm.B))
        Aeq = sp.hstack([Ax, Bu, sp.csc_matrix((N * n, N * ns))])
        Ain = sp.hstack([sp.csc_matrix((N * q, self.nx)), sp.eye(N * q), sp.csc_matrix((N * q, N * ns))])
        Arate = sp.hstack([sp.csc_matrix((N * q, self.nx)), sp.kron(Dd, sp.eye(q)), sp.csc_matrix((N * q, N * ns))])
        blocks = [Aeq, Ain, Arate]
        if ns:
            Cs = sp.csc_matrix(dm.Cp[self.soft])
            Ay = sp.hstack([sp.kron(sp.eye(N), Cs), sp.csc_matrix((N * ns, self.nu)), sp.eye(N * ns)])
            As = sp.hstack([sp.csc_matrix((N * ns, self.nx + self.nu)), sp.eye(N * ns)])
            blocks += [Ay, As]
        self.A_qp = sp.vstack(blocks).tocsc()
        self.P_qp = Pz
        self.solver = osqp.OSQP()
        lo, hi = self._bounds(np.zeros(n), np.zeros(q), np.zeros(p))
        self.solver.setup(P=self.P_qp, q=np.zeros(nz), A=self.A_qp, l=lo, u=hi, verbose=False,
                          warm_starting=True, eps_abs=1e-6, eps_rel=1e-6, max_iter=20000, polishing=False)
        self.solve_times: list[float] = []
        self.failures = 0
        self.reset()

    def _bounds(self, x0: NDArray, u_prev: NDArray, d: NDArray) -> tuple[NDArray, NDArray]:
        N, n, q = self.horizon, self.n, self.q
        lim = self.limits
        beq = np.zeros(N * n)
        beq[:n] = -self.dm.A @ x0
        big = 1e20
        umin = np.tile(np.maximum(lim.u_min, -big), N)
        umax = np.tile(np.minimum(lim.u_max, big), N)
        step = np.minimum(lim.rate_max * self.dt, big)
        rmin, rmax = np.tile(-step, N), np.tile(step, N)
        rmin[:q] += u_prev
        rmax[:q] += u_prev
        lo, hi = [beq, umin, rmin], [beq, umax, rmax]
        if self.soft.any():
            ymin = np.tile(lim.y_min[self.soft] - d[self.soft], N)
            lo += [ymin, np.zeros(ymin.size)]
            hi += [np.full(ymin.size, np.inf), np.full(ymin.size, np.inf)]
        return np.concatenate(lo), np.concatenate(hi)

    def reset(self) -> None:
        self.xe = np.zeros(self.n + self.p)
        self.u_prev = np.zeros(self.q)
        self._e = np.zeros(self.p)

    def command(self, r: NDArray, y: NDArray) -> NDArray:
        """Filter the measurement, solve the QP, return the first move (deviations)."""
        n, q, N = self.n, self.q, self.horizon
        self._e = y - self.Ce @ self.xe
        self.xe = self.xe + self.M @ self._e
        x, d = self.xe[:n], self.xe[n:]
        yref = r - d
        us = (self.target @ np.concatenate([np.zeros(n), yref]))[n:]
        # OSQP minimizes z'Pz/2 + lin'z: (Cp x - yref)' Qy (Cp x - yref)/2 gives -Cp' Qy yref
        lin = np.concatenate([np.tile(-self.dm.Cp.T @ self._Qy @ yref, N), np.tile(-self._Ru @ us, N)])
        lin[self.nx:self.nx + q] += -self._R @ self.u_prev  # move u_0 - u_prev
        if self.soft.any():
            lin = np.concatenate([lin, np.full(N * int(self.soft.sum()), self.rho_l1)])
        lo, hi = self._bounds(x, self.u_prev, d)
        self.solver.update(q=lin, l=lo, u=hi)
        t0 = time.perf_counter()
        res = self.solver.solve(raise_error=False)
        self.solve_times.append(time.perf_counter() - t0)
        if res.info.status_val not in (1, 2):  # solved / solved inaccurate
            self.failures += 1
            return self.u_prev.copy()  # hold the input rather than act on a wrong solution
        return np.asarray(res.x[self.nx:self.nx + q])

    def commit(self, u_applied: NDArray) -> None:
        self.xe = self.Ae @ self.xe + self.Be @ u_applied + self.predictor_extra @ self._e
        self.u_prev = np.asarray(u_applied, float).copy()


def design_mpc(model: StateSpaceModel, *, limits: Limits, y_scale: ArrayLike | None = None,
               horizon: int | None = None, noise_std: ArrayLike | None = None,
               move_weight: float = 1.0, disturbance: float = 3e-4) -> MpcController:
    """Offset-free MPC with input, rate and soft output constraints (OSQP).

    Parameters
    ----------
    model : StateSpaceModel
        The (reduced) discrete design model, dead times included.
    limits : Limits
        Input range and rate limits, output minimums (deviation units).
    y_scale, move_weight, noise_std, disturbance
        As in :func:`design_lqi`; the estimator also carries a slowly drifting output
        disturbance per output (offset-free tracking).
    horizon : int, optional
        Prediction horizon in samples (default: the slowest time constant, at least
        30 samples plus the longest dead time, at most 200).
    """
    dm = _design_model(model)
    ys = _output_scales(model, y_scale)
    rs = _rate_scales(model, limits) / np.sqrt(move_weight)
    if horizon is None:
        tau = model.modes().time_constants_s
        slow = float(np.max(tau)) / model.dt if tau.size else 30
        delay = float(np.max(model.input_delay, initial=0) + np.max(model.output_delay, initial=0))
        horizon = int(np.clip(slow + delay, 30, 200))
    mpc = MpcController(model, dm, limits, ys, rs, _noise_std(model, noise_std), int(horizon), disturbance,
                        noise_from_model=noise_std is None)
    mpc.details = {"horizon": int(horizon), "y_scale": ys.tolist(), "move_scale": rs.tolist(),
                   "solver": "OSQP (sparse, warm-started)"}
    return mpc
