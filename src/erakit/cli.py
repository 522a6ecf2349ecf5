"""The ``erakit`` command line: a thin layer over the library.

Commands: ``identify``, ``compare``, ``simulate``, ``reduce``, ``control``, ``fleet``, ``plan-test``, ``benchmark``,
``demo``. Every failure the user can fix
ends with one line ``erakit: error: ...`` on stderr and exit status 2; nothing
is written unless everything succeeded (files are written atomically, after
all computation).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

from ._version import __version__
from ._progress import Progress
from .exceptions import ErakitError, ParameterError
from .identify import DETRENDS, METHODS, NOISE_MODELS, STRUCTURES, SVD_METHODS, IdentifyOptions

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump
        raise ParameterError(f"{message} (see 'erakit {self.prog.split()[-1]} --help')"
                             if " " in self.prog else f"{message} (see 'erakit --help')")


def _names(text: str, what: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ParameterError(f"--{what} needs a comma-separated list of column names")
    return names


def _order(text: str) -> int | str:
    if text == "auto":
        return "auto"
    try:
        val = int(text)
    except ValueError:
        raise ParameterError(f"--order must be a positive integer or 'auto'; got {text!r}") from None
    if val < 1:
        raise ParameterError(f"--order must be a positive integer or 'auto'; got {text!r}")
    return val


def _check_outs(outputs: Sequence[str | None], inputs: Sequence[str]) -> list[Path | None]:
    """The output paths (None where not given), checked before any work: writable as files, no two
    the same, none the same file as an input."""
    from ._validation import check_targets

    checked = iter(check_targets([o for o in outputs if o is not None]))
    outs = [None if o is None else next(checked) for o in outputs]
    for o in outs:
        for i in inputs:
            if o is not None and (o.resolve() == Path(i).resolve()
                                  or o.exists() and Path(i).exists() and os.path.samefile(o, i)):
                raise ParameterError(f"output {o} is also an input; write the output to another file")
    return outs


def _write(files: dict[Path | None, str | bytes | None]) -> list[Path]:
    """Every output of a command, all or none (temporary files renamed once all are written)."""
    from ._validation import write_all

    return write_all({p: c for p, c in files.items() if p is not None and c is not None})


def _add_identify_options(p: argparse.ArgumentParser) -> None:
    """The options of :class:`~erakit.identify.IdentifyOptions`, for ``identify`` and ``fleet`` alike."""
    p.add_argument("--order", default="auto", help="model order or 'auto' (default)")
    p.add_argument("--method", default="auto", choices=METHODS,
                   help="identification path; 'auto' recognises each record's test kind (general records go to okid)")
    p.add_argument("--rows", type=int, help="Hankel block rows (default: from the data)")
    p.add_argument("--cols", type=int, help="Hankel block columns (default: from the data)")
    p.add_argument("--svd", default="auto", choices=SVD_METHODS, help="Hankel SVD engine (default auto)")
    p.add_argument("--max-order", type=int, help="largest order the automatic choice may take")
    p.add_argument("--no-refine", action="store_true", help="skip the maximum-likelihood refinement")
    p.add_argument("--no-dead-times", action="store_true", help="do not estimate dead times")
    p.add_argument("--structure", default="auto", choices=STRUCTURES,
                   help="modes shared by all channels, poles of their own per channel, or the better by BIC "
                        "(default auto)")
    p.add_argument("--detrend", default="auto", choices=DETRENDS,
                   help="estimate an offset per record (constant), also a drift (linear), or the drift where BIC "
                        "prefers it on general records (default auto)")
    p.add_argument("--noise-model", default="auto", choices=NOISE_MODELS,
                   help="general records: white measurement noise (none); the plant fitted with the "
                        "innovations form's noise model by prediction error (innovations); or that where a loop "
                        "looks closed, else the output-error plant with its own noise gain, by BIC; step and pulse "
                        "tests: white noise (none), or by BIC an autoregression of each output's noise (default auto)")


def _identify_options(args: argparse.Namespace) -> IdentifyOptions:
    return IdentifyOptions(method=args.method, order=_order(args.order), rows=args.rows, cols=args.cols,
                           svd=args.svd, max_order=args.max_order, refine=not args.no_refine,
                           dead_times=not args.no_dead_times, structure=args.structure, detrend=args.detrend,
                           noise_model=args.noise_model)


def _build() -> _Parser:
    parser = _Parser(prog="erakit", description="Control-ready state-space models from plant tests (ERA).")
    parser.add_argument("--version", action="version", version=f"erakit {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    p = sub.add_parser("identify", help="identify a model from CSV test records")
    p.add_argument("files", nargs="+", help="CSV or Parquet files, one test each (header row, time column); "
                                            "gaps split a record into segments")
    p.add_argument("--inputs", required=True, help="input column names, comma-separated")
    p.add_argument("--outputs", required=True, help="output column names, comma-separated")
    _add_reading_options(p)
    _add_identify_options(p)
    p.add_argument("--validate", nargs="+", default=[], metavar="FILE",
                   help="held-out CSV records to score the model on (not used for fitting)")
    p.add_argument("--progress", action="store_true",
                   help="report the stage of a long identification on stderr even where it is no terminal")
    p.add_argument("--split", type=float, metavar="F",
                   help="identify on the first fraction F of each record and score the model on the rest")
    p.add_argument("-o", "--output", required=True, help="model file to write (JSON, erakit-model/1)")
    p.add_argument("--report", help="also write an HTML report")

    p = sub.add_parser("compare", help="score a model on a record: fit per output, initial state estimated")
    p.add_argument("model", help="model file (erakit-model/1)")
    p.add_argument("file", help="CSV or Parquet record with the model's input and output columns and a time column")
    _add_reading_options(p)
    p.add_argument("--initial-state", default="estimate", choices=["estimate", "zero"],
                   help="estimate the record's initial state by least squares (default) or start from rest")
    p.add_argument("--offset", default="model", choices=["model", "estimate"],
                   help="the outputs' operating point: the model's (default), or estimated from the record with "
                        "the initial state (a record taken at another operating level, e.g. another day)")
    p.add_argument("--horizon", type=int,
                   help="also score the HORIZON-step-ahead predictions (through the model's noise gain K; a model "
                        "without one predicts by simulating)")
    p.add_argument("-o", "--output", help="CSV file to write (time, measured and simulated outputs, and the "
                                          "predictions with --horizon)")
    p.add_argument("--report", help="also write an HTML report with the plot")

    p = sub.add_parser("simulate", help="simulate a model on the inputs of a CSV file")
    p.add_argument("model", help="model file (erakit-model/1)")
    p.add_argument("file", help="CSV or Parquet file with the model's input columns and a time column")
    _add_reading_options(p)
    p.add_argument("-o", "--output", required=True, help="CSV file to write (time, inputs, simulated outputs)")

    p = sub.add_parser("reduce", help="reduce a model with a proven error bound")
    p.add_argument("model", help="model file (erakit-model/1), stable")
    p.add_argument("--order", required=True, type=int, help="states to keep")
    p.add_argument("--method", default="balanced", choices=["balanced", "dc-matched", "modal"],
                   help="balanced truncation (default), balanced singular perturbation (DC gain kept), modal")
    p.add_argument("-o", "--output", required=True, help="reduced model file to write")

    p = sub.add_parser("control", help="design a controller on a (reduced) model and test it in closed loop")
    p.add_argument("model", help="model file (erakit-model/1), e.g. from 'erakit identify'")
    p.add_argument("--design", default="mpc", choices=["pi", "lqi", "mpc"], help="controller (default mpc)")
    p.add_argument("--reduce", type=int, metavar="N", help="design on an N-state reduction of the model")
    p.add_argument("--reduce-method", default="dc-matched", choices=["balanced", "dc-matched", "modal"],
                   help="reduction method for --reduce (default dc-matched: the DC gain is kept)")
    p.add_argument("--plant", help="plant model file to close the loop on (default: the model itself)")
    p.add_argument("--scenario", default="capacity-step", choices=["capacity-step"], help="closed-loop test")
    p.add_argument("--seed", type=int, default=0, help="measurement-noise seed of the scenario")
    p.add_argument("-o", "--output", required=True, help="result file to write (JSON)")
    p.add_argument("--report", help="also write an HTML report with the closed-loop plots")

    p = sub.add_parser("export", help="a model for MATLAB or python-control, or a controller as C")
    p.add_argument("file", help="a model file (erakit-model/1) or, for --to c, the result file of 'erakit control'")
    p.add_argument("--to", required=True, choices=["matlab", "mat", "python", "c"],
                   help="matlab: a .m script building ss(A,B,C,D,Ts) with names, operating point and delays; "
                        "mat: the same as a .mat file; python: a python-control snippet; c: the PI or LQI "
                        "controller as a C header and source (anti-windup and limits as designed)")
    p.add_argument("-o", "--output", required=True,
                   help="file to write (for --to c the .c file; the .h is written beside it)")

    p = sub.add_parser("fleet", help="identify many machines in parallel on Dask (resumable)")
    p.add_argument("manifest", help="CSV with columns unit, files (;-separated), inputs, outputs[, time]")
    p.add_argument("-o", "--output", required=True, help="folder for models/, units/ and summary.parquet/.csv")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler (default: a local cluster)")
    p.add_argument("--workers", type=int, default=2, help="local cluster worker processes (default 2)")
    _add_identify_options(p)
    p.add_argument("--retry-failed", action="store_true", help="rerun units that failed before")

    p = sub.add_parser("benchmark", help="built-in benchmark material")
    p.add_argument("what", choices=["plant", "fleet"],
                   help="'plant': the true cooling plant as a model file (-o FILE); 'fleet': generated machines' "
                        "step tests with a manifest and the truth (-o FOLDER)")
    p.add_argument("--dt", type=float, default=1.0, help="plant: sample time of the file (default 1 s)")
    p.add_argument("--dead-times", default="0,0", help="plant: sensor dead times superheat,power in s (default 0,0)")
    p.add_argument("--units", type=int, default=100, help="fleet: number of machines (default 100)")
    p.add_argument("--seed", type=int, default=0, help="fleet: random seed")
    p.add_argument("-o", "--output", required=True, help="file (plant) or folder (fleet) to write")

    p = sub.add_parser("plan-test", help="recommend the next step test (sampling, length, step sizes)")
    p.add_argument("--time-constants", help="rough time constants in seconds, comma-separated")
    p.add_argument("--model", help="a first model (erakit-model/1) instead of time constants")
    p.add_argument("--inputs", help="input names, comma-separated (default from the model)")
    p.add_argument("--range", default="", help="input limits, e.g. valve=0:100,speed=0:100")
    p.add_argument("--at", default="", help="operating point, e.g. valve=40,speed=55")
    p.add_argument("--noise", default="", help="sensor noise std per output, e.g. superheat=0.1,power=5")
    p.add_argument("--dead-time", type=float, default=0.0, help="longest dead time in seconds, if known")

    p = sub.add_parser("demo", help="the cooling benchmark end to end: tests, identification, report")
    p.add_argument("--out", default="demo-report", help="folder for report.html and model.json")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the paper-noise tests")
    return parser


def _add_reading_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--time", default="time",
                   help="time column: seconds or timestamps such as 2026-03-01 12:00:05[+01:00] (ISO 8601), "
                        "01.03.2026 12:00:05 or 2026/03/01 12:00:05 (default 'time')")
    p.add_argument("--delimiter", help="CSV delimiter (default: detected from the header: , ; or tab)")
    p.add_argument("--decimal", choices=[".", ","], help="decimal sign (default: detected; ',' with ';' files)")


def _read(files: Sequence[str], inputs: list[str], outputs: list[str], args: argparse.Namespace):
    """Every file's segments (gaps split a record) and what was said about them."""
    from .data import load_recordings

    rec = load_recordings(files, inputs=inputs, outputs=outputs, time=args.time, delimiter=args.delimiter,
                          decimal=args.decimal)
    return list(rec.segments), list(rec.warnings)


