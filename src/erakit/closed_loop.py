"""Closed-loop simulation of a controller against a plant model, with its metrics and margins.

The plant is any discrete model file (the full identified model, or the true benchmark
plant with its sensor dead times); the actuator applies the range and rate limits, the
sensors add noise, and the scenario moves the references. Metrics are computed on the
noise-free outputs. The linear loop (controller without limits, unconstrained MPC) gives
the closed-loop eigenvalues and the robustness margins:

* the input disk margin ``alpha = 1 / ||S_i - I/2||_inf`` (Seiler et al. 2020, balanced
  disk, unstructured: a lower bound on the loop-at-a-time margins), with the gain and
  phase variations it guarantees;
* the additive small-gain margin ``1 / ||K (I - G_n K)^-1||_inf`` on the design model
  ``G_n``: any plant with ``||G - G_n||_inf`` below it is stabilized. It is compared with
  the actual reduction and identification errors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from .control import Limits, LinearController, MpcController
from .exceptions import ModelError
from ._validation import jsonable
from .models import StateSpaceModel
from .reduction import error_system, hinf_norm

__all__ = ["ControlStudy", "DESIGNS", "LoopResult", "Scenario", "capacity_step", "control_study", "linearize_mpc",
           "loop_margins", "metric_table", "simulate_loop"]


@dataclass(frozen=True)
class Scenario:
    """A closed-loop test in the plant's absolute units.

    Attributes
    ----------
    name : str
    duration_s : float
    reference_steps : tuple of (time_s, output index, change)
        Each moves one output's reference by ``change`` from ``time_s`` on.
    u_min, u_max, rate_max : ndarray (q,)
        Absolute input range and largest change per second.
    y_min : ndarray (p,)
        Absolute output minimums (``-inf`` for none).
    noise_std : ndarray (p,)
        Measurement noise standard deviation.
    settle_band : ndarray (p,)
        Tolerance for "settled" and "within" metrics, per output.
    seed : int
    """

    name: str
    duration_s: float
    reference_steps: tuple[tuple[float, int, float], ...]
    u_min: NDArray[np.float64]
    u_max: NDArray[np.float64]
    rate_max: NDArray[np.float64]
    y_min: NDArray[np.float64]
    noise_std: NDArray[np.float64]
    settle_band: NDArray[np.float64]
    seed: int = 0

    def limits_for(self, model: StateSpaceModel) -> Limits:
        """The scenario's limits in the deviation units of ``model``."""
        return Limits.absolute(model, u_min=self.u_min, u_max=self.u_max, rate_max=self.rate_max, y_min=self.y_min)

    def y_scale(self) -> NDArray[np.float64]:
        """Output scales for the Bryson weights of :func:`~erakit.control.design_lqi` / ``design_mpc``.

        An output whose reference steps may be off by its step for a while (10 x its band),
        one that must hold its reference gets 0.3 x its band: the design trades the transient of
        the first for the steadiness of the second, which is what the scenario asks.
        """
        stepped = {i for _, i, _ in self.reference_steps}
        return np.array([(10.0 if i in stepped else 0.3) * b for i, b in enumerate(self.settle_band)])

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "duration_s": self.duration_s,
                "reference_steps": [list(s) for s in self.reference_steps], "u_min": self.u_min.tolist(),
                "u_max": self.u_max.tolist(), "rate_max": self.rate_max.tolist(),
                "y_min": [None if not np.isfinite(v) else v for v in self.y_min],
                "noise_std": self.noise_std.tolist(), "settle_band": self.settle_band.tolist(), "seed": self.seed}


