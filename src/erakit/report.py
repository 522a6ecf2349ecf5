"""The HTML report: one self-contained page (figures embedded as PNG, no network needed).

:func:`identification_report` renders an :class:`~erakit.Identification`;
:func:`paper_report` renders the cooling benchmark's paper reproduction. Both
return the HTML text; writing it is the caller's (atomic) business.
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ._version import __version__
from .identify import Identification
from ._validation import jsonable
from .diagnostics import EXACT_FIT
from .models import StateSpaceModel, nonminimum_phase_zeros
from .order import hankel_noise_floor
from .plots import (figure_png, plot_closed_loop, plot_experiment, plot_frequency_response, plot_poles_zeros,
                    plot_response_grid, plot_rga, plot_singular_values, plot_stabilization)
from .validation import step_fit

__all__ = ["CONTROL_SECTIONS", "control_report", "control_sections", "identification_report", "paper_report",
           "SECTIONS"]

#: Section ids every identification report has (checked by the browser test).
SECTIONS = ("data", "singular-values", "stabilization", "modes", "dead-times", "model-vs-data", "validation",
            "step-responses", "poles-zeros", "frequency-response", "interaction", "warnings", "provenance")
#: Section ids of the control part (``erakit control --report`` and the demo).
CONTROL_SECTIONS = ("control-summary", "closed-loop", "reduction", "controller")
# ERA's modal accuracy indicators, as the modes table shows them
_INDICATORS = ("EMAC", "EMACO", "MPC", "MSV", "CMI")

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.25em;border-bottom:1px solid #ccc;padding-bottom:.2em;
margin-top:1.8em}h3{font-size:1.05em}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}td,th{border:1px solid #ccc;padding:.25em .6em;
text-align:right}th{background:#f2f4f8}td.l,th.l{text-align:left}
img{max-width:100%;height:auto;display:block;margin:.5em 0}
.note{color:#555;font-size:.92em}.warn{background:#fff6e0;border-left:4px solid #e09f3e;padding:.4em .8em;
margin:.4em 0}.ok{color:#2e7d32}.bad{color:#c62828}
nav a{margin-right:1em}
@media print{nav{display:none}h2{page-break-before:auto}img{page-break-inside:avoid}}
"""