def _read_one(path: str, inputs: list[str], outputs: list[str], args: argparse.Namespace):
    from .data import load_csv

    return load_csv(path, inputs=inputs, outputs=outputs, time=args.time, delimiter=args.delimiter,
                    decimal=args.decimal)


def _identify(args: argparse.Namespace) -> int:
    import dataclasses

    from .identify import identify

    inputs, outputs = _names(args.inputs, "inputs"), _names(args.outputs, "outputs")
    options = _identify_options(args)
    out, rep = _check_outs([args.output, args.report], [*args.files, *args.validate])
    exps, said = _read(args.files, inputs, outputs, args)
    held, said_held = _read(args.validate, inputs, outputs, args)
    if args.split is not None:
        from .data import analyze_experiment
        from .exceptions import ExcitationError

        parts = [e.split(args.split) for e in exps]
        for _, rest in parts:
            try:
                analyze_experiment(rest)
            except ExcitationError:
                # a step test's last part holds its settled tail: its fit would score the noise, not the model
                raise ParameterError(f"--split {args.split:g}: the part held out of {rest.source} has no input "
                                     "change (a step test's settled tail: nothing to score a model on); score step "
                                     "tests with --validate and another test, and use --split on records excited "
                                     "throughout") from None
        exps, held = [a for a, _ in parts], held + [b for _, b in parts]
    # long identifications report their stage: redrawn on a terminal, a line every few seconds in a log
    with _progress(args.progress):
        ident = identify(exps, options, validate=held)
    if said or said_held:
        ident = dataclasses.replace(ident, warnings=(*said, *said_held, *ident.warnings))
    html = None
    if rep is not None:
        from .report import identification_report

        html = identification_report(ident)
    return _finish({out: ident.model.to_json(), rep: html}, ident.summary())


