"""Maximum-likelihood refinement of an ERA model against the measured records.

ERA is fast and needs no initial guess, but on noisy data it is not the
statistical optimum. A :class:`FitProblem` binds the records, the fitted domain,
the free feedthrough entries and the weights; its :meth:`~FitProblem.fit` starts from
a model (ERA's, or a grown or rebuilt one) and minimises the weighted simulation error
over all experiments together (an output-error fit, the maximum-likelihood estimate for
white Gaussian noise on the measured signal), with the operating point of every
experiment estimated alongside. :func:`refine` is the one-call form.

Parameterization (:mod:`erakit._modal`): the real modal form, stable by construction. A
mode may connect only some channels: entries that are exactly zero in the starting model
stay zero and are not parameters. That is how a transfer-function matrix, every channel
with poles of its own (:func:`erakit.reduction.channel_model`), is refined by the same machinery as ERA's
shared modes. The output vectors, D and the offsets enter linearly and are solved exactly
at every step (variable projection); a compact Levenberg-Marquardt moves the poles and
input vectors. Residuals and the Jacobian come from each mode's scalar responses to each
input (:mod:`erakit._simulator`), so one evaluation costs O(N) per mode and input.

The fitted domain comes from the data (:func:`~erakit.markov.fit_domain`): the raw records
where the noise entered the measured outputs, their differences where it sits on the
Markov parameters (the founding paper's setting). Either way the fitted errors are white,
which is what makes least squares maximum likelihood.

Uncertainty: asymptotic (Gauss-Newton) covariance ``s^2 (J^T W J)^+`` with the
per-output residual variances, propagated to derived quantities by the delta
method; 95 % intervals are +-1.96 standard deviations.

Model selection (which order, which dead times, which structure) is not done here: the
searches of :mod:`erakit.search` compare the fits this module makes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from ._modal import R_MAX, R_MIN, Layout, dc_gain, fixed_entries, layout_from, markov, to_model
from ._numerics import diff_noise_std, inverse_normal, levenberg_marquardt, measurement_std, resolution
from ._predictor import Predictor
from ._simulator import (SETTLE_TOL, Simulator, alike, ar_covariance, ar_start, parameter_covariance, pooled_weights,
                         project, record_rms, rest_states, row_weights, settled_tails, solve, start_states, weigh)
from ._validation import check_choice, check_positive
from .data import Experiment, Records, TestInfo
from .exceptions import ParameterError, RealizationError
from .markov import markov_noise_std, noise_domain, remove_dead_times
from .models import StateSpaceModel

__all__ = ["FitProblem", "Growth", "Refinement", "bic_per_output", "extend", "extend_channels", "noise_autoregression",
           "noise_colour", "record_residuals", "refine", "unit_root_t"]

Domain = Literal["raw", "differenced"]

Z95 = 1.959963984540054
#: The longest autoregression :func:`noise_autoregression` tries for an output's noise.
AR_MAX_ORDER = 8
#: The BIC an output's autoregression must gain over white noise to be its noise model: strong
#: evidence (a factor of e^5 in the likelihood), so white noise is not read as coloured by chance.
AR_MIN_GAIN = 10.0
#: A fit whose cost changes by less than this many units of the normalised cost (N residuals,
#: each about 1) between accepted steps has converged: statistically, that is nothing.
FTOL_UNITS = 0.1
#: The same for fits that only compete (searches): a ranking needs less.
FTOL_UNITS_SCREENING = 0.5
#: The solver also stops on a step shorter than this fraction of the parameters' norm.
XTOL = 1e-5
#: Evaluations of the first pass (weights from the records' noise), which only finds the basin.
FIRST_PASS_BUDGET = 10
#: Records whose noise levels (per output) differ by less than this factor share one weight: a
#: variance per record costs efficiency where the levels are one; beyond it, each record is weighed
#: by its own level (maximum likelihood with a variance per record and output).
HOMOGENEOUS = 2.0
#: Damping ratios of the candidate pairs of :meth:`FitProblem.extend_pair`: lightly damped
#: structural modes to heavily damped process ones.
PAIR_DAMPINGS = (0.005, 0.02, 0.05, 0.15, 0.4, 0.8)
#: Candidate pairs whose responses are held at once (each holds 2 x inputs x samples).
PAIR_CHUNK = 3

#: A feedthrough D entry is estimated where the first Markov parameter exceeds this many noise levels.
FEEDTHROUGH_SIGMAS = 3.0
#: With a drift estimated, a real mode slower than this many record lengths is the drift's twin:
#: together they cancel within the record and the model is wild outside it.
DRIFT_SLOWEST = 1.0
#: The fits' bound on slowness, in units of the problem's ``slowest_mode``: a fit may pass through
#: slower modes on its way to the optimum (and keeps its gain finite there); a candidate that ends
#: beyond ``slowest_mode`` is refused by the searches.
SLOWEST_BOUND = 10.0
#: A real mode slower than the records resolve still shows where it integrates the inputs (a level, a
#: position): the slow modes' forced response, less what each record's offset and the modes' own free
#: responses can take (over a record, a constant and a ramp), moves an output by at least this many times
#: the fit's residual rms. Modes that fit a drift or an offset do not.
SLOW_SWING = 10.0
#: How much slower than its start's slowest mode a fit's may get on a step record's settled-tail window
#: before it is redone on a longer one.
SETTLE_MARGIN = 2.0


@dataclass(frozen=True, eq=False)
class Refinement:
    """The refined model and its uncertainty.

    Attributes
    ----------
    model : StateSpaceModel
        The refined model in real modal form (slowest mode first).
    initial_cost, cost : float
        Weighted sum of squared errors before and after.
    domain : str
        ``"raw"`` (measured outputs fitted) or ``"differenced"``.
    noise_std : ndarray, shape (p,)
        Residual standard deviation per output, in the fitted domain (the weights
        given, for a fit with fixed weights).
    covariance : ndarray
        Asymptotic covariance of the parameter vector (NaN where not computed).
    y0 : ndarray, shape (n_experiments, p)
        Estimated operating-point outputs of each experiment.
    n_iterations : int
    n_residuals : int
        Number of fitted residuals (samples x outputs).
    residual_rms : ndarray, shape (p,)
        Root-mean-square residual per output at the optimum (what likelihoods compare).
    converged : bool
        The solver stopped on its tolerances, not on its evaluation budget.
    record_noise_std : ndarray, shape (n_experiments, p)
        The weights of the likelihood: the residual std of each record and output (one per
        output, repeated, where the records' noise levels are alike).
    record_rms : ndarray, shape (n_experiments, p)
        Root-mean-square residual of each record and output at the optimum.
    parameters : ndarray
        The parameter vector at the optimum: per mode (slowest first) its pole parameter
        ``r`` (``z = exp(-exp(r))``; a pair also its angle), output and input vectors, then
        the free D entries and the offsets (see :mod:`erakit._modal`); for a prediction-error
        fit, ``K`` after the D entries (see :mod:`erakit._predictor`).
    noise_gain : ndarray, shape (n, p), or None
        A prediction-error fit's innovations gain ``K`` (None for an output-error fit, whose
        residuals are simulation errors).
    innovations_covariance : ndarray, shape (p, p), or None
        The covariance of a prediction-error fit's one-step prediction errors.
    whitening : tuple of ndarray, or None
        The output-error fit's noise model, where its noise is coloured: per output the
        whitening filter ``[1, -a_1, .., -a_k]`` of an autoregression (:attr:`FitProblem.whitening`);
        the residuals, ``noise_std`` and the covariance are then the whitened ones (the innovations).
    """

    model: StateSpaceModel
    initial_cost: float
    cost: float
    domain: str
    noise_std: NDArray[np.float64]
    covariance: NDArray[np.float64]
    y0: NDArray[np.float64]
    n_iterations: int
    n_residuals: int
    residual_rms: NDArray[np.float64]
    converged: bool
    record_noise_std: NDArray[np.float64]
    record_rms: NDArray[np.float64]
    parameters: NDArray[np.float64]
    _layout: Layout = field(repr=False)
    _record_rows: tuple[int, ...] = field(repr=False)
    _null: NDArray[np.float64] = field(repr=False)       # directions the data do not determine
    _cov_sqrt: NDArray[np.float64] = field(repr=False)   # covariance = _cov_sqrt @ _cov_sqrt.T
    noise_gain: NDArray[np.float64] | None = None
    innovations_covariance: NDArray[np.float64] | None = None
    whitening: tuple[NDArray[np.float64], ...] | None = None

    @property
    def criterion(self) -> str:
        """``"output-error"`` (simulation errors fitted) or ``"prediction-error"`` (the innovations form's
        one-step prediction errors: a noise model fitted with the plant)."""
        return "output-error" if self.noise_gain is None else "prediction-error"

    # ------------------------------------------------------------ model selection
    def parameters_per_output(self) -> NDArray[np.int64]:
        """Identifiable parameters that shape each output (a mode shared by several outputs is
        counted once, at the first of them, so the sum is the total); a prediction-error fit also
        counts the n entries of its gain's column for each output, and a whitened fit the coefficients
        of each output's autoregression."""
        k = self._layout.free_per_output()
        if self.whitening is not None:
            k = k + np.array([len(c) - 1 for c in self.whitening])
        return k if self.noise_gain is None else k + self.noise_gain.shape[0]

    @property
    def weights(self) -> NDArray[np.float64]:
        """The likelihood's weights as a fit takes them: (p,) where the records share them, else (n_experiments, p)."""
        w = self.record_noise_std
        return w[0] if np.all(w == w[0]) else w

    @property
    def own_cost(self) -> float:
        """The weighted sum of squares of this fit's residuals at its own :attr:`weights`: its number of
        residuals where those are its residual rms, more where a fit's weights were fixed (another fit's)."""
        rows = np.asarray(self._record_rows, dtype=float)[:, None]
        return float(np.sum(rows * (self.record_rms / self.record_noise_std) ** 2))

    def bic_per_output(self) -> NDArray[np.float64]:
        """Each output's share of the Bayesian information criterion (see :func:`bic_per_output`);
        with a variance per record, ``sum_e N_e log(SSE_e / N_e) + k log(N_total)``."""
        k = self.parameters_per_output()
        # a whitened fit's exact likelihood also has each record's first rows' covariance (see Simulator)
        start = 0.0 if self.whitening is None else \
            np.array([ar_start(c)[1] for c in self.whitening]) * len(self._record_rows)
        if self.weights.ndim == 1:
            return bic_per_output(self.residual_rms, k, self.n_residuals) + start
        n_e = np.asarray(self._record_rows, dtype=float)[:, None]
        return np.sum(n_e * np.log(np.maximum(self.record_rms ** 2, 1e-300)), axis=0) + k * np.log(self.n_residuals) \
            + start

    def bic(self) -> float:
        """BIC = sum over outputs of N log(SSE / N), plus k log(N_total) for k identifiable parameters."""
        return float(np.sum(self.bic_per_output()))

    @property
    def initial_states(self) -> bool:
        """The records' initial states were estimated with the model (see :attr:`states_estimated`)."""
        return self._layout.initial_states

    @property
    def states_estimated(self) -> tuple[bool, ...]:
        """Per record, whether its initial state was estimated (not held at rest)."""
        held = self._layout.x0_held or (False,) * self._layout.n_exp
        return tuple(self._layout.initial_states and not h for h in held)

    @property
    def free_feedthrough(self) -> NDArray[np.bool_]:
        """Which D entries (p, q) were parameters of the fit."""
        return self._layout.d_mask

    def channel_time_constants(self) -> list[tuple[int, int, float]]:
        """``(output, input, time constant in s)`` of every real mode that belongs to one channel alone."""
        lay, dt = self._layout, self.model.dt
        out = []
        for kind, o, outs, ins in zip(lay.kinds, lay.offsets, lay.outs, lay.ins):
            if kind == "real" and outs.sum() == 1 and ins.sum() == 1:
                out.append((int(np.argmax(outs)), int(np.argmax(ins)),
                            dt / math.exp(float(lay.clamp(self.parameters[o])))))
        return out

    # ------------------------------------------------------------ uncertainty
    def _jac_of(self, fun: Callable[[NDArray[np.float64]], Any], eps: float = 1e-6) -> NDArray[np.float64]:
        th = self.parameters
        f0 = np.asarray(fun(th), dtype=float).ravel()
        J = np.empty((f0.size, th.size))
        for k in range(th.size):
            step = eps * max(1.0, abs(th[k]))
            t2 = th.copy()
            t2[k] += step
            J[:, k] = (np.asarray(fun(t2), dtype=float).ravel() - f0) / step
        return J

    def _interval(self, fun: Callable[[NDArray[np.float64]], Any]) -> tuple[NDArray[np.float64],
                                                                            NDArray[np.float64]]:
        f0 = np.asarray(fun(self.parameters), dtype=float)
        J = self._jac_of(fun)
        half = Z95 * np.linalg.norm(J @ self._cov_sqrt, axis=1)
        if self._null.shape[1] and J.size:
            # a quantity that moves along a direction the data do not determine has no finite interval
            along = np.linalg.norm(J @ self._null, axis=1)
            half[along > 1e-8 * np.maximum(np.linalg.norm(J, axis=1), 1e-300)] = np.inf
        return f0, half.reshape(f0.shape)

    def dc_gain_interval(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """DC gain (p, q) and the half-width of its 95 % interval."""
        lay = self._layout
        return self._interval(lambda th: dc_gain(th, lay))

    def time_constant_interval(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Time constants (s) of the real modes, slowest first, and 95 % half-widths."""
        lay, dt = self._layout, self.model.dt
        idx = [i for i, k in enumerate(lay.kinds) if k == "real"]
        # the same clamp as the model's own map (th > 6 is a pole at the origin, for all purposes)
        tau, half = self._interval(lambda th: np.array([dt / math.exp(lay.clamp(th[lay.offsets[i]]))
                                                        for i in idx]))
        return tau, np.where(self._clamped(idx), np.inf, half)

    def _clamped(self, idx: list[int]) -> NDArray[np.bool_]:
        """Modes whose pole parameter sits at the clamp (a pole at the origin or at z = 1): the
        map is flat there, so the delta method would give a zero-width interval; it is unknown."""
        r = np.array([self.parameters[self._layout.offsets[i]] for i in idx], dtype=float)
        return (r >= R_MAX) | (r <= self._layout.r_min)

    def frequency_interval(self) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                           NDArray[np.float64], NDArray[np.float64]]:
        """Frequencies (Hz) and damping ratios of the pairs, with 95 % half-widths."""
        lay, dt = self._layout, self.model.dt
        idx = [i for i, k in enumerate(lay.kinds) if k == "pair"]

        def fz(th):
            out = []
            for i in idx:
                o = lay.offsets[i]
                s = complex(-math.exp(lay.clamp(th[o])), th[o + 1]) / dt
                out.append((abs(s) / (2 * math.pi), -s.real / abs(s)))
            return np.array(out).reshape(-1, 2)
        val, half = self._interval(fz)
        half = np.where(self._clamped(idx)[:, None], np.inf, half)
        return val[:, 0], half[:, 0], val[:, 1], half[:, 1]

    def mode_channels(self, kind: str | None = None) -> list[str | None]:
        """Per mode (slowest first; only ``"real"`` or ``"pair"`` modes if ``kind`` is given), the
        channel it belongs to as ``"input -> output"``, or None for a mode shared by every channel."""
        lay, m = self._layout, self.model
        out = []
        for k, o, i in zip(lay.kinds, lay.outs, lay.ins):
            if kind is not None and k != kind:
                continue
            if o.all() and i.all():
                out.append(None)
            else:
                out.append(", ".join(m.inputs[j] for j in np.flatnonzero(i)) + " -> "
                           + ", ".join(m.outputs[a] for a in np.flatnonzero(o)))
        return out

    def uncertainty(self) -> dict[str, Any]:
        """The 95 % intervals as a JSON-ready mapping (stored in the model file)."""
        g, gh = self.dc_gain_interval()
        tau, th = self.time_constant_interval()
        f, fh, z, zh = self.frequency_interval()
        return {
            "method": f"asymptotic: Gauss-Newton covariance of the {self.criterion} fit, delta method; "
                      "95 % = +-1.96 standard deviations",
            "fitted_records": self.domain,
            "dc_gain": g.tolist(), "dc_gain_ci95": gh.tolist(),
            "time_constants_s": tau.tolist(), "time_constants_ci95_s": th.tolist(),
            "time_constant_channels": self.mode_channels("real"),
            "frequencies_hz": f.tolist(), "frequencies_ci95_hz": fh.tolist(),
            "frequency_channels": self.mode_channels("pair"),
            "damping_ratios": z.tolist(), "damping_ratios_ci95": zh.tolist(),
            "residual_std": self.noise_std.tolist(),
        }

    def step_response_interval(self, n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Unit-step responses (n, p, q) (delays excluded) and 95 % half-widths."""
        lay = self._layout
        return self._interval(lambda th: np.cumsum(markov(th, lay, n), axis=0))


def bic_per_output(residual_rms: NDArray[np.float64], n_parameters: NDArray[np.int64],
                   n_residuals: int) -> NDArray[np.float64]:
    """Each output's share of BIC: ``N_a log(SSE_a / N_a) + k_a log(N_total)``.

    ``N_a`` is the output's share of the ``n_residuals`` and ``k_a`` its identifiable
    parameters (for shared modes ``n (p + q)`` + free D entries + p per experiment in all).
    """
    rms = np.asarray(residual_rms, dtype=float)
    per_out = n_residuals / rms.size
    return per_out * np.log(np.maximum(rms ** 2, 1e-300)) + np.asarray(n_parameters) * np.log(n_residuals)


@dataclass(frozen=True, eq=False)
class Growth:
    """A grown starting model and how well it fits before any refinement.

    Attributes
    ----------
    model : StateSpaceModel
    residual_rms : ndarray, shape (p,)
        Root-mean-square residual per output with the new pole and every linear
        parameter solved, the other poles unchanged: an upper bound of what
        refining it reaches.
    n_parameters : ndarray of int, shape (p,)
        Identifiable parameters per output of the grown model.
    bic : ndarray, shape (p,)
        Each output's BIC share with the new pole placed (an upper bound of the refined one).
    """

    model: StateSpaceModel
    residual_rms: NDArray[np.float64]
    n_parameters: NDArray[np.int64]
    bic: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class FitProblem:
    """The records a model is fitted to, and how: one maximum-likelihood problem, many starts.

    Parameters
    ----------
    records : Records
        The experiments and their recognised tests (the operating points are starting
        values; each experiment's ``y0`` is estimated).
    domain : {"raw", "differenced"}
        Fit the measured outputs or their first differences.
    markov : ndarray, shape (L, p, q), optional
        The records' Markov parameters, dead times not removed. A D entry is free where
        the first Markov parameter at the model's own dead time stands above
        ``FEEDTHROUGH_SIGMAS`` noise levels; without ``markov``, where the model's D is nonzero.
    weights : ndarray, shape (p,) or (n_experiments, p), optional
        Fixed residual weights (noise std per output, or per record and output): costs of
        different fits then compare directly. By default a first pass, weighted by each
        output's noise as its sample-to-sample changes show it (per record where the records'
        levels differ by more than ``HOMOGENEOUS``), estimates them from its residuals.
    feedthrough : ndarray of bool, shape (p, q), optional
        Fixed free D entries, whatever the model's dead times: fits that compare dead times
        by cost must have the same parameters.
    initial_states : bool
        Estimate the records' initial states (raw records only): for records that start anywhere,
        not at rest. Those of the records that start at rest (:attr:`~erakit.data.TestInfo.at_rest`,
        a step or pulse test's rest without a drift) stay at rest beside one that does not (a step
        test beside an operating record: freed, they trade with the slow modes); every record's is
        estimated where all start at rest (the rest itself is in doubt: a plant still settling).
    trend : bool
        Estimate a linear drift of every record's outputs beside its offset (a plant that drifts
        while it is tested: the drift is not the model's).
    whitening : sequence of ndarray, optional
        Coloured noise: per output the coefficients ``[1, -a_1, .., -a_k]`` of the autoregression
        ``A_a(q) v_a = e_a`` its noise follows (:func:`noise_autoregression`). Data and model are
        filtered by ``A_a(q)`` within each record, so the weighted least squares is the likelihood of
        the output-error plant with that noise model (a Box-Jenkins model with an all-pole noise part):
        under slow disturbances a white-noise fit weighs the drift-like noise as if it were dynamics,
        and its BIC counts each correlated sample as new evidence.
    slowest_mode : float, optional
        General records: the slowest real mode, in lengths of the longest record, that
        :meth:`unresolved` lets a search keep; the pole parameterization itself stops every fit at
        ``SLOWEST_BOUND`` times that (room to pass through on the way, and a finite gain). A record
        cannot tell a much slower mode from an offset or a drift: fitted freely, such modes cancel
        each other and the drift, and the model is wild outside the record. None: no bound (step and
        impulse tests, whose rest and held levels show every gain).

    Examples
    --------
    >>> from erakit import identify
    >>> from erakit.benchmark import simulate_step_tests
    >>> from erakit.data import Records
    >>> from erakit.refine import FitProblem
    >>> tests = simulate_step_tests(noise="measurement", level=0.02)
    >>> era_model = identify(tests, refine=False).model
    >>> problem = FitProblem(Records.analyze(tests), "raw")
    >>> bool(problem.fit(era_model).cost < problem.fit(era_model, budget=1).cost)
    True
    """

    records: Records
    domain: Domain
    markov: NDArray[np.float64] | None = None
    weights: NDArray[np.float64] | None = None
    feedthrough: NDArray[np.bool_] | None = None
    initial_states: bool = False
    trend: bool = False
    slowest_mode: float | None = None
    whitening: tuple[NDArray[np.float64], ...] | None = None
    # what depends on the records and the Markov parameters alone, shared by the problem's variants
    # (``weighted``, ``with_feedthrough``: ``replace`` passes the same dict): the free D entries per dead times
    _memo: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        check_choice(self.domain, "domain", ("raw", "differenced"))
        if self.initial_states and self.domain != "raw":
            raise ParameterError("initial states are estimated on the raw records; use domain='raw'")
        if self.whitening is not None and (self.domain != "raw" or len(self.whitening) != self.records.tests[0].y0.size):
            raise ParameterError("a whitening filter per output is applied to the raw records; use domain='raw' "
                                 "and one filter per output")
        if self.slowest_mode is not None:      # record lengths: zero or negative would bound nothing sensible
            check_positive(self.slowest_mode, "slowest_mode")

    def held_states(self) -> tuple[bool, ...]:
        """Per record, whether its initial state stays at rest where ``initial_states`` (see the class
        notes): a record that starts at rest, unless its outputs drift over its rest (the plant still
        settling: :func:`~erakit.data.rest_moving`); empty where none does or every record would."""
        if not self.initial_states:
            return ()
        rest = tuple(bool(i.at_rest) and not moving for i, moving in zip(self.records.tests, self.records.rests_moving))
        return rest if any(rest) and not all(rest) else ()

    def weighted(self, weights: NDArray[np.float64] | None) -> FitProblem:
        """The same problem with fixed residual weights (None: estimated by each fit)."""
        return replace(self, weights=None if weights is None else np.asarray(weights, dtype=float))

    def with_feedthrough(self, free: NDArray[np.bool_] | None) -> FitProblem:
        """The same problem with fixed free D entries (None: from the Markov parameters)."""
        return replace(self, feedthrough=None if free is None else np.asarray(free, dtype=bool))

    def free_feedthrough(self, model: StateSpaceModel) -> NDArray[np.bool_]:
        """Which D entries of ``model`` are parameters (see the class notes)."""
        if self.feedthrough is not None:
            return self.feedthrough
        if self.markov is None:
            return np.abs(model.D) > 0
        key = ("feedthrough", model.input_delay.tobytes(), model.output_delay.tobytes())
        if key not in self._memo:
            h = remove_dead_times(self.markov, model.input_delay, model.output_delay)
            self._memo[key] = np.abs(h[0]) > FEEDTHROUGH_SIGMAS * markov_noise_std(h) + 1e-12 * np.abs(h).max()
        return self._memo[key].copy()

    def simulator(self, layout: Layout, model: StateSpaceModel, *, raw: bool | None = None,
                  settle: float | None = None) -> Simulator:
        """The records' simulator for ``layout`` at ``model``'s dead times (fitted domain by default).

        ``settle``: the slowest decay per sample (``-log|z|``) a fit from here may reach. Raw step
        and impulse tests without a drift then enter with their tails as one row each, from where
        every such mode has decayed to ``SETTLE_TOL`` (:func:`~erakit._simulator.settled_tails`: exact
        there, and a long record costs its transient, not its length). Not general records: while a
        fit's mode is slower than the window, the compressed cost is not the records' (the fit is
        redone where it ends so), and the long order climb on operating records goes elsewhere by it.
        """
        raw = self.domain == "raw" if raw is None else raw
        dus, ys, tails, window = self.records.input_deviations(), self.records.outputs(), None, None
        tests = all(t.kind != "general" for t in self.records.tests)
        measured = self.records.measured()
        if settle is not None and raw and not self.trend and settle > 0 and tests and self.whitening is None \
                and measured is None:
            window = int(min(math.ceil(math.log(1 / SETTLE_TOL) / settle), 2 ** 40)) if math.isfinite(settle) else 1
            delay = int(np.max(model.input_delay, initial=0) + np.max(model.output_delay, initial=0))
            dus, ys, tails = settled_tails(dus, ys, delay, window)
        return Simulator(layout, dus, ys, model.input_delay, model.output_delay, raw, tails, window,
                         white=self.whitening, measured=measured)

    def fit(self, model: StateSpaceModel, *, budget: int = 100, covariance: bool = False,
            warm: bool = False) -> Refinement:
        """Refine ``model`` to the minimum weighted simulation error (at most ``budget`` evaluations).

        ``covariance=False`` (fits that only compete) skips the asymptotic covariance: the
        intervals are then unknown (infinite, the covariance NaN) and the solver stops on a
        coarser cost change (``FTOL_UNITS_SCREENING``). ``warm``: ``model`` is a fit already (a polish,
        or the same structure on other records), and its slowest poles start where they are; else a
        real pole beyond ``1 - 1e-4`` (ERA's, at the noise) starts there (:func:`~erakit._modal.layout_from`).
        """
        return _fit(self, model, budget, covariance, warm)

    def fit_innovations(self, start: Refinement | StateSpaceModel, *, gain: NDArray[np.float64] | None = None,
                        budget: int = 100, covariance: bool = False, plant: bool = True) -> Refinement:
        """The innovations form ``x+ = A x + B u + K e, y = C x + D u + e`` fitted by prediction-error
        minimization, from the output-error fit ``start`` (its poles, vectors, offsets and initial
        states; or a model, with the records' operating points and rest states) and the gain
        ``gain`` (n, p, in ``start.model``'s state basis; by default the least-squares fit of the
        start's simulation errors by the gain, where that predicts better than none; a prediction-error
        fit as ``start`` is continued from its own gain).

        The one-step prediction errors are white where the model and its noise model are right,
        so their weighted least squares is the maximum-likelihood fit on records with coloured
        disturbances and on records taken with a loop closed, where an output-error fit is biased
        (the inputs then carry the noise the loop fed back). Raw records only; every record's
        initial state is estimated. The result's BIC counts ``K`` and compares with ``start``'s.
        ``plant=False`` holds ``start``'s A, B, C and D and fits the noise model alone (the gain, with
        the offsets and initial states): the output-error plant's own Kalman predictor.
        """
        if self.domain != "raw":
            raise ParameterError("the prediction-error fit uses the raw records; use domain='raw'")
        return _fit_innovations(self, start, gain, budget, covariance, plant)

    def extend(self, ref: Refinement, *, n_candidates: int = 6) -> Growth:
        """``ref.model`` one real mode larger (see :func:`extend`)."""
        return _grow(self, ref, n_candidates, None)[None]

    def extend_pair(self, ref: Refinement, *, n_frequencies: int = 3,
                    dampings: Sequence[float] = PAIR_DAMPINGS) -> Growth | None:
        """``ref.model`` one complex pair larger (see :func:`_grow_pair`); None where the residuals
        show no frequency to place it at."""
        return _grow_pair(self, ref, n_frequencies, np.asarray(dampings, dtype=float))

    def extend_channels(self, ref: Refinement, *, n_candidates: int = 6) -> dict[tuple[int, int], Growth]:
        """For every channel, ``ref.model`` with one more real pole there (see :func:`extend_channels`)."""
        p, q = ref.model.n_outputs, ref.model.n_inputs
        return _grow(self, ref, n_candidates, [(a, j) for a in range(p) for j in range(q)])

    @property
    def r_min(self) -> float:
        """The slowest pole parameter of this problem's fits (``slowest_mode``, :meth:`~erakit._modal.Layout.clamp`)."""
        if self.slowest_mode is None:
            return R_MIN
        return max(R_MIN, -math.log(SLOWEST_BOUND * self.slowest_mode * self.records.longest))

    def unresolved(self, fit: Refinement) -> list[float]:
        """Time constants (s) of the fit's real modes beyond ``slowest_mode`` record lengths, or beyond
        one record length where a drift is estimated (the drift does what so slow a mode would, and the
        two cancel): such a mode fits an offset or a drift, not dynamics the record shows, and the
        searches refuse the candidate; unless together they integrate the inputs visibly (an integrating
        plant: :meth:`slow_swing` at least ``SLOW_SWING`` times the fit's residual rms). Empty without
        ``slowest_mode``."""
        if self.slowest_mode is None:
            return []
        limit = (min(self.slowest_mode, DRIFT_SLOWEST) if self.trend else self.slowest_mode) * self.records.longest
        model = fit.model
        slow = [float(m.time_constant_s) for m in model.modes()
                if m.kind == "real" and m.time_constant_s is not None
                and m.time_constant_s > limit * model.dt]
        return slow if slow and self.slow_swing(model, limit, fit.residual_rms) < SLOW_SWING else []

    def slow_swing(self, model: StateSpaceModel, limit: float, residual_rms: NDArray[np.float64]) -> float:
        """How far ``model``'s real modes slower than ``limit`` samples move the outputs through the inputs
        beyond what an offset and their own free responses can: their summed zero-state response on every
        record, a constant and a ramp per record removed by least squares, its largest std over outputs in
        units of that output's ``residual_rms`` (the fit's: one that misses a drift has large residuals, and
        its slow modes must move more)."""
        z, V = np.linalg.eig(model.A)
        with np.errstate(divide="ignore"):
            slow = np.flatnonzero((np.abs(z.imag) <= 1e-12) & (np.abs(z) > np.exp(-1.0 / limit)))
        if not slow.size:
            return 0.0
        try:
            Vi = np.linalg.solve(V, np.eye(V.shape[0]))
        except np.linalg.LinAlgError:       # a defective A (a Jordan block): no modal split, nothing shown
            return 0.0
        b, c = (Vi[slow] @ model.B).real, (model.C @ V[:, slow]).real          # (modes, q), (p, modes)
        parts = []
        for du in self.records.input_deviations():
            x = np.array([signal.lfilter([0.0, 1.0], [1.0, -zi], du @ bi) for zi, bi in zip(z[slow].real, b)])
            resp = (c @ x).T                                                   # (N, p)
            k = np.arange(du.shape[0], dtype=float)
            F = np.column_stack([np.ones_like(k), k / max(k.size, 1)])
            parts.append(resp - F @ np.linalg.lstsq(F, resp, rcond=None)[0])
        noise = np.asarray(residual_rms, dtype=float)
        spread = np.std(np.vstack(parts), axis=0)
        return float(np.max(np.where(noise > 0, spread / np.where(noise > 0, noise, 1.0), 0.0)))

    def response_swing(self, model: StateSpaceModel) -> NDArray[np.float64]:
        """How far each channel (p, q) of ``model`` moves its output within the records: the step
        response at the longest record's end times the input's largest move."""
        step = np.max([np.max(np.abs(du), axis=0) for du in self.records.input_deviations()], axis=0)
        return np.abs(model.step_response(self.records.longest)[-1]) * step[None, :]


def refine(model: StateSpaceModel, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
           domain: str = "auto", markov: NDArray[np.float64] | None = None,
           max_nfev: int = 100, scale: NDArray[np.float64] | None = None,
           covariance: bool = True) -> Refinement:
    """Refine ``model`` to the minimum weighted simulation error on ``experiments``.

    Parameters
    ----------
    model : StateSpaceModel
        Initial model (from ERA), discrete, with stable non-aliased poles.
    experiments, tests : sequences
        The records and their recognised tests.
    domain : {"auto", "raw", "differenced"}
        Fit the measured outputs or their first differences; ``"auto"`` decides
        from the noise of ``markov`` (see :func:`~erakit.markov.noise_domain`).
    markov : ndarray, optional
        The records' Markov parameters (dead times not removed): the domain and the free
        D entries (see :class:`FitProblem`).
    max_nfev : int
        Budget of model evaluations of the solver.
    scale : ndarray, shape (p,), optional
        Fixed residual weights (noise std per output), see :class:`FitProblem`.
    covariance : bool
        Compute the asymptotic covariance (default), see :meth:`FitProblem.fit`.

    Returns
    -------
    Refinement
    """
    check_choice(domain, "domain", ("auto", "raw", "differenced"))
    if domain == "auto":
        domain = noise_domain(markov) if markov is not None else "raw"
    problem = FitProblem(Records(experiments, tests), domain, markov, None if scale is None else np.asarray(scale, float))
    return problem.fit(model, budget=max_nfev, covariance=covariance)


def noise_autoregression(residuals: Sequence[NDArray[np.float64]], *, max_order: int = AR_MAX_ORDER,
                         min_gain: float = AR_MIN_GAIN) -> tuple[tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """Per output the autoregression ``A_a(q) v_a = e_a`` of its noise, its order chosen by BIC.

    ``residuals``: one array (p, rows) per record. The coefficients are Yule-Walker's (from the
    autocovariances within each record, pooled: a stationary autoregression), every order's
    innovations variance from one Levinson-Durbin recursion; an order is kept where it lowers BIC by
    at least ``min_gain`` below white noise. Returns the whitening filters ``[1, -a_1, .., -a_k]``
    (``[1]``: white) and each output's BIC gain.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy.signal import lfilter
    >>> from erakit.refine import noise_autoregression
    >>> e = np.random.default_rng(0).normal(size=(2, 3000))
    >>> v = np.vstack([lfilter([1], [1, -0.9], e[0]), e[1]])      # output 0 coloured, output 1 white
    >>> filters, gain = noise_autoregression([v])
    >>> [np.round(f, 2).tolist() for f in filters]
    [[1.0, -0.9], [1.0]]
    """
    p = residuals[0].shape[0]
    filters, gains = [], np.zeros(p)
    for a in range(p):
        # autocovariances pooled over the records (within each record only): Yule-Walker's, whose
        # autoregression is stationary, as the exact likelihood's start (ar_start) needs
        xs = [np.asarray(r[a], float) for r in residuals if r.shape[1] > max_order + 1]
        n = sum(x.size for x in xs)
        if not xs or n == 0:
            filters.append(np.ones(1))
            continue
        xs = [x - x.mean() for x in xs]
        gamma = np.array([sum(float(x[k:] @ x[: x.size - k]) for x in xs) for k in range(max_order + 1)]) / n
        if gamma[0] <= 0:
            filters.append(np.ones(1))
            continue
        # Levinson-Durbin: every order's coefficients and innovations variance in one recursion
        coef, var = np.zeros(0), gamma[0]
        white = best = n * math.log(var)
        best_coef = coef
        for k in range(1, max_order + 1):
            refl = (gamma[k] - coef @ gamma[k - 1: 0: -1]) / var if coef.size else gamma[1] / var
            coef = np.concatenate([coef - refl * coef[::-1], [refl]])
            var *= 1 - refl ** 2
            if var <= 0:
                break
            bic = n * math.log(var) + k * math.log(n)
            if bic < best:
                best, best_coef = bic, coef.copy()
        gains[a] = white - best
        filters.append(np.concatenate([[1.0], -best_coef]) if gains[a] >= min_gain else np.ones(1))
    return tuple(filters), gains


def noise_colour(filters: Sequence[ArrayLike] | None, p: int) -> NDArray[np.float64]:
    """Per output, the long-run std of a stationary autoregressive noise (``sigma_e / |A(1)|``, what a
    drift fitted over a long window sees) over the std its sample-to-sample changes show (what the
    records' noise estimates measure): how much further such a disturbance wanders than white noise
    of that level. Ones without filters (white noise)."""
    out = np.ones(p)
    for a, c in enumerate(filters or []):
        c = np.asarray(c, float)
        if c.size == 1 or abs(float(np.sum(c))) < 1e-12:
            continue
        F, P = ar_covariance(c)
        step = P[0, 0] - (F @ P)[0, 0]          # (gamma_0 - gamma_1): half the variance of a change
        if step > 0:
            out[a] = max(1.0, 1.0 / (abs(float(np.sum(c))) * math.sqrt(step)))
    return out


def unit_root_t(residuals: Sequence[NDArray[np.float64]], lags: Sequence[int]) -> NDArray[np.float64]:
    """Per output the augmented Dickey-Fuller statistic of its errors: the t-value of ``beta`` in
    ``dx_t = alpha + beta x_(t-1) + sum_i gamma_i dx_(t-i) + e_t`` (``lags[a]`` differences, the records
    pooled, a constant per record). Below about -3.43 (1 %, with a constant) the errors are stationary
    rather than a random walk: what differencing whitens is then an autoregression short of one.
    ``inf`` for an output whose records are too short to tell (no evidence against the walk)."""
    p = residuals[0].shape[0]
    out = np.full(p, np.inf)
    for a in range(p):
        k = int(lags[a])
        rows, regs = [], []
        for e, r in enumerate(residuals):
            x = np.asarray(r[a], float)
            if x.size <= k + 3:
                continue
            dx = np.diff(x)
            t = np.arange(k, dx.size)
            const = np.zeros((t.size, len(residuals)))
            const[:, e] = 1.0
            rows.append(dx[t])
            regs.append(np.column_stack([x[t], const] + [dx[t - i] for i in range(1, k + 1)]))
        if not rows:
            continue
        y, X = np.concatenate(rows), np.concatenate(regs)
        X = X[:, np.any(X != 0, axis=0)]
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        e = y - X @ coef
        s2 = float(e @ e) / max(y.size - X.shape[1], 1)
        cov = s2 * np.linalg.pinv(X.T @ X)
        if cov[0, 0] > 0:
            out[a] = coef[0] / math.sqrt(cov[0, 0])
    return out


def record_residuals(problem: FitProblem, ref: Refinement) -> list[NDArray[np.float64]]:
    """``ref``'s errors on every record as measured, whole (no tail compressed, not whitened), one array
    (p, rows) each: the outputs less the model, its offsets included (``problem`` in either domain: a
    differenced fit's level per record is the mean it leaves)."""
    lay, theta = ref._layout, ref.parameters
    raw = replace(problem, whitening=None)
    if problem.domain == "raw":
        sim = raw.simulator(lay, ref.model)
        return sim.split(sim.residuals(theta))
    n_exp, p = len(problem.records), ref.model.n_outputs
    levels = raw.simulator(lay, ref.model, raw=True)
    n_fixed = lay.n_modal + int(lay.d_mask.sum())
    r = levels.residuals(np.concatenate([theta[:n_fixed], np.zeros(n_exp * p), theta[n_fixed:]]))
    return [x - x.mean(axis=1, keepdims=True) for x in levels.split(r)]


def _fit(problem: FitProblem, model: StateSpaceModel, budget: int, covariance: bool, warm: bool = False) -> Refinement:
    """:meth:`FitProblem.fit`: variable projection (Golub & Pereyra) with a Levenberg-Marquardt outer loop.

    Given the poles and input vectors, the outputs are linear in the output vectors, D and
    the offsets, and each output's share is solved exactly by least squares; the solver moves
    only the nonlinear parameters. For sums of close exponentials (thermal plants) this
    removes the ill-conditioned directions that make a joint fit crawl, and the minimizers
    are those of the joint problem.
    """
    n_exp, p = len(problem.records), model.n_outputs
    lay, th_modal, fixed_modal = layout_from(model, problem.free_feedthrough(model), n_exp, problem.initial_states,
                                             problem.trend, problem.r_min, fitted=warm, x0_held=problem.held_states())
    # offsets cancel in differences; drifts start flat; initial states at rest under the first inputs
    theta0 = np.concatenate([th_modal,
                             np.array([i.y0 for i in problem.records.tests]).ravel() if problem.domain == "raw" else [],
                             np.zeros(lay.n_trend),
                             rest_states(th_modal, lay, problem.records.input_deviations()) * lay.x0_free()
                             if lay.initial_states else []])
    # a long step record's settled tail is one row while the fit's modes decay within it: the window
    # allows the slowest mode to slow by SETTLE_MARGIN; beyond, the fit is redone on a longer window
    sim = problem.simulator(lay, model, settle=lay.slowest_rate(th_modal) / SETTLE_MARGIN)
    if lay.initial_states:
        theta0 = start_states(sim, theta0)
    free = np.ones(theta0.size, bool)
    free[: fixed_modal.size] = ~fixed_modal
    free[sim.x0_base: sim.x0_base + lay.n_x0] = lay.x0_free()      # a held record's state stays at rest
    nonlin = np.flatnonzero(free & ~sim.lin)
    fixed_scale = problem.weights is not None
    if fixed_scale:
        scale0 = np.broadcast_to(np.asarray(problem.weights, dtype=float), (n_exp, p)).copy()
        pooled = np.all(scale0 == scale0[0], axis=0)
    else:
        # first-pass weights: each output's noise std from its sample-to-sample changes (robust,
        # the steps themselves are outliers to the median); equal where that shows no noise
        heads = sim.measured_rows(sim.Y)
        # the rounding of a quantized output is its sensor's, the same in every record
        rounding = resolution(np.concatenate(heads, axis=1), axis=1) / np.sqrt(12)
        est = np.maximum(diff_noise_std(np.concatenate(heads, axis=1), axis=1), rounding)
        per_record = np.array([np.maximum(diff_noise_std(y, axis=1), rounding) for y in heads])
        pooled = alike(per_record, HOMOGENEOUS)
        scale0 = np.where(pooled, np.where(est > 0, est, 1.0), np.where(per_record > 0, per_record, 1.0))
    theta, n_eval, redo = theta0, 0, 0
    while True:
        ftol = min(1e-5, (FTOL_UNITS if covariance else FTOL_UNITS_SCREENING) / sim.Y.size)
        scale = scale0
        for first in ([False] if fixed_scale else [True, False]):
            # the first pass (weights from the records' noise) only needs to find the basin; the
            # second, weighted by its residuals (ML for unknown variances), converges
            theta, R, nfev, converged = solve(sim, theta, nonlin, scale,
                                               min(FIRST_PASS_BUDGET, budget) if first else budget, ftol, XTOL)
            n_eval += nfev
            rms, rec_rms = record_rms(sim, R)
            if first:
                scale = pooled_weights(pooled, rms, rec_rms)
        if sim.settled(theta):
            break
        # a mode slowed past the window: on from here with a window for it (the whole records after
        # a few such rounds)
        redo += 1
        sim = problem.simulator(lay, model, settle=lay.slowest_rate(theta) / SETTLE_MARGIN if redo < 3 else None)
    noise_std = scale[0] if fixed_scale and pooled.all() else np.where(rms > 0, rms, 1.0)
    final_scale = scale if fixed_scale else pooled_weights(pooled, rms, rec_rms)
    W = row_weights(sim, scale)
    r0 = weigh(sim.residuals(theta0), scale, W).ravel()
    r_final = weigh(R, scale, W).ravel()            # the last pass's residuals at the optimum
    cov, cov_sqrt, null = parameter_covariance(sim, theta, free, final_scale, covariance)
    y0s = _operating_points(problem, lay, model, theta)
    prov = {**model.provenance,
            "refinement": f"output-error ({problem.domain} records, variable projection), {n_eval} evaluations"}
    refined = to_model(theta, lay, model, y0=y0s.mean(axis=0), provenance=prov)
    tail = sim.tail_cost(scale)                     # the settled tails' part of both costs
    return Refinement(refined, float(r0 @ r0) + tail, float(r_final @ r_final) + tail, problem.domain, noise_std,
                      cov, y0s, n_eval, p * sim.n_full, rms, converged, final_scale, rec_rms, theta, lay,
                      tuple(sim.full_sizes), null, cov_sqrt, whitening=problem.whitening)


def _fit_innovations(problem: FitProblem, start: Refinement | StateSpaceModel, gain: NDArray[np.float64] | None,
                     budget: int, covariance: bool, plant: bool = True) -> Refinement:
    """:meth:`FitProblem.fit_innovations`: Levenberg-Marquardt on every parameter (the errors are not
    linear in C once K is free), weighted by each output's prediction-error std (two passes, as the
    output-error fit's), from ``start``'s parameters and ``gain``."""
    recs = problem.records
    dus, ys = recs.input_deviations(), recs.outputs()
    n_exp = len(recs)
    if isinstance(start, StateSpaceModel):
        # a model: its modal form; the gain follows the change of state basis
        lay0, th, _ = layout_from(start, problem.free_feedthrough(start), n_exp, r_min=problem.r_min)
        if gain is not None:
            gain = _basis_change(start, to_model(th, lay0, start)) @ np.asarray(gain, dtype=float)
        y0 = np.array([i.y0 for i in recs.tests]).ravel()
        start = Refinement(to_model(th, lay0, start), np.nan, np.nan, "raw", np.ones(start.n_outputs), np.zeros(0),
                           y0.reshape(n_exp, -1), 0, 0, measurement_std(np.vstack(ys).T, axis=1), False,
                           np.ones((n_exp, start.n_outputs)), np.ones((n_exp, start.n_outputs)),
                           np.concatenate([th, y0]), lay0, (), np.zeros((0, 0)), np.zeros((0, 0)))
    model = start.model
    p = model.n_outputs
    lay0 = start._layout
    lay = replace(lay0, initial_states=True, trend=problem.trend or lay0.trend, x0_held=())
    n_lin = lay.n_modal + int(lay.d_mask.sum())
    th_modal = start.parameters[:n_lin]
    n = model.n_states
    pred = Predictor(lay, dus, ys, model.input_delay, model.output_delay, lay.trend, recs.measured())
    if start.noise_gain is not None and lay.trend == lay0.trend and gain is None:
        theta0 = start.parameters.copy()           # a prediction-error fit, warm
    else:
        # the start's offsets, drifts and initial states where it fitted them
        i_trend = n_lin + n_exp * p
        drift = start.parameters[i_trend: i_trend + n_exp * p] if lay0.trend else np.zeros(n_exp * p if lay.trend else 0)
        x0 = start.parameters[i_trend + lay0.n_trend:] if lay0.initial_states else rest_states(th_modal, lay, dus)
        K0 = np.zeros((n, p)) if gain is None else np.asarray(gain, dtype=float).reshape(n, p)
        theta0 = np.concatenate([th_modal, K0.ravel(), start.y0.ravel(), drift, x0])
    if gain is None and start.noise_gain is None:
        # a first gain from the simulation errors (linear least squares), kept where it predicts better
        K0 = pred.gain_start(theta0)
        trial = theta0.copy()
        trial[pred.i_k: pred.i_off] = K0.ravel()
        w = 1.0 / np.where(start.residual_rms > 0, start.residual_rms, 1.0)[:, None]
        if np.sum((pred.residuals(trial) * w) ** 2) < np.sum((pred.residuals(theta0) * w) ** 2):
            theta0 = trial
    if pred.predict(theta0) is None:
        raise RealizationError("the prediction-error fit cannot start here: the start's predictor A - K C is "
                               "unstable or has no well-conditioned eigenvectors")
    free = np.ones(theta0.size, bool)
    free[:n_lin] = ~fixed_entries(th_modal, lay) & plant
    cols = np.flatnonzero(free)
    scale = np.where(start.residual_rms > 0, start.residual_rms, 1.0)
    ftol = min(1e-5, (FTOL_UNITS if covariance else FTOL_UNITS_SCREENING) / (p * sum(pred.sizes)))

    def solve_pass(theta, scale, budget):
        def fun(x):
            th = theta.copy()
            th[cols] = x
            return (pred.residuals(th) / scale[:, None]).ravel()

        def jac(x):
            th = theta.copy()
            th[cols] = x
            J = pred.jacobian(th, cols) / scale[:, None, None]
            return J.reshape(-1, cols.size)
        # all parameters move here, offsets and initial states (of the data's size) among them: a step
        # is not small against their norm, only the cost change tells convergence
        with np.errstate(over="ignore", invalid="ignore"):
            x, nfev = levenberg_marquardt(fun, jac, theta[cols], max_nfev=budget, ftol=ftol, xtol=1e-12, patience=3)
        th = theta.copy()
        th[cols] = x
        return th, nfev

    theta, n_eval = theta0, 0
    for first in (True, False):
        theta, nfev = solve_pass(theta, scale, max(2, budget // 3) if not first else budget)
        n_eval += nfev
        R = pred.residuals(theta)
        rms = np.sqrt(np.sum(R ** 2, axis=1) / pred.counts)
        if first:
            scale = np.where(rms > 0, rms, 1.0)
    converged = nfev < max(2, budget // 3)
    # per record over the errors it counts (outputs not measured count none)
    rec_rms = np.array([np.sqrt(np.sum(r ** 2, axis=1) / np.maximum(n, 1.0))
                        for r, n in zip(pred.split(R), pred.record_counts)])
    r0 = (pred.residuals(theta0) / scale[:, None]).ravel()
    r_final = (R / scale[:, None]).ravel()
    if covariance:
        J = (pred.jacobian(theta, cols) / scale[:, None, None]).reshape(-1, cols.size)
        sqrt_free, null_free = inverse_normal(J)
    else:
        sqrt_free, null_free = np.zeros((cols.size, 0)), np.eye(cols.size)
    cov_sqrt = np.zeros((theta.size, sqrt_free.shape[1]))
    cov_sqrt[cols] = sqrt_free
    null = np.zeros((theta.size, null_free.shape[1]))
    null[cols] = null_free
    cov = cov_sqrt @ cov_sqrt.T if covariance else np.full((theta.size, theta.size), np.nan)
    K = theta[pred.i_k: pred.i_off].reshape(n, p)
    sigma = R @ R.T / float(np.min(pred.counts))
    y0s = theta[pred.i_off: pred.i_drift].reshape(n_exp, p)
    prov = {**model.provenance, "refinement": f"prediction-error (innovations form, raw records), {n_eval} evaluations"}
    refined = to_model(theta, lay, model, y0=y0s.mean(axis=0), provenance=prov, noise_gain=K,
                       innovations_covariance=sigma)
    return Refinement(refined, float(r0 @ r0), float(r_final @ r_final), "raw", rms, cov, y0s, n_eval,
                      int(pred.counts.sum()), rms, converged, np.broadcast_to(scale, (n_exp, p)).copy(), rec_rms,
                      theta, lay, tuple(int(n.min()) for n in pred.record_counts), null, cov_sqrt, K, sigma)


def _basis_change(old: StateSpaceModel, new: StateSpaceModel) -> NDArray[np.float64]:
    """T with ``new = (T A T^-1, T B, C T^-1)`` of ``old`` (from the observability matrices)."""
    def obs(m):
        rows, M = [], m.C
        for _ in range(m.n_states):
            rows.append(M)
            M = M @ m.A
        return np.vstack(rows) if rows else np.zeros((0, 0))
    return np.linalg.lstsq(obs(new), obs(old), rcond=None)[0]


def _operating_points(problem: FitProblem, lay: Layout, model: StateSpaceModel,
                      theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each experiment's ``y0`` (n_exp, p): fitted with the raw records; with differenced ones (where
    offsets cancel) the mean level the dynamics leave unexplained."""
    n_exp, p = len(problem.records), model.n_outputs
    if problem.domain == "raw":
        start = lay.n_modal + int(lay.d_mask.sum())
        return theta[start: start + n_exp * p].reshape(n_exp, p)
    levels = problem.simulator(lay, model, raw=True)
    n_fixed = lay.n_modal + int(lay.d_mask.sum())         # the raw layout has the offsets before the drifts
    r_lev = levels.residuals(np.concatenate([theta[:n_fixed], np.zeros(n_exp * p), theta[n_fixed:]]))
    return np.array([r.mean(axis=1) for r in levels.split(r_lev)])


def extend(ref: Refinement, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
           n_candidates: int = 6) -> Growth:
    """A starting model one real mode larger than ``ref.model``, for the next order's refinement.

    ERA's realization of the next order on noisy data can put its extra state on noise (a
    pair near Nyquist) and lead the refinement into a poor minimum; growing the refined
    model keeps what the data already support. The new mode drives every channel (input
    vector all ones); its pole is the best of ``n_candidates`` time constants, log-spaced
    from 2 samples to a third of the record, each judged by the weighted cost once every
    output's linear parameters are solved for it (variable projection).
    """
    return FitProblem(Records(experiments, tests), ref.domain).extend(ref, n_candidates=n_candidates)


def extend_channels(ref: Refinement, experiments: Sequence[Experiment], tests: Sequence[TestInfo], *,
                    n_candidates: int = 6) -> dict[tuple[int, int], Growth]:
    """For every channel ``(output, input)``, ``ref.model`` with one more real pole in that channel alone.

    As :func:`extend`, but the new mode is driven by one input and seen by one output (a
    transfer-function-matrix model grows this way, :func:`~erakit.reduction.channel_model`).
    """
    return FitProblem(Records(experiments, tests), ref.domain).extend_channels(ref, n_candidates=n_candidates)


def _grow_pair(problem: FitProblem, ref: Refinement, n_frequencies: int, dampings: NDArray[np.float64]) -> Growth | None:
    """A starting model one complex pair larger than ``ref.model``.

    A mode too weak for ERA to realize above the noise floor is still in the refined model's
    residuals, and growing by real modes cannot make a pair of it (the modal parameterization
    keeps each mode's kind). The candidates sit at the ``n_frequencies`` highest peaks of the
    residuals' power spectrum (summed over records and outputs, in noise units), each with the
    damping ratios ``dampings``; every one is judged as :func:`_grow` judges a real pole, with its
    residue in each channel solved freely (the real and imaginary parts of its response to each
    input: a structure's mode shapes change sign between inputs), and the best, its residues
    reduced to the rank-one product of an output and an input vector, is returned with its BIC
    bound (that of the channel-free fit: optimistic by the rank-one constraint).
    """
    lay = ref._layout
    p, q, dt = lay.p, lay.q, ref.model.dt
    sim, W, th, bases, r, sse = _incumbent(problem, ref)
    in_noise_units = r if W is not None else r / ref.noise_std[:, None]
    freqs = _spectral_peaks(sim.split(in_noise_units), n_frequencies, problem.records.longest)
    if not freqs.size:
        return None

    def score(f: NDArray[np.float64], zeta: NDArray[np.float64]):
        """Per output the residual reductions (p, C) and the residues (p, C, 2q: real parts per input,
        then imaginary parts) of pairs at frequencies ``f`` (cycles per sample) and damping ratios
        ``zeta``, and their sum in noise units (C,)."""
        w = 2 * np.pi * f
        z = np.exp(-zeta * w + 1j * w * np.sqrt(1 - zeta ** 2))
        red, coef = np.zeros((p, z.size)), np.zeros((p, z.size, 2 * q))
        for at in range(0, z.size, PAIR_CHUNK):       # a few candidates' responses at a time: memory
            cut = slice(at, at + PAIR_CHUNK)
            X = sim.fitted(sim.candidate_pair_responses(z[cut]))                  # (P, C, 2, q, rows)
            X = (X * np.array([2.0, -2.0])[:, None, None]).reshape(X.shape[0], X.shape[1], 2 * q, -1)
            for a in range(p):
                x = sim.whiten(X[min(a, X.shape[0] - 1)], a)
                x = x if W is None else x * W[a]
                xt = x - (x @ bases[a].T) @ bases[a]
                G = np.einsum("cin,cjn->cij", xt, xt)
                v = xt @ r[a]
                sol = np.array([np.linalg.lstsq(Gi, vi, rcond=1e-12)[0] if np.all(np.isfinite(Gi))
                                else np.zeros(2 * q) for Gi, vi in zip(G, v)])
                red[a, cut], coef[a, cut] = np.einsum("ci,ci->c", v, sol), sol
        return red, coef, np.sum(red / (ref.noise_std[:, None] ** 2 if W is None else 1.0), axis=0)

    f, zeta = np.repeat(freqs, dampings.size), np.tile(dampings, freqs.size)
    red, coef, gain = score(f, zeta)
    c = int(np.argmax(gain))
    # a lightly damped pair's bound is sharp in its frequency and damping: two rounds of a local grid
    # (a tenth of its bandwidth apart, and damping by factors of 1.5) settle them near the peak
    for _ in range(2):
        f_loc = np.clip(f[c] * (1 + np.repeat([-1.0, 0.0, 1.0], 3) * 0.1 * zeta[c]), 1e-9, 0.499)   # below Nyquist
        z_loc = np.minimum(zeta[c] * np.tile([1 / 1.5, 1.0, 1.5], 3), 0.95)
        red_l, coef_l, gain_l = score(f_loc, z_loc)
        k = int(np.argmax(gain_l))
        if gain_l[k] > gain[c]:
            f, zeta, red, coef, gain = f_loc, z_loc, red_l, coef_l, gain_l
            c = k
    w = 2 * np.pi * f / dt                                                     # rad/s
    ones = np.ones(p, bool)
    g = lay.with_mode("pair", ones, np.ones(q, bool))
    # the pair's residues c_a b_j, solved freely per channel, as the rank-one product of its output
    # and input vectors (the largest singular pair)
    M = coef[:, c, :q] + 1j * coef[:, c, q:]
    U, sv, Vh = np.linalg.svd(M)
    c_vec, b_vec = U[:, 0] * sv[0], Vh[0]
    c_vec = np.where(c_vec == 0, 1e-12, c_vec)
    th_g = np.concatenate([th[: lay.n_modal], [math.log(zeta[c] * w[c] * dt), w[c] * np.sqrt(1 - zeta[c] ** 2) * dt],
                           c_vec.real, c_vec.imag, b_vec.real, b_vec.imag, th[lay.n_modal:]])
    return _growth(ref, th_g, g, W is not None, sse, sse - red[:, c], r.shape[1])


def _incumbent(problem: FitProblem, ref: Refinement):
    """What a growth of ``ref`` is judged against: the records' simulator at its layout, the row
    weights (None: one per output), its parameters with the linear ones solved, the bases of each
    output's regressors, its residuals (weighted where the records are weighed apart: the projection
    and the residual reductions are then in the weighted metric) and their sums of squares."""
    sim = problem.simulator(ref._layout, ref.model)
    W = row_weights(sim, ref.record_noise_std)
    th, _, bases, r = project(sim, ref.parameters, W)
    if W is not None:
        r = r * W
    return sim, W, th, bases, r, np.sum(r ** 2, axis=1)


def _growth(ref: Refinement, th_g: NDArray[np.float64], g: Layout, weighed: bool, sse: NDArray[np.float64],
            new_sse: NDArray[np.float64], n_fit: int) -> Growth:
    """The grown model ``th_g`` (layout ``g``) with its residual rms and BIC bound per output, from
    the incumbent's squared residuals ``sse`` and the grown ones ``new_sse`` (weighted where the
    records are ``weighed`` apart: then the incumbent's BIC moved by the change)."""
    rms, k = np.sqrt(np.maximum(new_sse, 0) / n_fit), g.free_per_output()
    if not weighed:
        bic = bic_per_output(rms, k, ref.n_residuals)
    else:
        bic = ref.bic_per_output() + n_fit * np.log(np.maximum(new_sse, 1e-300) / np.maximum(sse, 1e-300)) \
            + (k - ref._layout.free_per_output()) * np.log(ref.n_residuals)
    return Growth(to_model(th_g, g, ref.model), rms, k, bic)


def _spectral_peaks(residuals: list[NDArray[np.float64]], n_peaks: int, longest: int) -> NDArray[np.float64]:
    """The frequencies (cycles per sample) of the ``n_peaks`` highest local maxima of the records'
    residual power spectra (each record's residuals (p, rows), zero-padded to four times the
    longest record, summed over outputs and records); DC and Nyquist excluded."""
    n_fft = 4 * max(longest, 8)
    power = sum(np.sum(np.abs(np.fft.rfft(rr, n=n_fft, axis=1)) ** 2, axis=0) for rr in residuals)
    inner = power[1:-1]
    peaks = np.flatnonzero((inner > power[:-2]) & (inner >= power[2:])) + 1
    peaks = peaks[peaks > 4]                       # below a record's own resolution: a drift, not a pair
    top = peaks[np.argsort(power[peaks])[::-1][:n_peaks]]
    return np.sort(top) / n_fft


def _grow(problem: FitProblem, ref: Refinement, n_candidates: int, channels) -> dict:
    """The offers of :func:`extend` (``channels`` None, key None) or :func:`extend_channels`.

    The refined model's fit is at a least-squares optimum in its linear parameters, so a
    new regressor ``x`` lowers output a's squared residual by ``(r_a . x~)^2 / |x~|^2``,
    ``x~`` being ``x`` less its projection on that output's present regressors: every
    candidate pole and channel is scored from one simulation of the model and one batch of
    candidate responses.
    """
    lay = ref._layout
    p, q, dt = lay.p, lay.q, ref.model.dt
    sim, W, th, bases, r, sse = _incumbent(problem, ref)
    longest = problem.records.longest * dt
    taus = np.geomspace(2 * dt, max(longest / 3, 4 * dt), n_candidates)
    X = sim.fitted(sim.candidate_responses(np.exp(-dt / taus)))
    n_fit = r.shape[1]

    def offer(a: int, x: NDArray[np.float64]):
        """(reduction of output a's squared residual, coefficient) per candidate regressor row of x."""
        x = sim.whiten(x, a)
        x = x if W is None else x * W[a]
        xt = x - (x @ bases[a].T) @ bases[a]
        num, den = xt @ r[a], np.einsum("cn,cn->c", xt, xt)
        ok = den > 1e-300
        return np.where(ok, num ** 2 / np.where(ok, den, 1), 0.0), np.where(ok, num / np.where(ok, den, 1), 0.0)

    def grown(c_best: int, c_vec, outs, ins, new_sse) -> Growth:
        # the new mode's structure is read back from its zeros: a coefficient that came out exactly
        # zero must not drop its output (the refinement solves the coefficients afresh anyway)
        c_vec = np.where(outs & (c_vec == 0), 1e-12, c_vec)
        g = lay.with_mode("real", outs, ins)
        th_g = np.concatenate([th[: lay.n_modal], [math.log(dt / taus[c_best])], c_vec, ins.astype(float),
                               th[lay.n_modal:]])
        return _growth(ref, th_g, g, W is not None, sse, new_sse, n_fit)

    if channels is None:
        red, coef = zip(*(offer(a, X[min(a, X.shape[0] - 1)].sum(axis=1)) for a in range(p)))
        red, coef = np.array(red), np.array(coef)                        # (p, candidates)
        c = int(np.argmax(np.sum(red / (ref.noise_std[:, None] ** 2 if W is None else 1.0), axis=0)))
        return {None: grown(c, coef[:, c], np.ones(p, bool), np.ones(q, bool), sse - red[:, c])}
    out = {}
    for a, j in channels:
        red, coef = offer(a, X[min(a, X.shape[0] - 1), :, j])
        c = int(np.argmax(red))
        new_sse = sse.copy()
        new_sse[a] = sse[a] - red[c]
        outs, ins = np.arange(p) == a, np.arange(q) == j
        out[(a, j)] = grown(c, coef[c] * outs, outs, ins, new_sse)
    return out