def capacity_step(plant: StateSpaceModel, *, noise_level: float = 0.02, seed: int = 0,
                  step_amplitudes: Sequence[float] = (2.0, 5.0)) -> Scenario:
    """The cooling machine's ``capacity-step`` scenario (issue text, ``benchmark.md``).

    At rest at the plant's operating point; at t = 100 s the reference of the second
    output (cooling power) rises by 10 % of its operating value while the first
    (superheat) stays; inputs within 0-100 % and 1 %/s (valve) and 0.5 %/s (speed);
    superheat >= 3 K; noise ``noise_level`` x the largest steady change of each output
    in the benchmark step tests (steps of ``step_amplitudes``); 1200 s.
    """
    if plant.n_inputs != 2 or plant.n_outputs != 2:
        raise ModelError("capacity-step is the cooling machine's scenario: it needs 2 inputs (valve, speed) "
                         f"and 2 outputs (superheat, power); this model has {plant.n_inputs} and {plant.n_outputs}")
    if plant.y0[1] <= 0:
        raise ModelError("capacity-step raises the power reference by 10 % of its operating value, but the "
                         "model's operating point has no positive power (y0); use a model with its operating point")
    G = plant.dc_gain()
    noise = noise_level * np.max(np.abs(G * np.asarray(step_amplitudes, float)), axis=1)
    step = 0.10 * float(plant.y0[1])
    return Scenario(name="capacity-step", duration_s=1200.0, reference_steps=((100.0, 1, step),),
                    u_min=np.array([0.0, 0.0]), u_max=np.array([100.0, 100.0]), rate_max=np.array([1.0, 0.5]),
                    y_min=np.array([3.0, -np.inf]), noise_std=noise, settle_band=np.array([1.0, 0.02 * step]),
                    seed=seed)


@dataclass(frozen=True, eq=False)
class LoopResult:
    """A closed-loop run: signals (absolute units), metrics, stability and margins."""

    design: str
    t: NDArray[np.float64]
    reference: NDArray[np.float64]
    y: NDArray[np.float64]
    y_measured: NDArray[np.float64]
    u_command: NDArray[np.float64]
    u: NDArray[np.float64]
    metrics: dict[str, Any]
    stability: dict[str, Any] = field(default_factory=dict)
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"design": self.design, "metrics": self.metrics, "stability": self.stability}


def _plant_matrices(plant: StateSpaceModel, dt: float):
    if not plant.is_discrete:
        plant = plant.c2d(dt)
    if abs(plant.dt - dt) > 1e-12 * dt:
        raise ModelError(f"the plant's sample time {plant.dt} s differs from the controller's {dt} s; "
                         "give a continuous plant or one sampled at the controller's rate")
    return plant, plant.with_delays_as_states()


