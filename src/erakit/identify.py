"""The identification pipeline: experiments in, a validated model out.

:func:`identify` runs named stages: recognise the records (:mod:`erakit.data`), estimate
the Markov parameters and dead times (:mod:`erakit.markov`), make the first realization
by ERA (:mod:`erakit.era`, the order from :mod:`erakit.order`), select and refine the model
by maximum likelihood (the searches of :mod:`erakit.search` over one
:class:`~erakit.refine.FitProblem`), then score it against every record it was built
from. Its options are one :class:`IdentifyOptions`, shared with the command line and the
fleet runner.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import ThreadpoolController

from ._progress import stage
from ._validation import check_choice, check_int
from ._version import __version__
from .data import Experiment, Records, TestInfo, analyze_experiment
from .diagnostics import feedback_inputs, identification_warnings
from .era import EraResult, era, era_dc, era_step_deficit
from .exceptions import DataError, ErakitError, ExcitationError, ParameterError, RealizationError
from .hankel import SvdCache
from .markov import (MarkovEstimate, OkidEstimate, estimate_dead_times, fit_domain, markov_from_experiments,
                     markov_noise_std, noise_domain, okid, remove_dead_times, step_deficit)
from .models import StateSpaceModel
from .refine import (AR_MAX_ORDER, AR_MIN_GAIN, FitProblem, Refinement, noise_autoregression, record_residuals,
                     unit_root_t)
from .search import (SearchPolicy, Selected, compete_channels, dead_times_located, fit_noise_model, fold_fast_mode,
                     scan_orders, walk_dead_times)
from .validation import ResidualTests, compare, measured_fit, residual_tests

__all__ = ["DETRENDS", "Detrend", "Identification", "IdentifyOptions", "METHODS", "Method", "NOISE_MODELS",
           "NoiseModel", "STRUCTURES", "Structure", "SVD_METHODS", "identify"]

Method = Literal["auto", "step", "impulse", "okid", "era-dc"]
Structure = Literal["auto", "shared", "channels"]
SvdMethod = Literal["auto", "dense", "randomized"]
Detrend = Literal["auto", "constant", "linear"]
NoiseModel = Literal["auto", "none", "innovations"]
#: Values of ``method`` accepted by :func:`identify`.
METHODS: tuple[str, ...] = get_args(Method)
#: Values of ``structure`` accepted by :func:`identify`.
STRUCTURES: tuple[str, ...] = get_args(Structure)
#: Values of ``svd`` accepted by :func:`identify`.
SVD_METHODS: tuple[str, ...] = get_args(SvdMethod)
#: Values of ``detrend`` accepted by :func:`identify`.
DETRENDS: tuple[str, ...] = get_args(Detrend)
#: Values of ``noise_model`` accepted by :func:`identify`.
NOISE_MODELS: tuple[str, ...] = get_args(NoiseModel)
#: OKID's regression residual below this fraction of the outputs' spread: the records are noise-free.
OKID_EXACT = 1e-8

#: ``detrend="auto"``: where the drift explains at least this share of the chosen fit's residual variance,
#: the orders and structures are searched again with it (below, it is weighed on the chosen model alone:
#: on measured records with coloured disturbances, searches with every freedom pick what the white-noise
#: likelihood overrates).
DRIFT_REDO = 0.1

#: Coloured errors on operating records (:func:`_whitened`): the whitened search's shared modes replace the
#: poles per channel the white-noise search chose where their BIC is lower by this much (twice the strong
#: evidence an autoregression needs: a random binary record under an AR(0.95) disturbance, 3 shared modes
#: the plant, shows 90; the cooling plant under AR(0.8) noise, whose valve -> power channel needs poles of
#: its own, 16)
STRUCTURE_SWITCH = 2 * AR_MIN_GAIN

#: Coloured errors on step and pulse tests (:func:`_whitened`): rounds of re-estimating the noise
#: autoregression on the whitened fit's residuals, and the change of its coefficients that ends them.
WHITEN_ROUNDS = 3
WHITEN_SETTLED = 0.01
#: A change of the noise autoregression beyond this between rounds redoes the search with it, not just the fit.
WHITEN_RESEARCH = 0.02
#: A differenced fit stays where its errors on the raw records look a random walk on every output: the
#: augmented Dickey-Fuller t-value (:func:`~erakit.refine.unit_root_t`) above its 1 % critical value, or
#: an autoregression whose ``A(1) = 1 - sum a_i`` is within ``UNIT_ROOT_GAP`` of a random walk's 0.
UNIT_ROOT_T = -3.43
UNIT_ROOT_GAP = 0.01
#: General records with coloured errors (:func:`_holdout`): the whitened search's model and the output-error
#: one are each refitted on the first part of every record, all but ``HOLDOUT_SHARE``, and simulated on the
#: rest from its estimated initial state; the whitened one is kept where it simulates that rest better by more
#: than ``HOLDOUT_MARGIN`` fit points (min over outputs), or as well within that with fewer states.
HOLDOUT_SHARE = 1 / 3
HOLDOUT_MARGIN = 2.0
#: ... but only where the first part gives each fit at least this many residuals per parameter: fitted on
#: fewer, the refits scatter by more than the two structures differ, and BIC, which chose the whitened
#: candidate, decides.
HOLDOUT_RESIDUALS = 10.0


@dataclass(frozen=True)
class IdentifyOptions:
    """How :func:`identify` works: one set of options for the library, the CLI and the fleet.

    Attributes
    ----------
    method : {"auto", "step", "impulse", "okid", "era-dc"}
        ``"auto"`` recognises each record's test kind (general records go to OKID);
        ``"step"`` / ``"impulse"`` insist on it and refuse records of another kind;
        ``"okid"`` takes every record as general; ``"era-dc"`` realizes step or impulse
        tests by ERA with data correlations.
    order : int or "auto"
        Model order, or automatic from the Hankel singular values (and, on noisy data,
        the likelihood of the orders just above the noise floor).
    rows, cols : int, optional
        Hankel block rows and columns (default: from the data).
    svd : {"auto", "dense", "randomized"}
        The Hankel SVD engine (:func:`~erakit.hankel.hankel_svd`).
    max_order : int, optional
        Largest order the automatic choice may take (and the channel search's state budget).
    refine : bool
        Refine the ERA model by maximum likelihood on noisy data (default); noise-free
        data skip it (ERA is exact).
    dead_times : bool
        Estimate input and output dead times (default: from step or pulse tests, or from
        OKID's Markov parameters of general records) and carry them in the model instead of
        spending states on them; on noisy data each one is then settled by likelihood
        among its neighbours.
    structure : {"auto", "shared", "channels"}
        Which model class the refinement fits. ``"shared"``: every mode may drive every
        channel (ERA's realization, refined). ``"channels"``: every channel (output,
        input) gets poles of its own, a transfer-function matrix in state-space form
        (:func:`~erakit.refine.channel_model`), each channel's order grown by BIC.
        ``"auto"`` (default; with an automatic order and refinement, 2 to
        ``policy.max_channels`` channels): both, and the better BIC wins. Either way the
        dead times are settled on the shared-mode model first.
    detrend : {"auto", "constant", "linear"}
        What of a record's level is not the model's: ``"constant"``, an offset per record and
        output (the operating point, always estimated with the model); ``"linear"``, also a drift
        per record and output (a plant that drifts while tested); ``"auto"`` (default): on general
        records, the drift where it lowers BIC without a mode as slow as the record or slow modes the
        records leave undetermined (they would cancel the drift within the records and run wild
        outside them), else constant; the summary says which.
    noise_model : {"auto", "none", "innovations"}
        What the noise is taken to be on general records. ``"none"``: white measurement noise (an
        output-error fit, maximum likelihood for that). ``"innovations"``: the innovations form
        ``x+ = A x + B u + K e, y = C x + D u + e``, the plant fitted with its noise model by prediction
        error (consistent with coloured disturbances and with a loop closed; where the records look
        taken in closed loop, its order is scanned by prediction error); the model carries ``K``.
        ``"auto"`` (default): that where the records look taken in closed loop (output error is
        biased there) and BIC prefers it; on open-loop records the
        output-error plant (consistent, it simulates best) with its own noise model beside it (the
        gain ``K`` fitted with the plant held) where that lowers BIC. Step and impulse tests keep the
        output-error plant; with ``"auto"``, where its errors are correlated (or the tests were fitted
        differenced), with an autoregression of each output's noise where BIC prefers it (the model's
        provenance then has ``noise_autoregression``).
    policy : SearchPolicy
        Budgets and margins of the model-selection searches (:mod:`erakit.search`).

    Examples
    --------
    >>> from erakit.identify import IdentifyOptions
    >>> IdentifyOptions(order=4).replace(structure="shared").structure
    'shared'
    """

    method: Method = "auto"
    order: int | Literal["auto"] = "auto"
    rows: int | None = None
    cols: int | None = None
    svd: SvdMethod = "auto"
    max_order: int | None = None
    refine: bool = True
    dead_times: bool = True
    structure: Structure = "auto"
    detrend: Detrend = "auto"
    noise_model: NoiseModel = "auto"
    policy: SearchPolicy = field(default_factory=SearchPolicy)

    def __post_init__(self) -> None:
        check_choice(self.method, "method", METHODS)
        check_choice(self.structure, "structure", STRUCTURES)
        check_choice(self.svd, "svd", SVD_METHODS)
        check_choice(self.detrend, "detrend", DETRENDS)
        check_choice(self.noise_model, "noise_model", NOISE_MODELS)
        if self.order != "auto":
            try:
                object.__setattr__(self, "order", check_int(self.order, "order", minimum=1))
            except ParameterError:
                raise ParameterError(f"order must be a positive integer or 'auto'; got {self.order!r}") from None
        for name in ("rows", "cols", "max_order"):
            object.__setattr__(self, name, check_int(getattr(self, name), name, minimum=1, allow_none=True))
        for name in ("refine", "dead_times"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ParameterError(f"{name} must be True or False; got {getattr(self, name)!r}")
        if not isinstance(self.policy, SearchPolicy):
            raise ParameterError(f"policy must be a SearchPolicy; got {self.policy!r}")

    @classmethod
    def of(cls, options: IdentifyOptions | Mapping[str, Any] | None) -> IdentifyOptions:
        """``options`` as options: the defaults for None, the defaults with a mapping's entries
        (e.g. ``{"refine": False}``), or the options themselves."""
        if isinstance(options, cls):
            return options
        if options is None or isinstance(options, Mapping):
            return cls().replace(**dict(options or {}))
        raise ParameterError(f"options must be IdentifyOptions or a mapping of them; got {options!r}")

    def replace(self, **changes: Any) -> IdentifyOptions:
        """These options with some changed; an unknown name is a :class:`ParameterError` that lists the options."""
        names = [f.name for f in fields(self)]
        unknown = sorted(set(changes) - set(names))
        if unknown:
            raise ParameterError(f"unknown identify option(s) {', '.join(map(repr, unknown))}; the options are "
                                 f"{', '.join(names)}")
        return replace(self, **changes)


@dataclass(frozen=True, eq=False)
class Identification:
    """Everything an identification produced.

    Attributes
    ----------
    model : StateSpaceModel
        The identified discrete model (deviation variables about ``u0``/``y0``).
    era : EraResult
        Singular values, order choice, Hankel size and SVD details.
    markov : MarkovEstimate
        The Markov parameters ERA was given.
    experiments : tuple of Experiment
    tests : tuple of TestInfo
        The recognised test of each experiment.
    fits : ndarray, shape (n_experiments, p)
        Simulation fit in percent of the model on each experiment.
    method : str
        The path taken (``"step"``, ``"impulse"`` or ``"step+impulse"``).
    warnings : tuple of str
        Things a user should know about the data or the model.
    refinement : Refinement or None
        The maximum-likelihood refinement, with the uncertainty, if one was made.
    residuals : ResidualTests or None
        Whiteness and input cross-correlation of the residuals on the records used.
    validation : tuple of (Experiment, TestInfo, fits)
        Held-out records and the model's fit per output on each.
    observer_gain : ndarray, shape (n, p), or None
        For the OKID path: the identified observer gain ``G`` (``A + G C`` is the
        observer; ``-G`` is the Kalman-type predictor gain for the model).
    options : IdentifyOptions
        The options it ran with.
    """

    model: StateSpaceModel
    era: EraResult
    markov: MarkovEstimate
    experiments: tuple[Experiment, ...]
    tests: tuple[TestInfo, ...]
    fits: NDArray[np.float64]
    method: str
    warnings: tuple[str, ...]
    refinement: Refinement | None = None
    residuals: ResidualTests | None = None
    validation: tuple[tuple[Experiment, TestInfo, NDArray[np.float64]], ...] = ()
    observer_gain: NDArray[np.float64] | None = None
    options: IdentifyOptions = field(default_factory=IdentifyOptions)

    def simulated(self, k: int) -> NDArray[np.float64]:
        """The model's outputs (N, p) on record ``k`` it was built from, as ``fits`` scores them."""
        return _record_simulation(self.model, self.experiments[k], self.tests[k], self.refinement, k)

    def held_out_simulated(self, k: int) -> NDArray[np.float64]:
        """The model's outputs (N, p) on held-out record ``k``, as ``validation`` scores them."""
        e, vi, _ = self.validation[k]
        return _held_out_simulation(self.model, e, vi)

    def summary(self) -> str:
        """A plain-text summary: tests, order and why, modes, fits."""
        lines = [f"erakit {__version__}: {self.method} identification, {len(self.experiments)} experiment(s)"]
        for e, t in zip(self.experiments, self.tests):
            lines.append(f"  {e.source}: {t.describe(e, notes=True)}")
        lines.append(f"Hankel {self.era.rows} x {self.era.cols} blocks, SVD {self.era.svd_method}")
        lines.append(f"order {self.era.order.order}: {self.era.order.reason}")
        if "operating_point" in self.model.provenance:
            lines.append(f"operating point: {self.model.provenance['operating_point']}")
        m = self.model
        if m.has_delays:
            said = [f"{n} {v:g} s" for n, v in zip((*m.outputs, *m.inputs), (*m.output_delay_s, *m.input_delay_s)) if v]
            lines.append(f"dead times (the model carries them, no states spent): {', '.join(said)}")
        if self.model.noise_gain is not None:
            std = np.sqrt(np.diag(self.model.innovations_covariance))
            how = ("fitted with the plant by prediction error" if self.refinement is not None
                   and self.refinement.criterion == "prediction-error" else
                   "its gain K fitted by prediction error for the output-error plant")
            lines.append(f"noise model: innovations form x+ = A x + B u + K e, y = C x + D u + e, {how}; "
                         "innovations std " + ", ".join(f"{n} {v:.4g}" for n, v in zip(self.model.outputs, std)))
        if "noise_autoregression" in self.model.provenance and self.refinement is not None:
            lines.append(f"noise model: {self.model.provenance['noise_model']}; innovations std "
                         + ", ".join(f"{n} {v:.4g}" for n, v in zip(self.model.outputs, self.refinement.noise_std)))
        lines.append(str(self.model.modes()))
        unc = self.model.uncertainty
        chans = unc.get("time_constant_channels") or []
        if any(chans):
            by: dict[str, list[str]] = {}
            for c, t, h in zip(chans, unc["time_constants_s"], unc["time_constants_ci95_s"]):
                by.setdefault(c or "all channels", []).append(f"{t:.4g} +- {h:.2g} s")
            lines.append("time constants by channel (95 % intervals): "
                         + "; ".join(f"{c}: {', '.join(v)}" for c, v in sorted(by.items())))
        for e, f in zip(self.experiments, self.fits):
            fits = ", ".join(f"{n} {v:.2f} %" for n, v in zip(self.model.outputs, f))
            lines.append(f"fit on {e.source}: {fits}")
        for e, _, f in self.validation:
            fits = ", ".join(f"{n} {v:.2f} %" for n, v in zip(self.model.outputs, f))
            lines.append(f"validation on {e.source}: {fits}")
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


    def _repr_html_(self) -> str:
        """The notebook summary: what the report shows, in brief (records, order and why, the
        Hankel singular values, modes, fits, warnings)."""
        from ._html import block, hsv_svg, lines, model_parts, section, table

        recs = [f"{e.source}: {t.describe(e, notes=True)}" for e, t in zip(self.experiments, self.tests)]
        parts = [section("Records", lines(recs)),
                 section(f"Order {self.era.order.order}", lines([self.era.order.reason])),
                 hsv_svg(self.era.singular_values, self.era.order.order)]
        parts += model_parts(self.model)
        names = list(self.model.outputs)
        rows = [[f"fit on {e.source}", *(f"{v:.2f} %" for v in f)] for e, f in zip(self.experiments, self.fits)]
        rows += [[f"validation on {e.source}", *(f"{v:.2f} %" for v in f)] for e, _, f in self.validation]
        parts.append(section("Fits (simulation, initial state estimated where a record needs it)",
                                   table(["", *names], rows)))
        if self.warnings:
            parts.append(section("Warnings", lines(self.warnings, warn=True)))
        return block(f"erakit {__version__}: {self.method} identification, {self.model.n_states} states", parts)


@functools.cache
def _blas_threads() -> ThreadpoolController:
    """The BLAS libraries loaded, found once: a fresh search costs 2 ms at every identification (a fleet
    runs thousands), and numpy's and scipy's are loaded with erakit."""
    return ThreadpoolController()


def identify(experiments: Experiment | Sequence[Experiment],
             options: IdentifyOptions | Mapping[str, Any] | None = None, *,
             validate: Sequence[Experiment] = (), provenance: Mapping[str, Any] | None = None,
             **changes: Any) -> Identification:
    """Identify a MIMO state-space model from step, impulse or general records.

    Parameters
    ----------
    experiments : Experiment or sequence of Experiment
        The records (one test per input, or several: repeated tests of an input are
        averaged by least squares; or general records of any excitation). All records
        share dt and signal names.
    options : IdentifyOptions or mapping, optional
        How to identify (default: every option automatic; a mapping names options).
    validate : sequence of Experiment
        Held-out records (any excitation, same signals and dt): the model is scored
        on them, not fitted to them.
    provenance : mapping, optional
        Extra provenance entries (e.g. the input files).
    **changes
        Options by name (the fields of :class:`IdentifyOptions`, e.g. ``order=6``),
        applied on top of ``options``.

    Returns
    -------
    Identification

    Raises
    ------
    ExcitationError
        A record that is neither a step nor a pulse on one input (with the
        supported test kinds named), or an input no test moves.
    DataError
        Records with different dt or signal names.
    ParameterError
        An unknown or invalid option.

    Examples
    --------
    >>> from erakit import identify
    >>> from erakit.benchmark import simulate_step_tests
    >>> ident = identify(simulate_step_tests())
    >>> ident.model.n_states, ident.method
    (6, 'step')
    """
    opts = IdentifyOptions.of(options).replace(**changes)
    # BLAS threads only contend on erakit's matrices (small, or FFT-structured where they are large:
    # the randomized Hankel SVD), with each other and with the cores a fleet's workers share; measured
    # by benchmarks/threads.py
    with _blas_threads().limit(limits=1, user_api="blas"), \
            np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        try:
            ident = _identify(experiments, opts, validate, provenance)
        except np.linalg.LinAlgError as exc:  # numpy's and scipy's alike
            raise DataError(f"the identification's linear algebra failed ({exc}): the records hold a signal "
                            "that is constant, or values near the floating-point limit (1e308), or too few samples "
                            "for the order; check the records (or give --order / order= a smaller value)") from None
    if not (np.all(np.isfinite(ident.model.A)) and np.all(np.isfinite(ident.model.B))
            and np.all(np.isfinite(ident.model.C)) and np.all(np.isfinite(ident.model.D))):
        raise DataError("the identified model has non-finite entries: the records' values overflow the "
                        "arithmetic (values near 1e308?); rescale the signals (e.g. other units) and try again")
    return ident


def _identify(experiments: Experiment | Sequence[Experiment], opts: IdentifyOptions, validate: Sequence[Experiment],
              provenance: Mapping[str, Any] | None) -> Identification:
    """:func:`identify` with its options resolved."""
    stage("reading the tests")
    records = _recognise(experiments, opts.method)
    general = opts.method == "okid" or (opts.method == "auto" and any(i.kind == "general" for i in records.tests))
    # inputs that follow the past outputs: a loop was closed (the noise model's search is then wider)
    feedback = feedback_inputs(records)
    closed = bool(feedback) if general else False
    est, okid_est, records = _markov(records, general, opts.detrend)
    prov: dict[str, Any] = {"erakit_version": __version__, "markov": est.method,
                            "input_files": [e.source for e in records.experiments], **(provenance or {})}
    all_steps = not general and all(i.kind == "step" for i in records.tests)
    est_raw = est
    din, dout = np.zeros(est.h.shape[2], dtype=np.int64), np.zeros(est.h.shape[1], dtype=np.int64)
    if opts.dead_times:
        stage("dead times")
        est, din, dout = _dead_times(est, records, okid_est)
    real = Realizations.first_of(est, est_raw, records, okid_est, opts, prov, (din, dout))
    res, refinement, notes = real.first, None, []
    if opts.refine and not real.noise_free:
        # a general record may start anywhere: where one does not start at rest, every record's initial
        # state is estimated with its offsets
        problem = FitProblem(records, "raw" if general else fit_domain(est.h, records.tests), est_raw.h,
                             initial_states=general and not all(i.at_rest for i in records.tests),
                             trend=opts.detrend == "linear", slowest_mode=opts.policy.slowest_mode if general else None)
        # pulse tests and general records: the dead times their Markov parameters show are settled by
        # likelihood (where they show none, the walk's fits are not spent)
        walk = opts.dead_times and (all_steps or bool(din.any() or dout.any()))
        res, refinement, notes = _refined(problem, real, opts, general=general, search_delays=walk, closed=closed)
    model = refinement.model if refinement is not None else res.model
    stage("fits and residual tests")
    fits = np.array([measured_fit(e, _record_simulation(model, e, i, refinement, k))
                     for k, (e, i) in enumerate(records)])
    # the residuals of the fit: each record from its fitted level, and from its estimated state where the
    # fit estimated one (as the fits above)
    ref = refinement
    resid = residual_tests(model, records.applied().experiments,
                           [(i.u0, ref.y0[k] if ref is not None else i.y0) for k, i in enumerate(records.tests)],
                           domain=ref.domain if ref is not None else "raw",
                           whitening=ref.whitening if ref is not None else None,
                           initial_state=["estimate" if s else "zero" for s in ref.states_estimated]
                           if ref is not None else "zero")
    held = tuple(_validation(model, e) for e in validate)
    warnings = tuple(identification_warnings(model, res, est_raw, records, resid, fits, feedback,
                                             opts.policy.slowest_mode) + notes)
    gain = _observer_gain(model, okid_est) if okid_est is not None and model.n_states else None
    return Identification(model, res, est, records.experiments, records.tests, fits, est.method, warnings,
                          refinement, resid, held, gain, opts)


# ------------------------------------------------------------------ stages
def _recognise(experiments: Experiment | Sequence[Experiment], method: str) -> Records:
    """The records with their tests, checked against the method asked for."""
    exps = [experiments] if isinstance(experiments, Experiment) else list(experiments)
    if not exps:
        raise DataError("no experiment given")
    records = Records.analyze(exps)
    for e, info in records:
        if method in ("step", "impulse") and info.kind != method:
            raise ExcitationError(f"{e.source} is a{'n' if info.kind == 'impulse' else ''} {info.kind} test "
                                  f"({info.describe(e)}) but method={method!r} was asked for; use "
                                  "method='auto' or give only records of that kind")
        if method == "era-dc" and info.kind == "general":
            raise ExcitationError(f"{e.source}: {info.describe(e)}; ERA/DC needs step or impulse tests (one input "
                                  "moving once per record); use method='okid' or 'auto' for general records")
    return records


def _markov(records: Records, general: bool, detrend: str) -> tuple[MarkovEstimate, OkidEstimate | None, Records]:
    """The Markov parameters: by OKID from general records (whose operating points, and with
    ``detrend="linear"`` their drifts, the regression estimates), else from the step and impulse tests."""
    if general:
        stage("OKID (Markov parameters of the records)")
        ok = okid(records.experiments, records.tests, trend=detrend == "linear")
        return ok.markov, ok, records.with_tests([t for _, t in ok.markov.tests])
    stage("Markov parameters")
    return markov_from_experiments(records.experiments, records.tests), None, records


def _dead_times(est: MarkovEstimate, records: Records, okid_est: OkidEstimate | None = None) -> tuple[
        MarkovEstimate, NDArray[np.int64], NDArray[np.int64]]:
    """The dead times of the step or pulse tests (or of OKID's Markov parameters ``okid_est`` of general
    records), and the Markov parameters without them (ERA then spends no states on them; the model carries
    them)."""
    found = estimate_dead_times(okid_est if okid_est is not None else est, records.experiments)
    din, dout = found.input_delay, found.output_delay
    if din.any() or dout.any():
        h = remove_dead_times(est.h, din, dout)
        # OKID's Markov parameters carry no sample noise (ERA sizes their Hankel matrix by extent)
        est = replace(est, h=h, noise_std=est.noise_std if okid_est is not None else markov_noise_std(h))
    return est, din, dout


class Realizations:
    """ERA realizations of one Markov estimate at any order, sharing one Hankel SVD.

    ``first`` is the first realization (order from the data or the options), with the dead
    times and, for ``method="era-dc"``, the ERA/DC model; :meth:`at` realizes another order
    on the same Hankel matrix (the order scan). ``noise_free``: ERA's spectrum shows data
    without noise, so its realization is exact and is not refined.
    """

    def __init__(self, est: MarkovEstimate, first: EraResult, *, options: IdentifyOptions, provenance: dict,
                 delays: tuple[NDArray[np.int64], NDArray[np.int64]], cache: SvdCache,
                 deficit: NDArray[np.float64] | None = None,
                 undelayed: Callable[[], Realizations] | None = None) -> None:
        self._est, self._raw_first, self._options, self._prov = est, first, options, provenance
        self._delays, self._cache, self._deficit = delays, cache, deficit
        self._undelayed, self._undelayed_made = undelayed, None
        self.noise_free = deficit is None and first.order.noise_free
        self.first = self._finish(first)

    def undelayed(self) -> Realizations | None:
        """The same records' realizations without dead times (made once, when first asked for), or None
        where these have none."""
        if self._undelayed is not None and self._undelayed_made is None:
            self._undelayed_made = self._undelayed()
        return self._undelayed_made

    @classmethod
    def first_of(cls, est: MarkovEstimate, est_raw: MarkovEstimate, records: Records, okid_est: OkidEstimate | None,
                 options: IdentifyOptions, provenance: dict,
                 delays: tuple[NDArray[np.int64], NDArray[np.int64]]) -> Realizations:
        """The first realization of ``est`` (dead times removed; ``est_raw`` with them)."""
        cache = SvdCache()
        o = options
        zero = (np.zeros_like(delays[0]), np.zeros_like(delays[1]))
        undelayed = None if not (np.any(delays[0]) or np.any(delays[1])) else \
            (lambda: cls.first_of(est_raw, est_raw, records, okid_est, options, provenance, zero))
        if okid_est is not None:
            return cls(est, _first_general(est, records, okid_est, o, provenance, cache), options=o,
                       provenance=provenance, delays=delays, cache=cache)
        kw = dict(order=o.order, svd=o.svd, max_order=o.max_order, provenance=provenance, svd_cache=cache)
        all_steps = all(i.kind == "step" for i in records.tests)
        if o.refine and o.rows is None and o.cols is None and all_steps and noise_domain(est.h) == "raw":
            # noise on the measured outputs: differencing amplifies it, so ERA starts from the step
            # deficit; the differenced record's ERA is only asked whether the data are noise-free
            deficit = remove_dead_times(step_deficit(est_raw, records.experiments), *delays)
            first = era_step_deficit(est, deficit, **kw)
            plain = None if not first.order.noise_free else era(est, rows=o.rows, cols=o.cols, **kw)
            if plain is None or not plain.order.noise_free:
                return cls(est, first, options=o, provenance=provenance, delays=delays, cache=cache, deficit=deficit,
                           undelayed=undelayed)
        else:
            plain = era(est, rows=o.rows, cols=o.cols, **kw)
        return cls(est, plain, options=o, provenance=provenance, delays=delays, cache=cache, undelayed=undelayed)

    def at(self, n: int) -> EraResult:
        """ERA's realization of order ``n`` (the first one where that is its order)."""
        first, o = self._raw_first, self._options
        if n == first.order.order:
            r = first
        elif self._deficit is not None:
            r = era_step_deficit(self._est, self._deficit, order=n, svd=o.svd, max_order=o.max_order,
                                 provenance=self._prov, svd_cache=self._cache)
        else:
            r = era(self._est, order=n, rows=first.rows, cols=first.cols, svd=o.svd, provenance=self._prov,
                    svd_cache=self._cache)
        return self._finish(r)

    def _finish(self, r: EraResult) -> EraResult:
        if self._options.method == "era-dc":
            r = replace(r, model=era_dc(self._est, r.order.order, r.rows, r.cols, provenance=r.model.provenance))
        din, dout = self._delays
        dt = self._est.dt
        return replace(r, model=r.model.replace(input_delay_s=din * dt, output_delay_s=dout * dt))


def _first_general(est: MarkovEstimate, records: Records, okid_est: OkidEstimate, o: IdentifyOptions,
                   provenance: dict, cache: SvdCache) -> EraResult:
    """ERA of OKID's Markov parameters. They carry no sample noise to measure a floor on: the
    Hankel matrix is sized by the response's extent, and on noisy records the order scan
    starts at 1 and climbs while BIC falls; noise-free records show the order (a cliff)."""
    rows, cols = o.rows, o.cols
    if rows is None or cols is None:
        r_def = _extent(est.h) // 2
        rows, cols = rows or r_def, cols or r_def
    y_scale = max(float(np.max(np.std(np.vstack([e.y for e in records.experiments]), axis=0))), 1e-300)
    exact = float(okid_est.residual_std.max()) < OKID_EXACT * y_scale
    kw = dict(rows=rows, cols=cols, svd=o.svd, max_order=o.max_order, provenance=provenance, svd_cache=cache)
    try:
        first = era(est, order=o.order if (exact or o.order != "auto") else 1, **kw)
    except RealizationError:
        if o.order == "auto" or not o.refine:
            raise
        # a given order above what ERA realizes (OKID's Markov parameters from l lags have rank at most
        # l x outputs, whatever the plant's order): its largest realization starts the refinement, which
        # grows it to the order given (search.scan_orders)
        for k in range(int(o.order) - 1, 0, -1):
            try:
                first = era(est, order=k, **kw)
                break
            except RealizationError:
                continue
        else:
            raise
        first = replace(first, order=replace(first.order, order=int(o.order), reason=(
            f"order {o.order} given; ERA realizes at most {k} states from OKID's Markov parameters (observer "
            f"order {okid_est.observer_order}), the refinement grows the rest a mode at a time")))
    if o.order == "auto" and not exact:
        first = replace(first, order=replace(first.order, rule="bic", reason=(
            f"OKID (observer order {okid_est.observer_order}) Markov parameters realized by ERA")))
    return first


def _select(problem: FitProblem, real: Realizations, o: IdentifyOptions, *, general: bool,
            search_delays: bool, undelay: bool = False, inherited: bool = False
            ) -> tuple[EraResult, Refinement | None, list[str]]:
    """The searches (orders, dead times, structure), then the final fit with its covariance.

    ``undelay`` (step and pulse tests, the first search of an identification): where the first scan had
    dead times, the orders are scanned once more without them (``real.undelayed()``), the winner walked
    from zero, and the lower BIC kept; not where the likelihood locates every dead time the walk kept to the
    sample (:func:`~erakit.search.dead_times_located`). On step and pulse tests a fast mode beside the dead
    times is tried as a sample of dead time (:func:`~erakit.search.fold_fast_mode`). ``inherited``: the
    structure in ``o`` is an earlier search's choice, not the user's (the summary says so). Returns the
    realization of the chosen order, the refinement (None where none improved on ERA) and notes for the
    warnings.
    """
    policy = o.policy
    # pairs grown where the residuals are free decays (impulse tests): under steps and operating
    # inputs their spectral peaks carry the disturbances too (see scan_orders)
    free_decays = all(i.kind == "impulse" for i in problem.records.tests)
    scan = scan_orders(problem, real.first, real.at, auto=o.order == "auto", climb=general, pairs=free_decays,
                       policy=policy)
    if scan.refinement is None:
        return real.first, None, [scan.reason]
    res, ref = scan.realization, scan.refinement
    # the weights of the final fit: the selected fit's residual std, estimated afresh (None) where
    # the dead-time walk ends on a screening fit weighed for the dead times it started from
    weights: NDArray[np.float64] | None = ref.weights
    moved = False
    if search_delays:
        stage("dead times by likelihood", "evaluations")
        walk = walk_dead_times(problem, ref, policy=policy)
        ref, moved = walk.refinement, walk.changed
        weights = None if moved else weights
        # a slow start (several lags, a lightly damped pair) reads as a dead time, and a state more fits it:
        # the walk compares dead times at one order and cannot leave that pairing (nor, where it walked them
        # to zero, the order chosen with them). Wherever the scan had dead times, the orders are scanned once
        # more without them, the lower BIC kept; not where the likelihood locates every dead time to the sample
        # (a kink, not a slow start: no such scan was seen to win, and it costs as much as the first scan)
        undelayed = real.undelayed() if undelay and not general and (ref.model.has_delays or
                                                                      real.first.model.has_delays) \
            and not dead_times_located(problem, ref, policy=policy, known=walk.neighbours) else None
        if undelayed is not None:
            stage("orders without dead times", "evaluations")
            plain = scan_orders(problem, undelayed.first, undelayed.at, auto=o.order == "auto", climb=False,
                                pairs=free_decays, beat=ref.bic(), policy=policy)
            cand, walked = plain.refinement, False
            if cand is not None and (cand.bic() < ref.bic() or cand.model.n_states < ref.model.n_states):
                # at the order the records take without dead times a true one may still stand (a slow plant
                # behind a dead time: at the walk's order a state had absorbed part of it): walked from zero
                walk = walk_dead_times(problem, cand, policy=policy)
                cand, walked = walk.refinement, walk.changed
            if cand is not None and cand.bic() < ref.bic():
                res, ref, moved, weights = plain.realization, cand, walked, None if walked else cand.weights
        # a fast mode beside a test's dead times may be a sample of dead time the estimate missed (not on
        # operating records: there the process plants of benchmarks/process_dead_times.py validated worse
        # with it, 88.1 % against 88.9 % at worst)
        fold = fold_fast_mode(problem, ref, policy=policy) if not general else None
        if fold is not None and fold.changed:
            reason = f"{res.order.reason}; {fold.reason}"
            res = replace(res, order=replace(res.order, order=fold.refinement.model.n_states, rule="bic",
                                             reason=reason))
            ref, moved, weights = fold.refinement, True, None
    n_ch = ref.model.n_outputs * ref.model.n_inputs
    if o.structure == "channels" or (o.structure == "auto" and o.order == "auto" and 1 < n_ch <= policy.max_channels):
        if moved:  # the walk's screening fit, converged, to compare BICs fairly
            ref = problem.fit(ref.model, budget=policy.fit_budget, warm=True)
            weights = ref.weights
        stage("per-channel models (transfer-function matrix)", "evaluations")
        comp = compete_channels(problem, ref, forced=o.structure == "channels", recheck_delays=search_delays,
                                max_states=o.max_order, policy=policy,
                                forced_why="as the white-noise search chose" if inherited else "asked for")
        if comp.changed:
            reason = f"{res.order.reason}; {comp.reason}"
            res = replace(res, order=replace(res.order, order=comp.refinement.model.n_states, rule="bic",
                                             reason=reason))
            ref = replace(comp.refinement, model=comp.refinement.model.replace(provenance={
                **comp.refinement.model.provenance, "order_rule": "bic", "order_reason": reason}))
            weights = ref.weights
    # the searches compare fits without their covariances: the chosen one is fitted once more
    # with it (a warm start, a few evaluations)
    final = problem.weighted(weights).fit(ref.model, budget=policy.fit_budget, covariance=True, warm=True)
    if problem.unresolved(final) and not problem.unresolved(ref):
        # the polish ran a mode into the slowness bound (the likelihood is flat towards a drift there):
        # the selected fit stays, with its covariance where it is
        final = problem.weighted(weights).fit(ref.model, budget=1, covariance=True, warm=True)
    return res, replace(final, model=final.model.replace(uncertainty=final.uncertainty())), []


def _record_simulation(model: StateSpaceModel, e: Experiment, i: TestInfo, ref: Refinement | None,
                       k: int) -> NDArray[np.float64]:
    """The model's outputs on record ``k`` it was built from: from rest at its fitted operating point,
    or, where the fit estimated its initial state, from that state (least squares, as :func:`compare`)."""
    y0 = ref.y0[k] if ref is not None else i.y0
    e = Records((e,), (i,)).applied().experiments[0]     # what the fit took as the inputs
    if ref is not None and ref.states_estimated[k]:
        return compare(model.replace(u0=i.u0, y0=y0), e).simulated
    return model.simulate(e.u - i.u0, deviation=True) + y0


def _refined(problem: FitProblem, real: Realizations, o: IdentifyOptions, *, general: bool,
             search_delays: bool, closed: bool = False) -> tuple[EraResult, Refinement | None, list[str]]:
    """The searches on ``problem`` (:func:`_select`); on general records at rest also with their initial
    states estimated (a nonlinear plant may be better linearized about where the fit puts it), the
    lower BIC kept; with ``detrend="auto"`` the chosen fit once more with a drift per record, kept where
    BIC prefers it (and where it explains ``DRIFT_REDO`` of the residual variance, the search redone with
    it); coloured errors get a noise autoregression and the searches redone with it (:func:`_whitened`;
    on general records open-loop only, kept where the records' left-out part agrees, :func:`_holdout`); on
    general records the noise model (:func:`~erakit.search.fit_noise_model`, the plant refitted with it
    where ``closed`` or asked for). The model's provenance says what of the records' levels was estimated.

    The drift is weighed on the chosen model rather than searched for from the start: on measured
    records with coloured disturbances, searches with every extra freedom pick what the white-noise
    likelihood overrates (the shared DaISy records validate far worse that way).
    """
    res, ref, notes = _select(problem, real, o, general=general, search_delays=search_delays, undelay=True)
    if not general and ref is not None and not ref.model.has_delays and real.undelayed() is not None:
        real = real.undelayed()     # the tests' dead times did not stand: the searches below start without
    chosen = problem
    alts = []
    if general and not problem.initial_states and ref is not None:
        alts.append(replace(problem, initial_states=True))
    elif not general and ref is not None and (any(problem.records.rests_moving)
                                              or _slower_than(ref.model, problem.records)):
        # a step or pulse test whose rest period moves, or whose fit needs a mode slower than a third of the
        # record (what a drift looks like to a model without one): the plant was still settling (its initial
        # state) or a sensor drifts (a drift per record); each is searched
        raw = replace(problem, domain="raw")
        # a drift only where one may be chosen: detrend="constant" is the user's word that the records do not drift
        alts += [replace(raw, initial_states=True)] + ([replace(raw, trend=True)] if o.detrend != "constant" else [])
    # on tests, a slow mode the records leave within a factor of 3 at best (a 95 % interval wider than half
    # its time constant) is what a drift or an unsettled start looks like to a model without them: where an
    # alternative explains the records without one, it is preferred; else BIC decides
    spread = None if general else 0.5

    def rank(r: Refinement, p: FitProblem) -> tuple[bool, float]:
        return (spread is not None and _undetermined_slow(r, p, spread=spread)), r.bic()

    for alt in alts:
        a_res, a_ref, a_notes = _select(alt, real, o, general=general, search_delays=search_delays)
        if a_ref is not None and rank(a_ref, alt) < rank(ref, chosen):
            res, ref, notes, chosen = a_res, a_ref, a_notes, alt
    if ref is None:
        return res, ref, notes
    white_note = ""
    if not general and o.noise_model != "none":
        # after the records' own levels (an unsettled start, a drift): what they leave coloured is noise
        res, ref, notes, chosen = _whitened(chosen, real, o, (res, ref, notes), search_delays)
        white_note = notes.pop() if chosen.whitening is not None else ""
    note = ""
    if not general and alts:
        note = ("; a rest period moves or the fit from rest needs a mode slower than a third of the record: "
                "fits with each record's initial state and with a drift per record competed")
    drift_share = 0.0
    undrifted = None        # the fit before a drift was taken: the noise model may explain what it did
    if o.detrend == "auto" and general and not chosen.trend:
        drifting = replace(chosen, trend=True)
        drift = drifting.weighted(ref.weights).fit(ref.model, budget=o.policy.fit_budget, covariance=True,
                                                   warm=True)
        # a drift that only pays with a mode as slow as itself (the two cancel), or with slow modes the
        # records cannot determine (their intervals unbounded: they cancel each other and the drift,
        # and the model is wild outside the records), is not the record's
        if drift.bic() < ref.bic() and not drifting.unresolved(drift) and not _undetermined_slow(drift, drifting):
            note = f": BIC {drift.bic():.1f} against {ref.bic():.1f} without the drift"
            # the share of the residual variance the drift explains (BIC per residual is log SSE)
            share = drift_share = 1 - np.exp(-(ref.bic() - drift.bic()) / ref.n_residuals)
            undrifted = (res, ref, notes, chosen, note)
            ref, chosen = replace(drift, model=drift.model.replace(uncertainty=drift.uncertainty())), drifting
            if share >= DRIFT_REDO:
                # the drift was the records' largest unexplained part, and the search spent modes on it:
                # it is searched again with the drift, the lower BIC kept
                d_res, d_ref, d_notes = _select(drifting, real, o, general=True, search_delays=search_delays)
                if d_ref is not None and d_ref.bic() < ref.bic() and not drifting.unresolved(d_ref) \
                        and not _undetermined_slow(d_ref, drifting):
                    res, ref, notes = d_res, d_ref, d_notes
                    note += f"; the search redone with it (the drift explains {100 * share:.0f} % of the residual " \
                            f"variance): BIC {ref.bic():.1f}"
    if general and o.noise_model != "none" and not closed:
        # operating records, after their levels and drifts: what they leave coloured may be noise; but a
        # plant's misfit (a nonlinearity, a drifting gain) is coloured too, and whitening forgives what
        # simulation then shows: the records' own last part decides
        plain = (res, ref, notes, chosen)
        # a drift the white-noise fit chose on weak evidence (less than DRIFT_REDO of its residual variance:
        # its BIC counts every correlated sample) is left to the autoregression, which takes slow
        # disturbances as noise; one asked for, or that dominated the residuals, stays
        base = replace(chosen, trend=chosen.trend and (o.detrend == "linear" or drift_share >= DRIFT_REDO))
        res, ref, notes, chosen = _whitened(base, real, o, (res, ref, notes), search_delays, general=True)
        if chosen.whitening is not None:
            better, white_note = _holdout(plain[3], plain[1], chosen, ref, o.policy, notes.pop())
            if not better:
                res, ref, notes, chosen = plain
            elif plain[3].trend and not chosen.trend:
                note = f"; the drift the white-noise fit took ({note.lstrip(': ')}) is the noise model's"
    if general and o.noise_model != "none" and chosen.domain == "raw":
        # open loop: the output-error plant (consistent, it simulates best) gains its own noise model;
        # closed loop or asked for: the plant is fitted with it by prediction error, and where the loop
        # was closed its order and channels are searched again by prediction error
        forced = o.noise_model == "innovations"
        plant = forced or closed

        def with_noise(chosen: FitProblem, ref: Refinement) -> tuple[Selected, Refinement | None]:
            # ERA's realizations of other orders, at the dead times the likelihood settled (not the estimate's)
            delays = dict(input_delay_s=ref.model.input_delay_s, output_delay_s=ref.model.output_delay_s)
            noise = fit_noise_model(chosen, ref, closed_loop=closed, forced=forced, policy=o.policy,
                                    realize=(lambda n: real.at(n).model.replace(**delays)) if o.order == "auto"
                                    else None)
            final = chosen.fit_innovations(noise.refinement, budget=o.policy.fit_budget, covariance=True) \
                if noise.changed and plant else None
            return noise, final

        noise, final = with_noise(chosen, ref)
        if closed and final is not None and undrifted is not None and drift_share < DRIFT_REDO:
            # closed loop (open-loop records leave such a drift to the noise autoregression, above): the drift
            # the white-noise likelihood took on weak evidence may be the disturbance the noise model explains
            # (closed-loop records of the cooling benchmark: the drift kept, the weakest step
            # fit -10.7 % where 62.5 % without it): fitted both ways by prediction error, the lower BIC stays
            _, ref_nd, _, chosen_nd, _ = undrifted
            noise_nd, final_nd = with_noise(chosen_nd, ref_nd)
            if final_nd is not None and final_nd.bic() < final.bic():
                res, ref, notes, chosen, note = undrifted
                note = f"; the drift the white-noise fit took ({note.lstrip(': ')}) is the noise model's " \
                       f"(prediction error: BIC {final_nd.bic():.1f} against {final.bic():.1f} with it)"
                noise, final = noise_nd, final_nd
        if noise.changed and not plant:
            # open loop: the output-error plant and its intervals, with its own noise model beside them
            ref = replace(ref, model=ref.model.replace(
                noise_gain=noise.refinement.noise_gain, innovations_covariance=noise.refinement.innovations_covariance,
                provenance={**ref.model.provenance, "noise_model": noise.reason}))
        elif final is not None:
            reason = f"{res.order.reason}; {noise.reason}"
            res = replace(res, order=replace(res.order, order=final.model.n_states, rule="bic", reason=reason))
            ref = replace(final, model=final.model.replace(uncertainty=final.uncertainty(), provenance={
                **final.model.provenance, "order_rule": "bic", "order_reason": reason}))
    if chosen.whitening is not None:
        # the comparison with white noise, which _whitened left last among the notes
        orders = [len(c) - 1 for c in chosen.whitening]
        # each coloured output's slowest noise pole as a time constant: how long the disturbance remembers
        dt = ref.model.dt
        memory = [f"{name} {-dt / np.log(max(abs(np.roots(c)).max(), 1e-12)):.3g} s"
                  for name, c in zip(ref.model.outputs, chosen.whitening) if len(c) > 1]
        ref = replace(ref, model=ref.model.replace(provenance={
            **ref.model.provenance, "noise_autoregression": [np.asarray(c).tolist() for c in chosen.whitening],
            "noise_model": f"coloured: an autoregression per output (orders {orders}; its slowest time constant "
                           f"{', '.join(memory)}) whitens the output-error plant's errors, fitted with it "
                           f"({white_note})"}))
    what = "an offset and a linear drift per record and output" if chosen.trend else "an offset per record and output"
    if not all(ref.states_estimated) and any(ref.states_estimated):
        what += (", and the initial state of each record that does not start at rest (those that do start from "
                 "it)")
    elif chosen.initial_states or ref.noise_gain is not None:
        what += ", and each record's initial state"
    text = f"{what} estimated with the model (detrend {o.detrend}{note})"
    return res, replace(ref, model=ref.model.replace(provenance={**ref.model.provenance, "operating_point": text})), \
        notes


def _holdout(plain: FitProblem, plain_ref: Refinement, white: FitProblem, white_ref: Refinement,
             policy: SearchPolicy, note: str) -> tuple[bool, str]:
    """Whether the whitened fit ``white_ref`` is kept against the output-error fit ``plain_ref`` on general
    records: each structure refitted (warm) on the first part of every record (``HOLDOUT_SHARE`` left out),
    both simulated on the part left out from its estimated initial state at the record's fitted offset (min
    over outputs of the records' mean fit). The whitened one is kept where it simulates better by more than
    ``HOLDOUT_MARGIN`` points, or within that margin with fewer states (at equal size the output-error one,
    which simulates best, stays; judging ties by the whitened errors' likelihood instead, which the whitened
    fit optimizes, kept it on the shared exchanger and CD player records, which then validate at 57.0 % and
    66.3 % against 65.3 % and 74.0 %). Where the records are too short to split, or a fit fails, the
    output-error fit stays; where the first part leaves fewer than ``HOLDOUT_RESIDUALS`` residuals per
    parameter, the whitened fit (lower by BIC) is kept: refitted on so few, the two scatter by more than they
    differ (5-input, 3-output records of 133 samples under AR(0.9) disturbances: of 9 records where the two
    verdicts differed, the hold-out's choice validated worse on 7 and better on 2, by 10 and 15 points; on
    the 3 of them whose step fits against the true plant were measured, the hold-out's were lower by 60 to
    400 points). Returns the verdict and the note for the summary.

    Measured on the shared DaISy records, the whitened search validates far worse on three of them
    (heating system 68.7 % against 93.1 %): a plant's misfit there is coloured too, and whitening
    forgives it; on synthetic plants with slow disturbances it finds the plant's order where output error
    spends states on the disturbance. The records' own left-out part tells the two apart."""
    k = max(int(np.sum(plain_ref.parameters_per_output())), int(np.sum(white_ref.parameters_per_output())))
    if (1 - HOLDOUT_SHARE) * plain_ref.n_residuals < HOLDOUT_RESIDUALS * k:
        return True, (f"{note}; the records are too short to leave a part out for {k} parameters "
                      f"(fewer than {HOLDOUT_RESIDUALS:.0f} residuals each): the likelihood decides")
    try:
        parts = [e.split(1 - HOLDOUT_SHARE) for e in plain.records.experiments]
        head = Records.analyze([h for h, _ in parts])
        scores = []
        for problem, ref in ((plain, plain_ref), (white, white_ref)):
            fit = replace(problem, records=head, weights=None).fit(ref.model, budget=policy.fit_budget, warm=True)
            per = [compare(fit.model.replace(u0=i.u0, y0=fit.y0[k]), tail).fit
                   for k, ((_, tail), i) in enumerate(zip(parts, head.tests))]
            scores.append(float(np.min(np.mean(per, axis=0))))
    except (ErakitError, np.linalg.LinAlgError, ValueError):
        return False, note
    # within the left-out part's resolution the smaller model, at equal size the output-error one
    tie = abs(scores[1] - scores[0]) <= HOLDOUT_MARGIN
    kept = scores[1] > scores[0] + HOLDOUT_MARGIN or (tie and white_ref.model.n_states < plain_ref.model.n_states)
    verdict = (f"the last {100 * HOLDOUT_SHARE:.0f} % of the records, left out of both fits, simulated at "
               f"{scores[1]:.1f} % (min over outputs) against {scores[0]:.1f} % with white noise")
    if kept and tie:
        verdict += (f", as well with {white_ref.model.n_states} states as the white-noise fit with "
                    f"{plain_ref.model.n_states}")
    return kept, f"{note}; {verdict}" if kept else note


def _filter_change(a: Sequence[NDArray[np.float64]], b: Sequence[NDArray[np.float64]]) -> float:
    """The largest change of a coefficient between two sets of whitening filters (missing ones count 0)."""
    width = max(max(len(x) for x in a), max(len(x) for x in b))
    pad = lambda f: np.array([np.pad(np.asarray(x, float), (0, width - len(x))) for x in f])  # noqa: E731
    return float(np.abs(pad(a) - pad(b)).max())


def _whitened(problem: FitProblem, real: Realizations, o: IdentifyOptions,
              selected: tuple[EraResult, Refinement, list[str]], search_delays: bool, general: bool = False
              ) -> tuple[EraResult, Refinement, list[str], FitProblem]:
    """Records whose errors are coloured (a slow disturbance, a drifting sensor: an
    autoregression of them beats white noise by ``AR_MIN_GAIN`` in BIC), or fitted differenced (the
    random walk differencing whitens may be an autoregression short of one): the searches redone on the
    raw records with each output's noise autoregression (:func:`~erakit.refine.noise_autoregression` of
    ``selected``'s residuals) whitening data and model, the autoregression re-estimated on the whitened
    fit's residuals until it settles or shows none (generalized least squares, Clarke's iteration: at most
    ``WHITEN_ROUNDS``), kept where its BIC, the coefficients counted, is lower by ``AR_MIN_GAIN``. A
    white-noise fit of such records weighs the disturbance as dynamics, and its BIC counts every
    correlated sample as new evidence; its intervals are too narrow by the same count. Step and pulse
    tests, and with ``general`` operating records (searched as such, the channel structure the
    output-error search chose kept; the caller weighs the result, :func:`_holdout`)."""
    res, ref, notes = selected
    # the errors as measured (a differenced fit's too: differencing assumed a random walk, and the
    # likelihood decides against the autoregression they show)
    errors = record_residuals(problem, ref)
    # an autoregression a short record can carry (its first rows are whitened through their covariance)
    longest_ar = min(AR_MAX_ORDER, min(e.shape[1] for e in errors) // 4)
    filters = noise_autoregression(errors, max_order=longest_ar)[0] if longest_ar else [np.ones(1)]
    if all(len(c) == 1 for c in filters):
        return res, ref, notes, problem
    if problem.domain == "differenced":
        # a random walk on every output (not rejected, or an autoregression next to one: the two whiten
        # alike, and their likelihoods tie): differencing whitened it
        stationary = unit_root_t(errors, [max(len(c) - 2, 0) for c in filters]) < UNIT_ROOT_T
        if not np.any(stationary & (np.array([abs(float(np.sum(c))) for c in filters]) >= UNIT_ROOT_GAP)):
            return res, ref, notes, problem
    white = replace(problem, domain="raw", whitening=filters, weights=None)
    inherited = general and o.structure == "auto"
    structures = [o.structure]
    if inherited:
        # operating records: the noise model reweighs the errors, not whether the channels have poles of
        # their own (output error is consistent for that): the white-noise search's structure is kept, and
        # the channel competition is not run twice. Where it chose poles per channel, the shared modes are
        # searched too and the whitened BIC decides: that likelihood may have spent the channels' poles on
        # the disturbance (a random binary record under an AR(0.95) disturbance: 9 states per channel, where
        # 3 shared modes are the plant and whiten better)
        channels = str(ref.model.provenance.get("structure", "")).startswith("channels")
        structures = ["channels", "shared"] if channels else ["shared"]
    if general and o.order == "auto":
        # and it is there to stop the white-noise likelihood spending states on a disturbance: the climb
        # goes no further than the white-noise fit's order (a larger whitened model could only be kept by
        # simulating the left-out part clearly better, and each order above costs the most of any)
        n0 = real.first.order.order
        top = min(n0 + o.policy.climb_span, ref.model.n_states)
        o = o.replace(policy=replace(o.policy, climb_span=max(1, top - n0)))
    def search(white: FitProblem) -> tuple[EraResult, Refinement | None, list[str]]:
        best = (real.first, None, [])
        for k, structure in enumerate(structures):
            got = _select(white, real, o.replace(structure=structure), general=general,
                          search_delays=search_delays, inherited=inherited)
            # the structure the white-noise search chose stays unless the other beats it clearly (a weak
            # channel's dynamics cost its poles more BIC than they gain; a disturbance's poles gain little)
            margin = STRUCTURE_SWITCH if k else 0.0
            if got[1] is not None and (best[1] is None or got[1].bic() < best[1].bic() - margin):
                if k and best[1] is not None:    # the summary says the structure moved, and why
                    why = (f"; shared modes, not the white-noise search's poles per channel (whitened BIC "
                           f"{got[1].bic():.1f} against {best[1].bic():.1f})")
                    res_k = replace(got[0], order=replace(got[0].order, reason=got[0].order.reason + why))
                    got = (res_k, replace(got[1], model=got[1].model.replace(provenance={
                        **got[1].model.provenance, "order_reason": res_k.order.reason})), got[2])
                best = got
        return best

    w_res, w_ref, w_notes = search(white)
    if w_ref is None:
        return res, ref, notes, problem
    for _ in range(WHITEN_ROUNDS):
        again = noise_autoregression(record_residuals(white, w_ref), max_order=longest_ar)[0]
        change = _filter_change(again, white.whitening)
        if change <= WHITEN_SETTLED:
            break
        white = replace(white, whitening=again)
        if all(len(c) == 1 for c in again):
            # the whitened fit's own errors are white: no noise model is needed, and a search with none is
            # the white-noise search again (a 4x4 record of 6,400 samples under white noise: two more searches,
            # 10 s of 37, which ended on a fit BIC rejected)
            break
        if change > WHITEN_RESEARCH:
            # the first filter came from a fit whose slow errors looked like noise: the search is redone
            # with the noise model its own whitened fit shows (else the structure keeps the first one's bias)
            w_res, w_ref, w_notes = search(white)
            if w_ref is None:
                return res, ref, notes, problem
            continue
        fit = white.fit(w_ref.model, budget=o.policy.fit_budget, covariance=True, warm=True)
        w_ref = replace(fit, model=fit.model.replace(uncertainty=fit.uncertainty()))
    if all(len(c) == 1 for c in white.whitening) or w_ref.bic() > ref.bic() - AR_MIN_GAIN:
        # its own errors white, or no strong evidence for it (a differenced fit's random walk and an
        # autoregression next to one tie)
        return res, ref, notes, problem
    return w_res, w_ref, w_notes + [f"BIC {w_ref.bic():.1f} against {ref.bic():.1f} with white noise"], white


def _slower_than(model: StateSpaceModel, records: Records, share: float = 1 / 3) -> bool:
    """Whether ``model`` has a mode (real or a pair) whose time constant exceeds ``share`` of the longest
    record."""
    z = np.abs(model.poles())
    return bool(z.size and np.any(z >= np.exp(-1.0 / (share * records.longest))))



def _undetermined_slow(ref: Refinement, problem: FitProblem, share: float = 1 / 3, spread: float | None = None) -> bool:
    """Whether ``ref`` has a real mode slower than ``share`` of the longest record whose time constant the
    records leave undetermined: an unbounded 95 % interval, or with ``spread`` one wider than ``spread``
    times the time constant."""
    tau, half = ref.time_constant_interval()
    slow = tau > share * problem.records.longest * ref.model.dt
    loose = ~np.isfinite(half) if spread is None else ~(half < spread * tau)
    return bool(np.any(slow & loose))


def _validation(model: StateSpaceModel, e: Experiment) -> tuple[Experiment, TestInfo, NDArray[np.float64]]:
    """A held-out record, its test and the model's fit per output on it: a step or pulse test from rest
    at its own operating point, any other record from its initial state estimated by least squares."""
    if e.inputs != model.inputs or e.outputs != model.outputs or abs(e.dt - model.dt) > 1e-6 * model.dt:
        raise DataError(f"validation record {e.source} must have the signals {list(model.inputs)} -> "
                        f"{list(model.outputs)} and dt={model.dt:g} s of the identification records")
    vi = analyze_experiment(e)
    return e, vi, measured_fit(e, _held_out_simulation(model, e, vi))


def _held_out_simulation(model: StateSpaceModel, e: Experiment, vi: TestInfo) -> NDArray[np.float64]:
    """The model's outputs on a held-out record: a step or pulse test from rest at its own operating
    point; a general record from its initial state estimated by least squares, also where it looks at
    rest (inputs held for its first samples need not find a slow plant settled: a validation part cut
    from a random binary record is scored from rest there otherwise, and far off)."""
    if vi.kind == "general" or not vi.at_rest:
        return compare(model, e).simulated
    return model.simulate(vi.applied_inputs(e) - vi.u0, deviation=True) + vi.y0


def _extent(h: NDArray[np.float64], energy: float = 0.999) -> int:
    """Samples until ``energy`` of every channel's response energy has arrived, times two."""
    e = np.cumsum((h[1:] ** 2).reshape(h.shape[0] - 1, -1), axis=0)
    ends = [int(np.argmax(e[:, c] >= energy * e[-1, c])) + 1 for c in range(e.shape[1]) if e[-1, c] > 0]
    return int(min(h.shape[0] - 1, max(2 * max(ends, default=10), 40)))


def _observer_gain(model: StateSpaceModel, ok: OkidEstimate) -> NDArray[np.float64]:
    """G with ``h_o[k] = C A^(k-1) G`` (least squares over the observer Markov parameters)."""
    ell = max(ok.observer_order, model.n_states)
    rows = [model.C]
    for _ in range(ell - 1):
        rows.append(rows[-1] @ model.A)
    O = np.vstack(rows)
    Ho = ok.observer_markov[1: ell + 1].reshape(-1, model.n_outputs)
    return np.linalg.lstsq(O, Ho, rcond=None)[0]
