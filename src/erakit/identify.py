"""The identification pipeline: experiments in, a validated model out.

:func:`identify` recognises each record's test kind, estimates the Markov
parameters (:mod:`erakit.markov`), realizes them by ERA (:mod:`erakit.era`),
chooses the order (:mod:`erakit.order`) and scores the model against every
record it was built from.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import __version__
from ._validation import check_choice
from .data import Experiment, TestInfo, analyze_experiment
from .era import EraResult, era, era_step_deficit
from .exceptions import DataError, ErakitError, ExcitationError
from .markov import MarkovEstimate, markov_from_experiments, step_deficit
from .models import StateSpaceModel
from .refine import Refinement, noise_domain, refine as _refine_model
from .validation import simulation_fit

__all__ = ["Identification", "identify", "METHODS"]

#: Values of ``method`` accepted by :func:`identify`.
METHODS = ("auto", "step", "impulse")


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

    def summary(self) -> str:
        """A plain-text summary: tests, order and why, modes, fits."""
        lines = [f"erakit {__version__}: {self.method} identification, {len(self.experiments)} experiment(s)"]
        for e, t in zip(self.experiments, self.tests):
            lines.append(f"  {e.source}: {t.describe(e)}")
        lines.append(f"Hankel {self.era.rows} x {self.era.cols} blocks, SVD {self.era.svd_method}")
        lines.append(f"order {self.era.order.order}: {self.era.order.reason}")
        lines.append(str(self.model.modes()))
        for e, f in zip(self.experiments, self.fits):
            fits = ", ".join(f"{n} {v:.2f} %" for n, v in zip(self.model.outputs, f))
            lines.append(f"fit on {e.source}: {fits}")
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


def identify(experiments: Experiment | Sequence[Experiment], *, method: str = "auto",
             order: int | str = "auto", rows: int | None = None, cols: int | None = None,
             svd: str = "auto", max_order: int | None = None, refine: bool = True,
             provenance: Mapping[str, Any] | None = None) -> Identification:
    """Identify a MIMO state-space model from step and/or impulse tests.

    Parameters
    ----------
    experiments : Experiment or sequence of Experiment
        One test per input (or several: repeated tests of an input are averaged
        by least squares). All records share dt and signal names.
    method : {"auto", "step", "impulse"}
        ``"auto"`` recognises each record's test kind; ``"step"`` / ``"impulse"``
        insist on it and refuse records of another kind.
    order : int or "auto"
        Model order, or automatic from the Hankel singular values.
    rows, cols, svd, max_order
        Passed to :func:`~erakit.era`.
    refine : bool
        Refine the ERA model by maximum likelihood (:func:`~erakit.refine`) on
        noisy data (default); with an automatic order, the orders just above the
        noise-floor count compete by BIC. Noise-free data skip it (ERA is exact).
    provenance : mapping, optional
        Extra provenance entries (e.g. the input files).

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

    Examples
    --------
    >>> from erakit import identify
    >>> from erakit.benchmark import simulate_step_tests
    >>> ident = identify(simulate_step_tests())
    >>> ident.model.n_states, ident.method
    (6, 'step')
    """
    check_choice(method, "method", METHODS)
    exps = [experiments] if isinstance(experiments, Experiment) else list(experiments)
    if not exps:
        raise DataError("no experiment given")
    infos = [analyze_experiment(e) for e in exps]
    for e, info in zip(exps, infos):
        if info.kind == "general":
            raise ExcitationError(
                f"{e.source}: {info.describe(e)}. erakit identifies from step tests and impulse "
                "(pulse/hammer) tests: each record moves one input, once, as a step it then holds or "
                "as a short pulse")
        if method != "auto" and info.kind != method:
            raise ExcitationError(f"{e.source} is a{'n' if info.kind == 'impulse' else ''} {info.kind} test "
                                  f"({info.describe(e)}) but method={method!r} was asked for; use "
                                  "method='auto' or give only records of that kind")
    est = markov_from_experiments(exps, infos)
    prov: dict[str, Any] = {"erakit_version": __version__, "markov": est.method,
                            "input_files": [e.source for e in exps]}
    prov.update(provenance or {})
    res = era(est, order=order, rows=rows, cols=cols, svd=svd, max_order=max_order, provenance=prov)
    deficit_path = (refine and rows is None and cols is None and all(i.kind == "step" for i in infos)
                    and "noise-free" not in res.order.reason and noise_domain(est.h) == "raw")
    if deficit_path:
        # noise on the measured outputs: differencing amplifies it, so ERA starts from the step deficit
        res = era_step_deficit(est, step_deficit(est, exps), order=order, svd=svd, max_order=max_order,
                               provenance=prov)
    model = res.model
    warnings_extra: list[str] = []
    refinement = None
    noise_free = "noise-free" in res.order.reason
    if refine and not noise_free:
        res, refinement, note = _refine_and_select(est, res, exps, infos, auto=order == "auto", svd=svd,
                                                   provenance=prov, deficit=deficit_path)
        if note:
            warnings_extra.append(note)
        if refinement is not None:
            model = refinement.model
    fits = np.array([simulation_fit(model, e, u0=i.u0, y0=i.y0) for e, i in zip(exps, infos)])
    warnings = tuple(_warnings(model, est, exps, infos) + warnings_extra)
    return Identification(model, res, est, tuple(exps), tuple(infos), fits, est.method, warnings, refinement)


def _refine_and_select(est: MarkovEstimate, res: EraResult, exps, infos, *, auto: bool, svd: str,
                       provenance: Mapping[str, Any], deficit: bool = False):
    """Refine the ERA model; with an automatic order also try the next orders and keep the best BIC.

    Near the noise floor the singular values cannot tell a weak mode from noise;
    the likelihood can. BIC = sum_outputs N log(SSE/N) + k log(N_total), with
    k = n (p + q) + free D entries + p per experiment (identifiable parameters).
    """
    n0 = res.order.order
    cap = min(res.rows * est.h.shape[1], res.cols * est.h.shape[2], n0 + 3)
    candidates = list(range(n0, cap + 1)) if auto else [n0]
    best = None
    notes = []
    p, q = est.h.shape[1:]
    tried = []
    for n in candidates:
        tried.append(n)
        if n == n0:
            r_n = res
        elif deficit:
            r_n = era_step_deficit(est, step_deficit(est, exps), order=n, svd=svd, provenance=provenance)
        else:
            r_n = era(est, order=n, rows=res.rows, cols=res.cols, svd=svd, provenance=provenance)
        try:
            ref = _refine_model(r_n.model, exps, infos, markov=est.h)
        except ErakitError as exc:
            notes.append(f"order {n}: {exc}")
            continue
        if ref.cost > ref.initial_cost:
            continue
        bic = _bic(ref, n, p, q, len(exps))
        if best is not None and bic >= best[0]:
            break  # BIC rose: higher orders only fit noise
        best = (bic, n, r_n, ref)
    if best is None:
        return res, None, ("maximum-likelihood refinement did not improve on ERA; the ERA model is used"
                           + (f" ({'; '.join(notes)})" if notes else ""))
    bic, n, r_n, ref = best
    if auto and n != n0:
        choice = r_n.order
        reason = (f"{res.order.reason}; refined models of orders {', '.join(map(str, tried))} compared by "
                  f"BIC (maximum likelihood): order {n} is best")
        r_n = replace(r_n, order=replace(choice, rule="bic", reason=reason))
        ref = replace(ref, model=ref.model.replace(provenance={**ref.model.provenance, "order_rule": "bic",
                                                               "order_reason": reason}))
    return r_n, ref, None


def _bic(ref: Refinement, n: int, p: int, q: int, n_exp: int) -> float:
    lay = ref._layout
    n_res = ref.n_residuals
    k = n * (p + q) + int(lay.d_mask.sum()) + n_exp * p
    per_out = n_res / p
    return float(per_out * np.sum(np.log(ref.noise_std ** 2)) + k * np.log(n_res))


def _warnings(model: StateSpaceModel, est: MarkovEstimate, exps: list[Experiment],
              infos: list[TestInfo]) -> list[str]:
    out = []
    if not model.is_stable():
        out.append("the identified model is unstable; check the data for drift or choose a lower order")
    for e, i in zip(exps, infos):
        if i.start < 10:
            out.append(f"{e.source}: only {i.start} rest sample(s) before the test; the operating point is "
                       "uncertain (record at least a few time constants of rest)")
    modes = model.modes()
    taus = [m.time_constant_s for m in modes if m.kind == "real" and m.stable]
    record_s = est.n_samples * est.dt
    if taus and max(taus) * 5 > record_s:
        out.append(f"the record after the test ({record_s:.4g} s) is shorter than 5 x the slowest time constant "
                   f"({max(taus):.4g} s): the steady state is not reached; record longer")
    return out