def simulate_loop(controller: LinearController | MpcController, plant: StateSpaceModel, scenario: Scenario,
                  *, design_model: StateSpaceModel | None = None, margins: bool = True) -> LoopResult:
    """Run ``controller`` against ``plant`` through ``scenario``.

    Parameters
    ----------
    controller : LinearController or MpcController
        Designed on a model with the same inputs and outputs (in deviation units of
        that model's operating point, which may differ from the plant's).
    plant : StateSpaceModel
        The plant to control (discrete at the controller's dt, or continuous).
    scenario : Scenario
    design_model : StateSpaceModel, optional
        The model the controller was designed on, for the small-gain margin.
    margins : bool
        Compute the stability and margins of the linear loop.
    """
    dt = controller.dt
    plant, aug = _plant_matrices(plant, dt)
    q, p = plant.n_inputs, plant.n_outputs
    if len(controller.inputs) != q or len(controller.outputs) != p:
        raise ModelError("the controller and the plant have different numbers of inputs or outputs")
    N = int(round(scenario.duration_s / dt)) + 1
    t = np.arange(N) * dt
    rng = np.random.default_rng(scenario.seed)
    ref = np.tile(plant.y0, (N, 1)).astype(float)
    for ts, i, change in scenario.reference_steps:
        ref[t >= ts, i] += change
    abs_limits = Limits(scenario.u_min, scenario.u_max, scenario.rate_max, scenario.y_min)
    cu0, cy0 = controller.u0, controller.y0
    x = np.zeros(aug.n_states)
    u_prev = plant.u0.astype(float).copy()
    Y, Ym, Uc, Ua = (np.zeros((N, p)), np.zeros((N, p)), np.zeros((N, q)), np.zeros((N, q)))
    controller.reset()
    for k in range(N):
        y = aug.C @ x + plant.y0
        ym = y + rng.normal(size=p) * scenario.noise_std
        uc = controller.command(ref[k] - cy0, ym - cy0) + cu0
        ua = abs_limits.clip(uc, u_prev, dt)
        controller.commit(ua - cu0)
        x = aug.A @ x + aug.B @ (ua - plant.u0)
        Y[k], Ym[k], Uc[k], Ua[k] = y, ym, uc, ua
        u_prev = ua
    metrics = _metrics(t, ref, Y, Uc, Ua, scenario, plant, dt)
    if isinstance(controller, MpcController) and controller.solve_times:
        st = np.array(controller.solve_times)
        metrics["qp_solve_ms_median"] = float(np.median(st) * 1e3)
        metrics["qp_solve_ms_max"] = float(np.max(st) * 1e3)
        metrics["qp_failures"] = int(controller.failures)
    stability: dict[str, Any] = {}
    if margins:
        lin = linearize_mpc(controller) if isinstance(controller, MpcController) else controller
        stability = loop_margins(lin, plant, design_model=design_model)
        if isinstance(controller, MpcController):
            stability["note"] = "the unconstrained MPC law (linear while no constraint is active)"
    return LoopResult(controller.design, t, ref, Y, Ym, Uc, Ua, metrics, stability, plant.inputs, plant.outputs)


def _metrics(t, ref, Y, Uc, Ua, sc: Scenario, plant: StateSpaceModel, dt: float) -> dict[str, Any]:
    err = Y - ref
    t_step = min((s[0] for s in sc.reference_steps), default=0.0)
    after = t >= t_step
    out: dict[str, Any] = {}
    stepped = {i for _, i, _ in sc.reference_steps}
    for i, name in enumerate(plant.outputs):
        m: dict[str, Any] = {"iae": float(np.sum(np.abs(err[:, i])) * dt),
                             "max_abs_error": float(np.max(np.abs(err[after, i]))),
                             "min": float(np.min(Y[:, i])), "max": float(np.max(Y[:, i]))}
        band = float(sc.settle_band[i])
        m["band"] = band
        if i in stepped:
            ts, _, change = next(s for s in sc.reference_steps if s[1] == i)
            sgn = np.sign(change)
            past = t >= ts
            over = np.max(sgn * err[past, i])
            m["overshoot_percent"] = float(max(over, 0.0) / abs(change) * 100)
            outside = np.nonzero(past & (np.abs(err[:, i]) > band))[0]
            if outside.size == 0:
                m["settling_time_s"] = 0.0
            elif outside[-1] == t.size - 1:
                m["settling_time_s"] = None  # never settled within the run
            else:
                m["settling_time_s"] = float(t[outside[-1] + 1] - ts)
        else:
            m["within_band"] = bool(np.max(np.abs(err[after, i])) <= band)
        if np.isfinite(sc.y_min[i]):
            m["y_min"] = float(sc.y_min[i])
            m["violations"] = int(np.sum(Y[:, i] < sc.y_min[i]))
        out[name] = m
    du = np.diff(Ua, axis=0)
    step = sc.rate_max * dt
    tol = 1e-5 * np.maximum(1, np.abs(sc.u_max))  # the QP solver meets constraints to ~1e-6
    clipped = (Uc < sc.u_min - tol) | (Uc > sc.u_max + tol)
    clipped[1:] |= np.abs(Uc[1:] - Ua[:-1]) > step + tol
    applied_bad = (Ua < sc.u_min - tol) | (Ua > sc.u_max + tol)
    applied_bad[1:] |= np.abs(du) > step + tol
    for j, name in enumerate(plant.inputs):
        out[name] = {"total_variation": float(np.sum(np.abs(du[:, j]))),
                     "min": float(Ua[:, j].min()), "max": float(Ua[:, j].max()),
                     "commands_clipped": int(np.sum(clipped[:, j])),
                     "limit_violations": int(np.sum(applied_bad[:, j]))}
    return out