def _progress(asked: bool):
    """The progress report of a long computation on stderr: one redrawn line on a terminal; elsewhere
    (a log, a pipe) a line every 5 s once it has run 5 s, or from 1 s on with ``--progress``."""
    if sys.stderr.isatty():
        return Progress(sys.stderr)
    return Progress(sys.stderr, after=1.0 if asked else 5.0, interval=5.0, lines=True)


def _finish(files: dict[Path | None, str | None], summary: str) -> int:
    """Write every output (all or none), then the summary and what was written."""
    written = _write(files)
    print(summary)
    print("wrote " + " and ".join(str(p) for p in written))
    return 0


def _compare(args: argparse.Namespace) -> int:
    import numpy as np

    from .data import Experiment
    from .models import load_model
    from .validation import compare, fit_percent

    model = load_model(args.model)
    out, rep = _check_outs([args.output, args.report], [args.model, args.file])
    # a log with gaps is scored segment by segment (each from its own estimated state), and over all
    segments, said = _read([args.file], list(model.inputs), list(model.outputs), args)
    for exp in segments:
        if abs(exp.dt - model.dt) > 1e-6 * model.dt:
            raise ParameterError(f"{args.file} is sampled at dt={exp.dt:g} s but the model has dt={model.dt:g} s; "
                                 "resample the record to the model's sample time")
    cmps = [compare(model, exp, initial_state=args.initial_state, horizon=args.horizon, offset=args.offset)
            for exp in segments]
    longest = int(np.argmax([e.n_samples for e in segments]))
    html = None
    if rep is not None:
        from .report import comparison_report

        html = comparison_report(model, segments[longest], cmps[longest], initial_state=args.initial_state)
    how = "initial state estimated" if args.initial_state == "estimate" else "from rest"
    if args.offset == "estimate":
        how += ", output offsets estimated"
    lines = []

    def scored(what: str, fits) -> str:
        return f"{what}: " + ", ".join(f"{n} {f:.2f} %" for n, f in zip(model.outputs, fits))
    for exp, cmp in zip(segments, cmps):
        lines.append(scored(f"{exp.source}: simulation fit ({how})", cmp.fit))
        if args.offset == "estimate":
            lines.append(f"{exp.source}: scored at output levels " + ", ".join(
                f"{n} {v:.6g} (model {m:.6g})" for n, v, m in zip(model.outputs, cmp.y0, model.y0)))
        if cmp.horizon is not None:
            src = "through the noise gain K" if model.noise_gain is not None else "no noise model: the simulation"
            lines.append(scored(f"{exp.source}: {cmp.horizon}-step prediction fit ({src})", cmp.prediction_fit))
    if len(segments) > 1:
        # over the samples measured (a bridged gap's fill-in is none)
        y_all = np.vstack([e.y[e.measured] for e in segments])
        lines.append(scored(f"{args.file}: simulation fit over its {len(segments)} segments",
                            fit_percent(y_all, np.vstack([c.simulated[e.measured] for e, c in zip(segments, cmps)]))))
        if rep is not None:
            lines.append(f"the report shows the longest segment, {segments[longest].source}")
    lines += [f"warning: {w}" for w in said]
    text = None
    if out is not None:
        names = [f"{n}_measured" for n in model.outputs]
        cols = [f"{n}_simulated" for n in model.outputs]
        if cmps[0].predicted is not None:
            cols += [f"{n}_predicted_{cmps[0].horizon}" for n in model.outputs]
        parts = [Experiment(e.time, e.y, np.hstack([c.simulated] + ([c.predicted] if c.predicted is not None else [])),
                            inputs=names, outputs=cols, source=str(out)).csv_text(time_column=args.time)
                 for e, c in zip(segments, cmps)]
        text = parts[0] + "".join(t.split("\n", 1)[1] for t in parts[1:])  # one header; the gaps stay gaps
    written = _write({out: text, rep: html})
    print("\n".join(lines))
    if written:
        print("wrote " + " and ".join(str(p) for p in written))
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from .data import Experiment
    from .models import load_model

    model = load_model(args.model)
    (out,) = _check_outs([args.output], [args.model, args.file])
    exp = _read_one(args.file, list(model.inputs), [], args)
    if abs(exp.dt - model.dt) > 1e-6 * model.dt:
        raise ParameterError(f"{args.file} is sampled at dt={exp.dt:g} s but the model has dt={model.dt:g} s; "
                             "resample the inputs to the model's sample time")
    y = model.simulate(exp.u)
    _write({out: Experiment(exp.time, exp.u, y, inputs=model.inputs, outputs=model.outputs,
                            source=str(out)).csv_text(time_column=args.time)})
    print(f"simulated {exp.n_samples} samples of {', '.join(model.outputs)}; wrote {out}")
    return 0