# The page checks itself once loaded (images decoded, script or resource errors, sections) and
# writes the verdict into body[data-check], so a headless browser's DOM dump can be tested.
_SELF_CHECK = """<script>
window.__erakitErrors = [];
window.addEventListener("error", function (e) {
  window.__erakitErrors.push(String(e.message || (e.target && (e.target.src || e.target.tagName)) || e));
}, true);
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var broken = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).length;
  var ids = Array.prototype.map.call(document.querySelectorAll("section"), function (s) { return s.id; });
  document.body.setAttribute("data-check", JSON.stringify(
    {images: imgs.length, broken: broken, errors: window.__erakitErrors, sections: ids}));
});
</script>"""


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], *, left: int = 1) -> str:
    def cell(tag: str, v: Any, i: int) -> str:
        cls = ' class="l"' if i < left else ""
        return f"<{tag}{cls}>{html.escape(str(v))}</{tag}>"

    head = "".join(cell("th", h, i) for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(cell("td", v, i) for i, v in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(fig: Any, alt: str) -> str:
    return f'<img src="{figure_png(fig)}" alt="{html.escape(alt)}">'


def _page(title: str, sections: Sequence[tuple[str, str, str]], intro: str = "") -> str:
    nav = " ".join(f'<a href="#{sid}">{html.escape(name)}</a>' for sid, name, _ in sections)
    body = "".join(f'<section id="{sid}"><h2>{html.escape(name)}</h2>{content}</section>'
                   for sid, name, content in sections)
    return (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style>{_SELF_CHECK}</head><body>"
            f"<h1>{html.escape(title)}</h1><p class=\"note\">erakit {__version__}</p>{intro}"
            f"<nav>{nav}</nav>{body}</body></html>\n")


def _modes_table(model: StateSpaceModel, ident: Identification | None = None) -> str:
    ci_tau = ci_f = None
    channels: list[str | None] = []
    if ident is not None and ident.refinement is not None:
        ci_tau = ident.refinement.time_constant_interval()
        ci_f = ident.refinement.frequency_interval()
        channels = ident.refinement.mode_channels()
    rows = []
    i_real = i_pair = 0
    for k, m in enumerate(model.modes(), 1):
        ind = m.indicators
        tau = f = zeta = ""
        if m.kind == "real":
            tau = f"{m.time_constant_s:.5g}"
            if ci_tau is not None and i_real < ci_tau[0].size:
                tau += f" ± {ci_tau[1][i_real]:.2g}"
            i_real += 1
        elif m.kind == "complex":
            f, zeta = f"{m.frequency_hz:.5g}", f"{m.damping_ratio:.4f}"
            if ci_f is not None and i_pair < ci_f[0].size:
                f += f" ± {ci_f[1][i_pair]:.2g}"
                zeta += f" ± {ci_f[3][i_pair]:.2g}"
            i_pair += 1
        z = m.eigenvalue
        zs = f"{z.real:.6f}" + (f" ± {abs(z.imag):.6f}j" if m.kind == "complex" else "")
        chan = (channels[k - 1] or "all") if len(channels) == len(model.modes()) else ""
        rows.append([k, m.kind, zs, tau, f, zeta, chan, "yes" if m.stable else "NO",
                     *(f"{ind[key]:.3f}" if key in ind else "" for key in _INDICATORS)])
    has = any(m.indicators for m in model.modes())
    note = "<p class=\"note\">Real poles are first-order modes, described by their time constant. "
    if has:
        note += ("MPC is 1 by construction for real modes and says nothing. Indicators (Juang &amp; Pappa) come "
                 "from the ERA realization; 1 = fully supported by the data.")
    else:
        # the indicators measure ERA's realization; the refinement moved the poles away from it
        note += ("ERA's accuracy indicators (EMAC, MPC, ...) belong to its realization; these modes are the "
                 "maximum-likelihood refinement's, and their intervals say how well the data support them.")
    if ci_tau is not None:
        note += " ± values are 95 % confidence half-widths (asymptotic, from the refinement's Jacobian)."
    if any(channels):
        note += (" Channel: the input and output a mode connects (each channel its own poles, chosen by BIC "
                 "over shared modes); 'all' for a mode shared by every channel.")
    note += "</p>"
    head = ["#", "kind", "pole z", "time constant [s]", "freq [Hz]", "damping", "channel", "stable"]
    if not has:
        rows = [r[: len(head)] for r in rows]
    return _table(head + (list(_INDICATORS) if has else []), rows, left=2) + note


def identification_report(ident: Identification, *, title: str = "erakit identification report",
                          units: Mapping[str, str] | None = None, truth: StateSpaceModel | None = None,
                          extra_sections: Sequence[tuple[str, str, str]] = ()) -> str:
    """The HTML report of an identification.

    Parameters
    ----------
    ident : Identification
    units : mapping of signal name to unit, optional
        Used in axis labels.
    truth : StateSpaceModel, optional
        A known plant (benchmarks): step responses are compared and scored against it.
    extra_sections : sequence of (id, heading, html)
        Appended after the standard sections.
    """
    model = ident.model
    sections = []
    # data
    rows = []
    for e, t in zip(ident.experiments, ident.tests):
        op = ", ".join(f"{n} = {v:.6g}" for n, v in zip(e.inputs + e.outputs, np.r_[t.u0, t.y0]))
        rows.append([e.source, t.kind, t.describe(e, notes=True), f"{e.dt:g}", e.n_samples, t.start, op])
    data_html = _table(["record", "test", "detected", "dt [s]", "samples", "rest samples", "operating point"],
                       rows, left=3)
    sections.append(("data", "Data and detected tests", data_html))
    # singular values
    er = ident.era
    floor = er.noise_floor if np.isfinite(er.noise_floor) else hankel_noise_floor(er.markov, er.rows, er.cols)
    fig_sv = plot_singular_values(er.singular_values, order=er.order.order, noise_floor=floor,
                                  title=f"H(0), {er.rows} x {er.cols} blocks ({er.svd_method} SVD)")
    sv_html = (_img(fig_sv.figure, "Hankel singular values") +
               f"<p><b>Order {er.order.order}</b> ({html.escape(er.order.rule)}): {html.escape(er.order.reason)}.</p>")
    if "operating_point" in model.provenance:
        sv_html += f"<p><b>Operating point</b>: {html.escape(str(model.provenance['operating_point']))}.</p>"
    if model.noise_gain is not None or "noise_autoregression" in model.provenance:
        # the same line the summary prints: how the noise model was fitted, and its innovations' std
        line = next((ln for ln in ident.summary().splitlines() if ln.startswith("noise model:")), "")
        sv_html += f"<p><b>Noise model</b>: {html.escape(line.removeprefix('noise model: '))}.</p>"
    sections.append(("singular-values", "Hankel singular values and order", sv_html))
    from .era import stabilization_diagram
    stab = stabilization_diagram(er.markov, er.rows, er.cols, max_order=min(30, 2 * er.order.order + 10),
                                 dt=model.dt)
    sections.append(("stabilization", "Stabilization diagram", _img(plot_stabilization(stab, order=er.order.order),
                     "stabilization diagram") + "<p class=\"note\">ERA poles of every order on the Hankel matrix the "
                     "model was realized from (dead times removed). Filled: within 1 % in natural frequency and 5 % in "
                     "damping of a pole one order lower (settled); hollow: not settled (noise or still moving). "
                     "Physical modes form vertical columns.</p>"))
    sections.append(("modes", "Modes", _modes_table(model, ident)))
    rows = [[n, "input", f"{d:g}", f"{d / model.dt:g}"] for n, d in zip(model.inputs, model.input_delay_s)]
    rows += [[n, "output", f"{d:g}", f"{d / model.dt:g}"] for n, d in zip(model.outputs, model.output_delay_s)]
    kinds = {t.kind for t in ident.tests}
    source = ("the step tests" if kinds == {"step"} else "OKID's Markov parameters of the records" if "general" in kinds
              else "the tests' Markov parameters")
    how = (f"Estimated from {source} (first-order-plus-dead-time fits of each channel's rise, split into sensor "
           "and actuator delays, then settled by likelihood)" if ident.options.dead_times else
           "Not estimated (dead times off)")
    sections.append(("dead-times", "Dead times", _table(["signal", "side", "dead time [s]", "samples"], rows, left=2) +
                     f"<p class=\"note\">{how}. The model carries them instead of spending states on them.</p>"))
    # model vs data
    mv = []
    for k, (e, t, fits) in enumerate(zip(ident.experiments, ident.tests, ident.fits)):
        y_hat = ident.simulated(k)
        fig = plot_experiment(e.time, e.u, e.y_measured, y_hat, e.inputs, e.outputs,
                              title=f"{e.source}: model against data", fits=fits, units=units)
        mv.append(_img(fig, f"model against {e.source}"))
    mv.append("<p class=\"note\">Simulation from rest at each record's fitted operating point, or, where the "
              "records' initial states were estimated (records that start anywhere), from the record's initial "
              "state estimated by least squares; fit = 100 (1 - ||y - yhat|| / ||y - mean y||).</p>")
    sections.append(("model-vs-data", "Model against the data", "".join(mv)))
    val = []
    for k, (e, vi, fits) in enumerate(ident.validation):
        y_hat = ident.held_out_simulated(k)
        val.append(_img(plot_experiment(e.time, e.u, e.y_measured, y_hat, e.inputs, e.outputs, units=units, fits=fits,
                                        title=f"held-out {e.source}: model against data"), f"validation {e.source}"))
    if not val:
        val.append("<p class=\"note\">No held-out record was given (use --validate FILE).</p>")
    r = ident.residuals
    if r is not None:
        # an exact fit's residuals are rounding, not noise (as the warnings hold)
        exact = bool(np.all(np.asarray(ident.fits) > EXACT_FIT))
        rows = [[name, f"{r.whiteness_p[i]:.3g}", "n/a (exact fit)" if exact else "yes" if r.white[i] else "NO",
                 *(f"{r.cross_max[i, j]:.3g}" for j in range(model.n_inputs))] for i, name in enumerate(model.outputs)]
        val.append(f"<h3>Residual tests (records used, lags 1..{r.lags})</h3>" +
                   _table(["output", "Ljung-Box p", "white (1 %)", *(f"max |r| with {n}" for n in model.inputs)], rows) +
                   f"<p class=\"note\">Cross-correlation bound (99 %): {r.cross_bound:.3g}."
                   + (f" The model reproduces the records to rounding (fits above {EXACT_FIT:g} %): the residuals are "
                      "rounding errors, not noise, and their tests do not apply." if exact else "") + "</p>")
    sections.append(("validation", "Validation and residuals", "".join(val)))
    # step responses
    n = max(50, min(ident.markov.n_samples, 4000))
    tt = np.arange(n) * model.dt
    curves = [("model", model.step_response(n), "-")]
    bands = None
    if ident.refinement is not None:
        _, hw = ident.refinement.step_response_interval(n)
        hw = model.delay_sequence(hw)
        bands = {"model": hw}
    step_html = ""
    if truth is not None:
        tr = truth if truth.is_discrete else truth.c2d(model.dt)
        curves.insert(0, ("true plant", tr.step_response(n), "--"))
        fits = step_fit(model, truth)
        rows = [[model.outputs[i], *(f"{fits[i, j]:.3f}" for j in range(model.n_inputs))]
                for i in range(model.n_outputs)]
        step_html += ("<p>Unit-step fit against the true plant over 1000 s (benchmark score), %:</p>" +
                      _table(["output \\ input", *model.inputs], rows))
    fig = plot_response_grid(tt, curves, model.inputs, model.outputs, title="Step-response matrix",
                             units=units, bands=bands)
    gain = model.dc_gain()
    rows = [[model.outputs[i], *(f"{gain[i, j]:.5g}" for j in range(model.n_inputs))] for i in range(model.n_outputs)]
    if ident.refinement is not None:
        _, hw = ident.refinement.dc_gain_interval()
        rows = [[model.outputs[i], *(f"{gain[i, j]:.5g} ± {hw[i, j]:.2g}" for j in range(model.n_inputs))]
                for i in range(model.n_outputs)]
    step_html = (_img(fig, "step-response matrix") + ("<p class=\"note\">Shaded: 95 % confidence band.</p>"
                 if bands else "") + "<h3>DC gain</h3>" + _table(["output \\ input", *model.inputs], rows) + step_html)
    sections.append(("step-responses", "Step responses and DC gain", step_html))
    chz = model.channel_zeros()
    rows = [[model.outputs[i], *(", ".join(f"{w.real:.5f}" + (f"{w.imag:+.5f}j" if abs(w.imag) > 1e-12 else "")
                                           for w in chz[i][j]) or "none" for j in range(model.n_inputs))]
            for i in range(model.n_outputs)]
    nmp = [f"{model.inputs[j]} -> {model.outputs[i]}" for i in range(model.n_outputs) for j in range(model.n_inputs)
           if nonminimum_phase_zeros(chz[i][j], model.is_discrete).size]
    pz_html = (_img(plot_poles_zeros(model), "poles and zeros") + "<h3>Channel zeros (z-plane)</h3>" +
               _table(["output \\ input", *model.inputs], rows) +
               ("<p>Non-minimum-phase channels (a right-half-plane zero, outside the unit circle with a positive "
                f"real part: the response first moves the wrong way): {html.escape(', '.join(nmp))}.</p>" if nmp else "<p>No channel is non-minimum phase.</p>") +
               f"<p>The MIMO model is {'minimum' if model.is_minimum_phase() else '<b>non-minimum</b>'} phase "
               "(invariant zeros).</p>")
    sections.append(("poles-zeros", "Poles and zeros", pz_html))
    fr_models = [("model", model)]
    if truth is not None:
        fr_models.insert(0, ("true plant", truth if truth.is_discrete else truth.c2d(model.dt)))
    sections.append(("frequency-response", "Frequency response",
                     _img(plot_frequency_response(fr_models, units=units), "frequency response") +
                     "<p class=\"note\">Dead times included (they do not change the magnitude).</p>"))
    sections.append(("interaction", "Interaction and pairing (RGA)", _interaction_html(model)))
    warn = "".join(f'<div class="warn">{html.escape(w)}</div>' for w in ident.warnings) or \
        '<p class="ok">No warnings.</p>'
    sections.append(("warnings", "Warnings", warn))
    prov = model.provenance
    rows = [[k, v if not isinstance(v, (list, tuple)) else ", ".join(map(str, v))] for k, v in prov.items()]
    sections.append(("provenance", "Provenance", _table(["item", "value"], rows, left=2)))
    sections.extend(extra_sections)
    return _page(title, sections)


def _interaction_html(model: StateSpaceModel, ia: Any = None) -> str:
    from .control import interaction
    from .exceptions import ErakitError

    try:
        ia = interaction(model) if ia is None else ia
    except ErakitError as exc:
        return f"<p>No interaction analysis: {html.escape(str(exc))}</p>"
    rows = [[model.outputs[i], *(f"{ia.rga_dc[i, j]:.4f}" for j in range(model.n_inputs))]
            for i in range(model.n_outputs)]
    pairs = ", ".join(f"{model.inputs[j]} -> {model.outputs[i]}" for i, j in enumerate(ia.pairing))
    dirs = (f"strongest input direction {np.round(ia.strong_input, 3).tolist()} (gain {ia.singular_values[0]:.4g}), "
            f"weakest {np.round(ia.weak_input, 3).tolist()} (gain {ia.singular_values[-1]:.4g})")
    return ("<h3>Relative gain array at DC</h3>" + _table(["output \\ input", *model.inputs], rows) +
            f"<p>Recommended pairing for decentralized control: {html.escape(pairs)} (RGA number "
            f"{ia.rga_number:.3f}; 0 would mean no interaction). Condition number of G(0): "
            f"{ia.condition_number:.4g}; {html.escape(dirs)}. Relative gains far from 1 mean the loops fight: "
            "a multivariable controller (lqi, mpc) pays off.</p>" +
            _img(plot_rga(ia, inputs=model.inputs, outputs=model.outputs).figure, "RGA over frequency"))


def control_sections(study: Any, *, units: Mapping[str, str] | None = None) -> list[tuple[str, str, str]]:
    """The report sections of a :class:`~erakit.closed_loop.ControlStudy` (ids in CONTROL_SECTIONS)."""
    sc, runs = study.scenario, study.runs()
    names = [r.design for r in runs]
    unit = lambda name: f" {(units or {}).get(name, '')}".rstrip()  # noqa: E731
    steps = "; ".join(f"at {t:g} s the {study.plant.outputs[i]} reference moves by {d:+g}{unit(study.plant.outputs[i])}"
                      for t, i, d in sc.reference_steps)
    lims = ", ".join(f"{u} {lo:g}..{hi:g}{unit(u)} at most {r:g}{unit(u)}/s" for u, lo, hi, r in
                     zip(study.plant.inputs, sc.u_min, sc.u_max, sc.rate_max))
    mins = ", ".join(f"{y} >= {v:g}{unit(y)}" for y, v in zip(study.plant.outputs, sc.y_min) if np.isfinite(v))
    noise = ", ".join(f"{y} {v:.3g}{unit(y)}" for y, v in zip(study.plant.outputs, sc.noise_std))
    intro = (f"<p>Scenario <b>{html.escape(sc.name)}</b>: {html.escape(steps)}; inputs {html.escape(lims)}; "
             f"{html.escape(mins or 'no output limits')}; measurement noise std {html.escape(noise)}; "
             f"{sc.duration_s:g} s. The controller ({html.escape(study.design)}) "
             f"was designed on a {study.design_model.n_states}-state model and the loop closed on a "
             f"{study.plant.n_states}-state plant (dead times {study.plant.output_delay_s.tolist()} s at the outputs). "
             "Metrics use the noise-free outputs; IAE in output units x s.</p>")
    summary = intro + _table(["metric", *names], study.table()) + (
        "<p class=\"note\">Stability and margins are of the linear loop (for MPC: its unconstrained law). "
        "Disk margin: balanced input disk, unstructured (a lower bound on loop-at-a-time margins). "
        "Additive margin: any plant within that H-infinity distance of the design model is stabilized; "
        "compare with the distance of the actual plant.</p>")
    loop = _img(plot_closed_loop(runs, units=units, y_min=sc.y_min), "closed-loop responses")
    if study.reduction is not None:
        red = study.reduction
        hsv = ", ".join(f"{v:.4g}" for v in red.hankel_singular_values)
        red_html = (f"<p>{html.escape(red.method)} reduction {red.full_order} -> {red.order} states. Hankel singular "
                    f"values: {hsv}.</p>" + _table(["quantity", "value"], [
                        ["lower bound sigma_(r+1)", f"{red.lower_bound:.4g}"],
                        ["actual ||G - Gr||_inf", f"{red.hinf_error.value:.4g} at {red.hinf_error.frequency_hz:.3g} Hz"],
                        ["a-priori bound", f"{red.error_bound:.4g}"]], left=1))
    else:
        red_html = f"<p>No reduction: designed on the {study.model.n_states}-state model as given.</p>"
    det = study.controller.details
    ctrl_html = "<pre>" + html.escape(_json(det)) + "</pre>"
    if study.design in ("pi", "lqi"):
        ctrl_html += ("<p class=\"note\">The controller is in the result file as a discrete state-space "
                      "(erakit-controller/1): inputs the references then the measured outputs, output the plant "
                      "inputs, all deviations from the operating point.</p>")
    return [("control-summary", "Closed-loop metrics", summary), ("closed-loop", "Closed-loop responses", loop),
            ("reduction", "Design model and reduction", red_html),
            ("controller", "Controller", ctrl_html)]


def _json(obj: Any) -> str:
    import json

    return json.dumps(jsonable(obj), indent=1)


def control_report(study: Any, *, units: Mapping[str, str] | None = None,
                   title: str = "erakit control report") -> str:
    """The HTML report of :func:`erakit.closed_loop.control_study`: metrics, plots, margins, RGA."""
    secs = control_sections(study, units=units)
    ia_html = _interaction_html(study.design_model, study.interaction)
    secs.insert(1, ("interaction", "Interaction and pairing (RGA)", ia_html))
    return _page(title, secs)


def paper_report(repro: Any, ident: Identification, *, units: Mapping[str, str], control: Any = None) -> str:
    """The demo report: the identification of the realistic test, the paper's tables and Figures 4-12,
    and (``control``, a :class:`~erakit.closed_loop.ControlStudy`) the reduction and closed loop."""
    from .benchmark.paper import TABLE1_PAPER

    plant = repro.plant
    cont = plant.d2c()
    names_in, names_out = plant.inputs, plant.outputs
    n = 600
    t = np.arange(n) * plant.dt
    figs = []

    def add(num: int, caption: str, fig: Any) -> None:
        figs.append(f"<h3>Figure {num}. {html.escape(caption)}</h3>{_img(fig, caption)}")

    clean_m, noisy_m = repro.clean.model, repro.noisy.model
    add(4, "Impulse responses of the discrete (ZOH) plant",
        plot_response_grid(t, [("plant (ZOH, Ts = 1 s)", plant.impulse_response(n), "-")], names_in, names_out,
                           title="Plant", units=units, kind="impulse"))
    add(5, "Step responses of the plant: continuous and discrete",
        plot_response_grid(t, [("continuous", cont.step_response(n), "-"),
                               ("discrete (ZOH)", plant.step_response(n), "--")], names_in, names_out,
                           title="Plant", units=units))
    add(6, "Impulse responses: plant and ERA model from clean step tests",
        plot_response_grid(t, [("plant", plant.impulse_response(n), "-"), ("ERA model", clean_m.impulse_response(n), "--")],
                           names_in, names_out, title="Clean data", units=units, kind="impulse"))
    add(7, "Step responses: plant and ERA model from clean step tests",
        plot_response_grid(t, [("plant", plant.step_response(n), "-"), ("ERA model", clean_m.step_response(n), "--")],
                           names_in, names_out, title="Clean data", units=units))
    add(8, "Step responses: continuous plant and the continuous (d2c) ERA model",
        plot_response_grid(t, [("continuous plant", cont.step_response(n), "-"),
                               ("d2c of ERA model", clean_m.d2c().step_response(n), "--")],
                           names_in, names_out, title="Continuous time", units=units))
    fig9 = plot_singular_values(repro.hsv_clean, order=clean_m.n_states, title="Figure 9: singular values, "
                                "clean data, 1000 x 1000 block Hankel", n_show=12)
    add(9, "Hankel singular values, clean data (1000 x 1000 blocks)", fig9.figure)
    fig10 = plot_singular_values(repro.hsv_noisy, title="Figure 10: singular values, 10 % paper noise, "
                                 "1000 x 1000 block Hankel", n_show=12)
    add(10, "Hankel singular values, 10 % paper noise (1000 x 1000 blocks)", fig10.figure)
    add(11, "Impulse responses: noisy Markov parameters, plant and erakit model",
        plot_response_grid(t, [("noisy data", repro.noisy.markov.h[:n], "."), ("plant", plant.impulse_response(n), "-"),
                               ("erakit model", noisy_m.impulse_response(n), "--")],
                           names_in, names_out, title="Paper noise", units=units, kind="impulse"))
    add(12, "Step responses: plant and erakit model from the noisy tests",
        plot_response_grid(t, [("plant", plant.step_response(n), "-"), ("erakit model", noisy_m.step_response(n), "--")],
                           names_in, names_out, title="Paper noise", units=units))
    t1 = repro.table1
    rows = []
    for key, label in (("continuous", "continuous"), ("discrete", "discrete")):
        for k, what in enumerate(("controllability", "observability")):
            ours, paper = t1[key][k], TABLE1_PAPER[key][k]
            rows.append([label, what, f"{ours:.4e}", f"{paper:.4e}", "yes" if f"{ours:.4e}" == f"{paper:.4e}" else "NO"])
    zc = t1["discrete_zoh_of_continuous"]
    table_html = (_table(["model", "matrix", "erakit", "paper", "4 digits agree"], rows, left=2) +
                  f"<p class=\"note\">Realization: each entry realized alone in controller-canonical form "
                  f"(scipy.signal.tf2ss) and stacked block-diagonally; for the discrete figures each entry is "
                  f"ZOH-discretized first. ZOH-discretizing the continuous realization instead gives "
                  f"{zc[0]:.4e} / {zc[1]:.4e}: condition numbers depend on the basis.</p>")
    hsv_rows = [[i + 1, f"{a:.4g}", f"{b:.4g}"] for i, (a, b) in enumerate(zip(repro.hsv_clean[:8], repro.hsv_noisy[:8]))]
    fits_clean = step_fit(clean_m, plant)
    fits_noisy = step_fit(noisy_m, plant)
    score_rows = [["clean", clean_m.n_states, f"{fits_clean.min():.4f}"],
                  ["10 % paper noise", noisy_m.n_states, f"{fits_noisy.min():.2f}"]]
    taus = ", ".join(f"{v:.6g}" for v in clean_m.d2c().modes().time_constants_s)
    paper_html = (
        "<h3>Table 1. Condition numbers (2-norm)</h3>" + table_html +
        "<h3>Singular values of Figures 9 and 10</h3>" +
        _table(["i", "clean", "10 % paper noise"], hsv_rows, left=0) +
        "<h3>Scores (minimum over the four channels of the unit-step fit, %)</h3>" +
        _table(["data", "order", "min fit %"], score_rows) +
        f"<p>Time constants of the d2c clean model: {taus} s.</p>" + "".join(figs))
    extra = [("paper", "Paper reproduction: Table 1 and Figures 4-12", paper_html)]
    if control is not None:
        extra += control_sections(control, units=units)
    intro = ("<p>The built-in cooling benchmark (Machado 1996 plant; valve and compressor speed in, superheat and "
             "cooling power out) identified end to end from simulated step tests, and the founding paper's "
             "tables and figures reproduced.</p>")
    page = identification_report(ident, title="erakit demo: the cooling benchmark", units=units,
                                 truth=plant.replace(u0=ident.model.u0, y0=ident.model.y0), extra_sections=extra)
    return page.replace("<nav>", intro + "<nav>", 1)


def comparison_report(model: StateSpaceModel, experiment: Any, comparison: Any, *,
                      title: str = "erakit: model against a record", units: Mapping[str, str] | None = None,
                      initial_state: str = "estimate") -> str:
    """An HTML page of :func:`erakit.validation.compare`: the fit per output and the plot (``initial_state``
    as the comparison was made with)."""
    rows = [[n, f"{f:.2f}"] for n, f in zip(model.outputs, comparison.fit)]
    head = ["output", "fit [%]"]
    if getattr(comparison, "predicted", None) is not None:
        head.append(f"{comparison.horizon}-step prediction fit [%]")
        rows = [r + [f"{f:.2f}"] for r, f in zip(rows, comparison.prediction_fit)]
    y0 = getattr(comparison, "y0", None)
    moved = y0 is not None and not np.array_equal(y0, model.y0)
    if moved:       # compare(offset="estimate"): the record's own levels, beside the model's
        head.append("output level, estimated (model's)")
        rows = [r + [f"{v:.6g} ({m:.6g})"] for r, v, m in zip(rows, y0, model.y0)]
    fig = plot_experiment(experiment.time, experiment.u, experiment.y_measured, comparison.simulated, experiment.inputs,
                          experiment.outputs, title=f"{experiment.source}: model against data",
                          fits=comparison.fit, units=units)
    start = ("an initial state estimated by least squares on the record (MATLAB compare's convention)"
             if initial_state == "estimate" else "rest")
    note = (f"<p class=\"note\">Simulation of the model on the record's inputs from {start}; fit = 100 (1 - "
            "||y - yhat|| / ||y - mean y||).</p>")
    if moved:
        note += ("<p class=\"note\">Output levels: each output's offset estimated from the record with the initial "
                 "state (a record at another operating level); the fit judges the dynamics, not the level.</p>")
    if getattr(comparison, "predicted", None) is not None:
        note += ("<p class=\"note\">Predictions: each sample from the outputs measured up to "
                 f"{comparison.horizon} samples before it, through the model's noise gain K where it has one "
                 "(else the simulation).</p>")
    return _page(title, [("fit", "Fit per output", _table(head, rows) + note),
                         ("plot", "Model against the data", _img(fig, f"model against {experiment.source}"))])