def _feedback_loop(Ak, Bky, Ck, Dky, A, B, C):
    """Plant (A, B, C, D = 0) with u = K y + v; returns the state-space of v -> u and w -> u (y + w)."""
    nk = Ak.shape[0]
    Acl = np.block([[A + B @ Dky @ C, B @ Ck], [Bky @ C, Ak]])
    Bv = np.vstack([B, np.zeros((nk, B.shape[1]))])
    Bw = np.vstack([B @ Dky, Bky])
    Ccl = np.hstack([Dky @ C, Ck])
    return Acl, Bv, Bw, Ccl, Dky


def loop_margins(controller: LinearController, plant: StateSpaceModel, *,
                 design_model: StateSpaceModel | None = None) -> dict[str, Any]:
    """Closed-loop eigenvalues, input disk margin and additive small-gain margin of a linear loop."""
    plant, aug = _plant_matrices(plant, controller.dt)
    Ak, Bky, Ck, Dky = controller.feedback()
    Acl, Bv, Bw, Ccl, Dw = _feedback_loop(Ak, Bky, Ck, Dky, aug.A, aug.B, aug.C)
    rho = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    res: dict[str, Any] = {"spectral_radius": rho, "stable": rho < 1}
    if rho >= 1:
        return res
    q = aug.B.shape[1]
    Si = StateSpaceModel(Acl, Bv, Ccl, np.eye(q) - 0.5 * np.eye(q), dt=controller.dt)
    peak = hinf_norm(Si).value
    alpha = 1 / peak
    res["disk_margin"] = alpha
    if alpha < 2:
        res["disk_gain_margin"] = [(1 - alpha / 2) / (1 + alpha / 2), (1 + alpha / 2) / (1 - alpha / 2)]
    else:
        res["disk_gain_margin"] = [0.0, None]
    res["disk_phase_margin_deg"] = float(np.degrees(2 * np.arctan(alpha / 2)))
    if design_model is not None:
        dm, daug = _plant_matrices(design_model.replace(D=np.zeros_like(design_model.D)), controller.dt)
        A2, _, Bw2, C2, D2 = _feedback_loop(Ak, Bky, Ck, Dky, daug.A, daug.B, daug.C)
        rho_n = float(np.max(np.abs(np.linalg.eigvals(A2))))
        res["nominal_stable"] = rho_n < 1
        if rho_n < 1:
            KS = hinf_norm(StateSpaceModel(A2, Bw2, C2, D2, dt=controller.dt)).value
            res["additive_margin"] = 1 / KS
            err = hinf_norm(error_system(aug.replace(u0=None, y0=None),
                                         daug.replace(u0=None, y0=None, D=np.zeros_like(daug.D)))).value
            res["plant_minus_design_hinf"] = err
            res["robust_by_small_gain"] = bool(err < 1 / KS)
    return res