def _reduce(args: argparse.Namespace) -> int:
    from .models import load_model
    from .reduction import reduce

    model = load_model(args.model)
    (out,) = _check_outs([args.output], [args.model])
    red = reduce(model, args.order, method=args.method)
    _write({out: red.model.to_json()})
    hsv = ", ".join(f"{v:.4g}" for v in red.hankel_singular_values)
    print(f"Hankel singular values: {hsv}")
    print(str(red))
    print(f"wrote {out}")
    return 0


def _control(args: argparse.Namespace) -> int:
    import json

    from .closed_loop import capacity_step, control_study
    from .models import load_model

    model = load_model(args.model)
    plant = load_model(args.plant) if args.plant else model
    out, rep = _check_outs([args.output, args.report], [args.model, *([args.plant] if args.plant else [])])
    scenario = capacity_step(plant, seed=args.seed)
    study = control_study(model, design=args.design, reduce_to=args.reduce, reduction_method=args.reduce_method,
                          plant=plant, scenario=scenario)
    html = None
    if rep is not None:
        from .report import control_report

        html = control_report(study)
    return _finish({out: json.dumps(study.to_dict(), indent=1), rep: html}, study.summary())


def _export(args: argparse.Namespace) -> int:
    from .export import export_controller, export_model
    from .models import load_model

    if args.to == "c":
        import json

        # the header is written beside the source: neither may be an input
        out, _ = _check_outs([args.output, str(Path(args.output).with_suffix(".h"))], [args.file])
        try:
            result = json.loads(Path(args.file).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ParameterError(f"cannot read the control result {args.file}: {exc}") from None
        written = list(export_controller(result, out))
        ctrl = result["controller"]
        print(f"{ctrl['design'].upper()} controller, {len(ctrl['F'])} state(s), dt = {ctrl['dt']:g} s: "
              f"call {out.stem}_step once per sample")
    else:
        (out,) = _check_outs([args.output], [args.file])
        model = load_model(args.file)
        written = [export_model(model, out, to=args.to)]
        print(f"model of {model.n_states} states, dt = {model.dt:g} s, for {args.to}")
    print("wrote " + " and ".join(str(p) for p in written))
    return 0


def _fleet(args: argparse.Namespace) -> int:
    from .fleet import run_fleet

    res = run_fleet(args.manifest, args.output, scheduler=args.scheduler, workers=args.workers,
                    options=_identify_options(args),
                    retry_failed=args.retry_failed)
    print(res.describe())
    print(f"wrote {res.summary_csv}" + (f" and {res.summary_parquet}" if res.summary_parquet else ""))
    return 0


def _benchmark(args: argparse.Namespace) -> int:
    from .benchmark import cooling_plant

    if args.what == "fleet":
        from .benchmark.fleet import make_fleet

        out = Path(args.output)
        if out.exists() and not out.is_dir():
            raise ParameterError(f"-o {out} exists and is not a folder")
        if args.units < 1:
            raise ParameterError(f"--units must be at least 1; got {args.units}")
        man = make_fleet(out, units=args.units, seed=args.seed)
        print(f"wrote {args.units} units' step tests, {man} and {out / 'truth.json'}")
        return 0
    (out,) = _check_outs([args.output], [])
    try:
        delays = [float(v) for v in args.dead_times.split(",")]
    except ValueError:
        raise ParameterError(f"--dead-times must be two numbers in seconds; got {args.dead_times!r}") from None
    if len(delays) != 2:
        raise ParameterError(f"--dead-times needs two values (superheat, power); got {args.dead_times!r}")
    plant = cooling_plant(dt=args.dt, output_delay_s=delays)
    plant.save(out)
    print(f"wrote the cooling benchmark plant ({plant.n_states} states, dt = {plant.dt:g} s, dead times "
          f"{delays[0]:g}/{delays[1]:g} s) to {out}")
    return 0


def _pairs(text: str, what: str, *, ranges: bool = False) -> dict:
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, val = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = tuple(float(v) for v in val.split(":")) if ranges else float(val)
            if ranges and len(out[name.strip()]) != 2:
                raise ValueError
        except ValueError:
            form = "name=low:high" if ranges else "name=value"
            raise ParameterError(f"--{what} entries must look like {form}; got {item!r}") from None
    return out


def _plan(args: argparse.Namespace) -> int:
    from .models import load_model
    from .planning import plan_test

    model = load_model(args.model) if args.model else None
    taus = None
    if args.time_constants:
        try:
            taus = [float(v) for v in args.time_constants.split(",") if v.strip()]
        except ValueError:
            raise ParameterError(f"--time-constants must be numbers in seconds; got {args.time_constants!r}") from None
    inputs = _names(args.inputs, "inputs") if args.inputs else ()
    plan = plan_test(time_constants_s=taus, model=model, inputs=inputs, input_ranges=_pairs(args.range, "range",
                     ranges=True), operating_point=_pairs(args.at, "at"), noise_std=_pairs(args.noise, "noise"),
                     dead_time_s=args.dead_time)
    print(plan.table())
    return 0


def _demo(args: argparse.Namespace) -> int:
    from .benchmark import COOLING_INPUTS, COOLING_OUTPUTS, cooling_plant, simulate_step_tests
    import json

    from .benchmark.paper import reproduce_paper
    from .closed_loop import control_study
    from .identify import identify
    from .report import paper_report
    from .validation import step_fit

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ParameterError(f"--out {out} exists and is not a folder")
    t0 = time.perf_counter()
    tests = simulate_step_tests()  # the realistic test: offsets, rest 50 s, steps +2 / +5, 1500 samples
    ident = identify(tests)
    repro = reproduce_paper(seed=args.seed)
    units = dict(zip(COOLING_INPUTS + COOLING_OUTPUTS, ("%", "%", "K", "W")))
    # the chain goes on: reduce the identified model, design MPC on it, verify on the true plant
    study = control_study(ident.model, design="mpc", reduce_to=min(4, ident.model.n_states),
                          plant=cooling_plant(dt=1.0), scenario=None)
    html = paper_report(repro, ident, units=units, control=study)
    out.mkdir(parents=True, exist_ok=True)
    _write({**{out / f"{e.source}.csv": e.csv_text() for e in tests}, out / "model.json": ident.model.to_json(),
            out / "report.html": html, out / "control.json": json.dumps(study.to_dict(), indent=1)})
    fits = step_fit(ident.model, cooling_plant(dt=1.0))
    print(ident.summary())
    print("Table 1: " + ", ".join(f"{k} {v[0]:.4e} / {v[1]:.4e}" for k, v in repro.table1.items()))
    print(f"benchmark score (min unit-step fit): clean {fits.min():.4f} %, "
          f"paper noise {step_fit(repro.noisy.model, repro.plant).min():.2f} %")
    print(study.summary())
    print(f"wrote {out / 'report.html'}, {out / 'model.json'}, {out / 'control.json'} and the test records "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = _build()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        commands = {"identify": _identify, "compare": _compare, "simulate": _simulate, "reduce": _reduce, "control": _control,
                    "fleet": _fleet, "export": _export, "benchmark": _benchmark, "demo": _demo, "plan-test": _plan}
        # numerical warnings are no message for a user: where they matter, a check raises a clear error
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            warnings.filterwarnings("ignore", module="matplotlib")
            return commands[args.command](args)
    except ErakitError as exc:
        print(f"erakit: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("erakit: error: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print("erakit: error: out of memory; use a shorter record (or fewer, or a longer sample time)", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug: one line and how to report it (ERAKIT_DEBUG=1 shows the traceback)
        if os.environ.get("ERAKIT_DEBUG"):
            raise
        print(f"erakit: error: internal error {type(exc).__name__}: {str(exc)[:300]}; please report it with "
              "the command and its files (ERAKIT_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