def linearize_mpc(mpc: MpcController) -> LinearController:
    """The unconstrained MPC law as a linear controller (exact while no constraint is active).

    The equality-constrained QP is solved in closed form (its KKT system) for the
    first move as a linear function of the estimate, the last input and the target.
    """
    n, q, p, N = mpc.n, mpc.q, mpc.p, mpc.horizon
    nx, nu = mpc.nx, mpc.nu
    P = mpc.P_qp[:nx + nu, :nx + nu]
    Aeq = mpc.A_qp[:N * n, :nx + nu]
    K = sp.bmat([[P, Aeq.T], [Aeq, None]]).tocsc()
    lu = spla.splu(K)
    Cp, Qy, Ru, R = mpc.dm.Cp, mpc._Qy, mpc._Ru, mpc._R
    Tu = mpc.target[n:, n:]  # u_s = Tu (r - d)

    def first_move(x0, up, yref):
        lin = np.concatenate([np.tile(-Cp.T @ Qy @ yref, N), np.tile(-Ru @ (Tu @ yref), N)])
        lin[nx:nx + q] += -R @ up
        beq = np.zeros(N * n)
        beq[:n] = -mpc.dm.A @ x0
        sol = lu.solve(np.concatenate([-lin, beq]))
        return sol[nx:nx + q]
    Kx = np.column_stack([first_move(e, np.zeros(q), np.zeros(p)) for e in np.eye(n)])
    Ku = np.column_stack([first_move(np.zeros(n), e, np.zeros(p)) for e in np.eye(q)])
    Kr = np.column_stack([first_move(np.zeros(n), np.zeros(q), e) for e in np.eye(p)])
    ne = n + p
    Sx = np.hstack([np.eye(n), np.zeros((n, p))])
    Sd = np.hstack([np.zeros((p, n)), np.eye(p)])
    W = Kx @ Sx - Kr @ Sd
    IMC = np.eye(ne) - mpc.M @ mpc.Ce
    Ck = np.hstack([W @ IMC, Ku])
    Dk = np.hstack([Kr, W @ mpc.M])
    # the estimator's predictor: x(k+1|k) = Ae x(k|k) + Be u + Kx e (Kx from a noise model's cross-covariance)
    Kp = mpc.Ae @ mpc.M + mpc.predictor_extra
    F = np.block([[mpc.Ae - Kp @ mpc.Ce, np.zeros((ne, q))], [np.zeros((q, ne + q))]])
    G = np.vstack([np.hstack([np.zeros((ne, p)), Kp]), np.zeros((q, 2 * p))])
    H = np.vstack([mpc.Be, np.eye(q)])
    return LinearController("mpc-unconstrained", mpc.dt, F, G, H, Ck, Dk, mpc.inputs, mpc.outputs, mpc.u0, mpc.y0,
                            dict(mpc.details))


#: Designs :func:`control_study` knows.
DESIGNS = ("pi", "lqi", "mpc")


@dataclass(frozen=True, eq=False)
class ControlStudy:
    """A design on a (reduced) model, run against a plant, with the PI baseline beside it.

    Attributes
    ----------
    design : str
    model : StateSpaceModel
        The model given (typically the full identified model).
    reduction : Reduction or None
        If the design model is a reduction of ``model``.
    design_model : StateSpaceModel
    interaction : Interaction
        Of the design model.
    controller : LinearController or MpcController
    result : LoopResult
        The design on the plant.
    baseline : LoopResult or None
        The decentralized PI baseline on the same plant and scenario (None when the
        design is itself ``"pi"``).
    scenario : Scenario
    plant : StateSpaceModel
    """

    design: str
    model: StateSpaceModel
    reduction: Any
    design_model: StateSpaceModel
    interaction: Any
    controller: Any
    result: LoopResult
    baseline: LoopResult | None
    scenario: Scenario
    plant: StateSpaceModel

    def runs(self) -> list[LoopResult]:
        """The design's run, then the baseline's if there is one."""
        return [self.result] + ([self.baseline] if self.baseline is not None else [])

    def table(self) -> list[list[str]]:
        """Rows ``metric, design[, baseline]`` of the headline metrics (as shown by the CLI and report)."""
        return metric_table(self.runs(), self.scenario)

    def _head(self) -> str:
        """What was designed on what, and closed on what."""
        return (f"{self.design} designed on a {self.design_model.n_states}-state model"
                + (f" ({self.reduction.method} reduction of {self.model.n_states}: ||G - Gr||_inf = "
                   f"{self.reduction.hinf_error.value:.3g}, bound {self.reduction.error_bound:.3g})"
                   if self.reduction is not None else "")
                + f", closed on a {self.plant.n_states}-state plant, scenario {self.scenario.name}")

    def summary(self) -> str:
        head = self._head()
        rows = self.table()
        w = max(len(r[0]) for r in rows)
        lines = [head, "  " + "metric".ljust(w) + "".join(f"{r.design:>14s}" for r in self.runs())]
        lines += ["  " + r[0].ljust(w) + "".join(f"{v:>14s}" for v in r[1:]) for r in rows]
        return "\n".join(lines)

    def _repr_html_(self) -> str:
        """The notebook summary: the design, its model and the closed-loop metrics against the baseline."""
        from ._html import block, lines, table

        metrics = table(["metric", *(r.design for r in self.runs())], self.table())
        return block(f"Control study: {self.design}", [lines([self._head()]), metrics])

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready result file (``erakit-control-result/1``)."""
        out: dict[str, Any] = {
            "format": "erakit-control-result/1", "design": self.design,
            "design_model": {"order": self.design_model.n_states, "dt": self.design_model.dt,
                             "full_order": self.model.n_states,
                             "reduction": self.reduction.to_dict() if self.reduction is not None else None},
            "interaction": self.interaction.to_dict(), "scenario": self.scenario.to_dict(),
            "metrics": self.result.metrics, "stability": self.result.stability,
        }
        if self.baseline is not None:
            out["baseline_pi"] = {"metrics": self.baseline.metrics, "stability": self.baseline.stability}
        if isinstance(self.controller, LinearController):
            out["controller"] = self.controller.to_dict()
        else:
            out["controller"] = {"design": "mpc", "details": self.controller.details,
                                 "note": "MPC is not a linear map; the unconstrained law's margins are in stability"}
        return jsonable(out)  # JSON has no inf: limits that are absent are written as null


def _fmt(v: Any, spec: str = ".4g") -> str:
    if v is None:
        return "never"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    return format(v, spec)


def metric_table(runs: Sequence[LoopResult], scenario: Scenario) -> list[list[str]]:
    """Headline metrics of several runs of one scenario, one row per metric."""
    first = runs[0]
    stepped = {i for _, i, _ in scenario.reference_steps}
    rows: list[list[str]] = []
    for i, name in enumerate(first.outputs):
        rows.append([f"{name} IAE", *(_fmt(r.metrics[name]["iae"]) for r in runs)])
        if i in stepped:
            rows.append([f"{name} settling time (+-{scenario.settle_band[i]:.3g}) [s]",
                         *(_fmt(r.metrics[name]["settling_time_s"]) for r in runs)])
            rows.append([f"{name} overshoot [%]", *(_fmt(r.metrics[name]["overshoot_percent"], ".3g") for r in runs)])
        else:
            rows.append([f"{name} worst |error|", *(_fmt(r.metrics[name]["max_abs_error"]) for r in runs)])
        if np.isfinite(scenario.y_min[i]):
            rows.append([f"{name} minimum (limit {scenario.y_min[i]:g})",
                         *(_fmt(r.metrics[name]["min"]) for r in runs)])
            rows.append([f"{name} samples below limit", *(str(r.metrics[name]["violations"]) for r in runs)])
    for name in first.inputs:
        rows.append([f"{name} total variation", *(_fmt(r.metrics[name]["total_variation"]) for r in runs)])
        rows.append([f"{name} commands clipped / applied violations",
                     *(f"{r.metrics[name]['commands_clipped']} / {r.metrics[name]['limit_violations']}" for r in runs)])
    rows.append(["closed loop stable (linear)", *(_fmt(r.stability.get("stable")) for r in runs)])
    rows.append(["spectral radius", *(_fmt(r.stability.get("spectral_radius"), ".6f") for r in runs)])
    rows.append(["input disk margin alpha", *(_fmt(r.stability.get("disk_margin"), ".3f") for r in runs)])
    rows.append(["disk phase margin [deg]", *(_fmt(r.stability.get("disk_phase_margin_deg"), ".3g") for r in runs)])
    rows.append(["additive margin 1/||KS||", *(_fmt(r.stability.get("additive_margin"), ".3g") for r in runs)])
    rows.append(["||plant - design model||_inf", *(_fmt(r.stability.get("plant_minus_design_hinf"), ".3g")
                                                   for r in runs)])
    rows.append(["robust by small gain", *(_fmt(r.stability.get("robust_by_small_gain")) for r in runs)])
    if any("qp_solve_ms_median" in r.metrics for r in runs):
        rows.append(["QP solve median / worst [ms]",
                     *(f"{r.metrics['qp_solve_ms_median']:.2f} / {r.metrics['qp_solve_ms_max']:.2f}"
                       if "qp_solve_ms_median" in r.metrics else "-" for r in runs)])
    return rows


def control_study(model: StateSpaceModel, *, design: str = "mpc", reduce_to: int | None = None,
                  reduction_method: str = "dc-matched", plant: StateSpaceModel | None = None,
                  scenario: Scenario | None = None, baseline: bool = True) -> ControlStudy:
    """Reduce, design, and verify in closed loop: the control chain in one call.

    Parameters
    ----------
    model : StateSpaceModel
        The identified (discrete) model.
    design : {"pi", "lqi", "mpc"}
    reduce_to : int, optional
        Design on a reduction of ``model`` to this order (``reduction_method``);
        default: on ``model`` itself.
    plant : StateSpaceModel, optional
        What the loop is closed around (default ``model``: a check against the full
        identified model). Give the true plant when you have it.
    scenario : Scenario, optional
        Default :func:`capacity_step` of the plant.
    baseline : bool
        Also run the decentralized PI baseline (not when ``design`` is ``"pi"``).

    Examples
    --------
    >>> from erakit.benchmark import cooling_plant
    >>> from erakit.closed_loop import control_study
    >>> st = control_study(cooling_plant(dt=1.0), design="lqi", reduce_to=4, baseline=False)
    >>> st.result.stability["stable"], st.design_model.n_states
    (True, 4)
    """
    from .control import design_lqi, design_mpc, design_pi, interaction
    from .reduction import reduce as _reduce
    from ._validation import check_choice

    design = check_choice(design, "design", DESIGNS)
    if not model.is_discrete:
        raise ModelError("control_study needs a discrete model (the identified one); use c2d(dt) first")
    plant = model if plant is None else plant
    if tuple(plant.inputs) != tuple(model.inputs) or tuple(plant.outputs) != tuple(model.outputs):
        raise ModelError(f"the plant's signals {list(plant.inputs)} -> {list(plant.outputs)} differ from the "
                         f"model's {list(model.inputs)} -> {list(model.outputs)}")
    scenario = capacity_step(plant) if scenario is None else scenario
    red = None
    dmodel = model
    if reduce_to is not None and reduce_to != model.n_states:
        red = _reduce(model, reduce_to, method=reduction_method)
        dmodel = red.model
    ia = interaction(dmodel)
    limits = scenario.limits_for(dmodel)
    ys = scenario.y_scale()
    if design == "pi":
        ctrl = design_pi(dmodel, pairing=ia.pairing)
    elif design == "lqi":
        ctrl = design_lqi(dmodel, limits=limits, y_scale=ys)
    else:
        ctrl = design_mpc(dmodel, limits=limits, y_scale=ys)
    res = simulate_loop(ctrl, plant, scenario, design_model=dmodel)
    base = None
    if baseline and design != "pi":
        base = simulate_loop(design_pi(dmodel, pairing=ia.pairing), plant, scenario, design_model=dmodel)
    return ControlStudy(design, model, red, dmodel, ia, ctrl, res, base, scenario, plant)
