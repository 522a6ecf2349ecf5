"""Models and controllers out, to the tools their users design and run on.

* :func:`export_model`: a MATLAB script building ``ss(A, B, C, D, Ts)`` with the signal names,
  the operating point and the dead times (``InputDelay``/``OutputDelay``, in samples as MATLAB
  counts them for a discrete model); a ``.mat`` file of the same (``scipy.io.savemat``); or a
  python-control snippet.
* :func:`export_controller`: a PI or LQI controller as plain C (a header and a source file):
  the discrete state-space update, the operating point, the input limits and the anti-windup as
  designed and tested (the controller's state sees the applied, limited input), no dynamic memory.

Every number is written with 17 significant digits, so each format reads back to the same
doubles.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._validation import check_choice, write_all, write_atomic
from ._version import __version__
from .exceptions import ModelError, ParameterError
from .models import StateSpaceModel

__all__ = ["MODEL_FORMATS", "export_controller", "export_model"]

#: The targets of :func:`export_model`.
MODEL_FORMATS = ("matlab", "mat", "python")


def _num(v: float) -> str:
    if np.isposinf(v):
        return "Inf"
    if np.isneginf(v):
        return "-Inf"
    return repr(float(v)) if float(v) != int(v) or abs(v) >= 1e16 else f"{int(v)}"


def _matlab_matrix(M: NDArray[np.float64]) -> str:
    M = np.atleast_2d(M)
    if M.size == 0:
        return f"zeros({M.shape[0]}, {M.shape[1]})"
    rows = [" ".join(_num(v) for v in row) for row in M]
    return "[" + ";\n     ".join(rows) + "]"


def _matlab_cell(names: Sequence[str]) -> str:
    return "{" + ", ".join("'" + n.replace("'", "''") + "'" for n in names) + "}"


def matlab_script(model: StateSpaceModel) -> str:
    """A MATLAB script that builds the model as ``sys`` (Control System Toolbox ``ss``)."""
    _discrete(model)
    lines = [f"% erakit {__version__}: a discrete state-space model, {model.n_states} states, dt = {model.dt:g} s",
             "% x[k+1] = A x[k] + B (u[k] - u0),  y[k] = C x[k] + D (u[k] - u0) + y0  (dead times in samples)",
             f"A = {_matlab_matrix(model.A)};", f"B = {_matlab_matrix(model.B)};",
             f"C = {_matlab_matrix(model.C)};", f"D = {_matlab_matrix(model.D)};",
             f"Ts = {_num(model.dt)};",
             "sys = ss(A, B, C, D, Ts);",
             f"sys.InputName = {_matlab_cell(model.inputs)};",
             f"sys.OutputName = {_matlab_cell(model.outputs)};",
             f"sys.InputDelay = {_matlab_matrix(model.input_delay[:, None].astype(float))};",
             f"sys.OutputDelay = {_matlab_matrix(model.output_delay[:, None].astype(float))};",
             "% the operating point: the model maps u - u0 to y - y0",
             f"u0 = {_matlab_matrix(model.u0[:, None])};", f"y0 = {_matlab_matrix(model.y0[:, None])};"]
    if model.noise_gain is not None:
        lines += ["% noise model (innovations form): x[k+1] = A x[k] + B u[k] + K e[k], y[k] = C x[k] + D u[k] + e[k]",
                  f"K = {_matlab_matrix(model.noise_gain)};",
                  f"innovations_covariance = {_matlab_matrix(model.innovations_covariance)};"]
    return "\n".join(lines) + "\n"


def _mat_dict(model: StateSpaceModel) -> dict[str, Any]:
    out: dict[str, Any] = {
        "A": model.A, "B": model.B, "C": model.C, "D": model.D, "Ts": float(model.dt),
        "InputName": np.array(list(model.inputs), dtype=object), "OutputName": np.array(list(model.outputs), dtype=object),
        "InputDelay": model.input_delay.astype(float)[:, None], "OutputDelay": model.output_delay.astype(float)[:, None],
        "u0": model.u0[:, None], "y0": model.y0[:, None],
        "description": f"erakit {__version__}: sys = ss(A, B, C, D, Ts) about the operating point (u0, y0); "
                       "delays in samples",
    }
    if model.noise_gain is not None:
        out["K"] = model.noise_gain
        out["innovations_covariance"] = model.innovations_covariance
    return out


def python_snippet(model: StateSpaceModel) -> str:
    """A python-control snippet that builds the model as ``sys`` (dead times realized as states)."""
    _discrete(model)

    def arr(M):
        return "np.array(" + repr(np.atleast_2d(M).tolist()) + ")"
    lines = [f"# erakit {__version__}: a discrete state-space model, {model.n_states} states, dt = {model.dt:g} s",
             "# the model maps u - u0 to y - y0 (the operating point below)",
             "import numpy as np", "import control", "",
             f"A = {arr(model.A)}", f"B = {arr(model.B)}", f"C = {arr(model.C)}", f"D = {arr(model.D)}",
             f"dt = {model.dt!r}", f"u0 = np.array({model.u0.tolist()!r})", f"y0 = np.array({model.y0.tolist()!r})",
             f"inputs, outputs = {list(model.inputs)!r}, {list(model.outputs)!r}",
             "sys = control.ss(A, B, C, D, dt, inputs=inputs, outputs=outputs)"]
    if model.has_delays:
        d = model.with_delays_as_states()
        lines += [f"# dead times (samples): inputs {model.input_delay.tolist()}, outputs {model.output_delay.tolist()};",
                  "# python-control carries none, so here they are realized exactly as extra states",
                  f"sys_delayed = control.ss({arr(d.A)},\n                          {arr(d.B)},\n"
                  f"                          {arr(d.C)},\n                          {arr(d.D)},\n"
                  "                          dt, inputs=inputs, outputs=outputs)"]
    if model.noise_gain is not None:
        lines += ["# noise model (innovations form): x+ = A x + B u + K e, y = C x + D u + e",
                  f"K = {arr(model.noise_gain)}", f"innovations_covariance = {arr(model.innovations_covariance)}"]
    return "\n".join(lines) + "\n"


def _discrete(model: StateSpaceModel) -> None:
    if not isinstance(model, StateSpaceModel):
        raise ParameterError(f"expected a StateSpaceModel; got {type(model).__name__}")
    if not model.is_discrete:
        raise ModelError("export writes discrete models; discretize it first with model.c2d(dt)")


def export_model(model: StateSpaceModel, path: str | os.PathLike[str], *, to: str) -> Path:
    """Write ``model`` for MATLAB (``to="matlab"``: a ``.m`` script; ``"mat"``: a ``.mat`` file)
    or python-control (``"python"``: a snippet), atomically.

    Examples
    --------
    >>> import tempfile, pathlib, scipy.io
    >>> from erakit import StateSpaceModel, export_model
    >>> m = StateSpaceModel([[0.9]], [[1.0]], [[0.5]], [[0.0]], dt=2.0, inputs=["valve"], outputs=["temp"])
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = export_model(m, pathlib.Path(d) / "plant.mat", to="mat")
    ...     back = scipy.io.loadmat(p)
    >>> float(back["A"][0, 0]), float(back["Ts"][0, 0]), str(back["InputName"][0][0][0])
    (0.9, 2.0, 'valve')
    """
    check_choice(to, "to", MODEL_FORMATS)
    content = {"matlab": matlab_script, "mat": mat_bytes, "python": python_snippet}[to](model)
    return write_atomic(Path(path), content)


def mat_bytes(model: StateSpaceModel) -> bytes:
    """The model as a MATLAB ``.mat`` file (version 5): A, B, C, D, Ts, names, delays, u0, y0."""
    import io

    import scipy.io

    _discrete(model)
    buf = io.BytesIO()
    scipy.io.savemat(buf, _mat_dict(model), oned_as="column")
    return buf.getvalue()


# ------------------------------------------------------------------ C controllers
_C_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _c_array(name: str, M: NDArray[np.float64]) -> str:
    M = np.atleast_2d(np.asarray(M, float))
    if M.size == 0:  # C has no empty arrays: one unused element keeps the declaration valid
        return f"static const double {name}[1][1] = {{{{0.0}}}};"
    rows = ",\n    ".join("{" + ", ".join(_c_num(v) for v in row) + "}" for row in M)
    return f"static const double {name}[{M.shape[0]}][{M.shape[1]}] = {{\n    {rows}}};"


def _c_num(v: float) -> str:
    if np.isposinf(v):
        return "INFINITY"
    if np.isneginf(v):
        return "-INFINITY"
    return f"{float(v):.17g}" + ("" if any(c in f"{float(v):.17g}" for c in ".en") else ".0")


def c_controller(controller: Mapping[str, Any], limits: Mapping[str, Sequence[float]], *,
                 name: str) -> tuple[str, str]:
    """The header and source text of a linear controller (an ``erakit-controller/1`` mapping with
    its anti-windup matrices ``F, G, H``) with absolute input limits ``u_min, u_max, rate_max``."""
    if not _C_NAME.fullmatch(name):
        raise ParameterError(f"the C name {name!r} is not a C identifier; name the file with letters, digits "
                             "and underscores")
    F, G, H, Ck, Dk = (np.atleast_2d(np.asarray(controller[k], float)) for k in ("F", "G", "H", "Ck", "Dk"))
    n, q = F.shape[0], Ck.shape[0] if Ck.size else Dk.shape[0]
    p = Dk.shape[1] // 2
    u0, y0 = np.asarray(controller["u0"], float), np.asarray(controller["y0"], float)
    u_min, u_max, rate = (np.asarray(limits[k], float) for k in ("u_min", "u_max", "rate_max"))
    dt = float(controller["dt"])
    up = name.upper()
    ins = ", ".join(n_[2:] for n_ in controller["controller_inputs"][p:])
    outs = ", ".join(n_[2:] for n_ in controller["controller_outputs"])
    header = f"""/* {name}.h: a {controller['design'].upper()} controller exported by erakit {__version__}.
 *
 * Call {name}_step once per sample (dt = {dt:g} s) with the references and the measured
 * outputs ({ins}) in their own units; it returns the inputs to apply ({outs}), within their
 * range and rate limits. The controller's state sees the applied, limited input (anti-windup).
 * No dynamic memory; one {name}_state per controlled machine.
 */
#ifndef {up}_H
#define {up}_H

#define {up}_N_STATES {n}
#define {up}_N_INPUTS {q}   /* plant inputs: the controller's commands */
#define {up}_N_OUTPUTS {p}  /* plant outputs: references and measurements */
#define {up}_DT {dt!r}

typedef struct {{
    double s[{max(n, 1)}];      /* controller state */
    double u_prev[{q}];  /* the inputs applied at the previous sample (for the rate limits) */
}} {name}_state;

/* At rest at the operating point (inputs u0, outputs y0). */
void {name}_reset({name}_state *st);

/* One sample: r[{p}] references and y[{p}] measurements in; u[{q}] inputs out (all absolute units). */
void {name}_step({name}_state *st, const double r[{p}], const double y[{p}], double u[{q}]);

#endif
"""
    source = f"""/* {name}.c: generated by erakit {__version__}; see {name}.h. */
#include <math.h>
#include "{name}.h"

/* u_cmd = Ck s + Dk w,  s+ = F s + G w + H (u_applied - u0),  w = [r - y0; y - y0] */
{_c_array(f"{name}_F", F)}
{_c_array(f"{name}_G", G)}
{_c_array(f"{name}_H", H)}
{_c_array(f"{name}_Ck", Ck)}
{_c_array(f"{name}_Dk", Dk)}
{_c_array(f"{name}_u0", u0[None, :])}
{_c_array(f"{name}_y0", y0[None, :])}
{_c_array(f"{name}_u_min", u_min[None, :])}
{_c_array(f"{name}_u_max", u_max[None, :])}
{_c_array(f"{name}_rate_max", rate[None, :])}

void {name}_reset({name}_state *st)
{{
    int i;
    for (i = 0; i < {max(n, 1)}; ++i) st->s[i] = 0.0;
    for (i = 0; i < {q}; ++i) st->u_prev[i] = {name}_u0[0][i];
}}

void {name}_step({name}_state *st, const double r[{p}], const double y[{p}], double u[{q}])
{{
    double w[{2 * p}], du[{q}], s_next[{max(n, 1)}];
    int i, j;
    for (j = 0; j < {p}; ++j) {{
        w[j] = r[j] - {name}_y0[0][j];
        w[{p} + j] = y[j] - {name}_y0[0][j];
    }}
    for (i = 0; i < {q}; ++i) {{
        double c = {name}_u0[0][i], lo, hi;
        for (j = 0; j < {n}; ++j) c += {name}_Ck[i][j] * st->s[j];
        for (j = 0; j < {2 * p}; ++j) c += {name}_Dk[i][j] * w[j];
        lo = st->u_prev[i] - {name}_rate_max[0][i] * {name.upper()}_DT;
        hi = st->u_prev[i] + {name}_rate_max[0][i] * {name.upper()}_DT;
        if (c < lo) c = lo;
        if (c > hi) c = hi;
        if (c < {name}_u_min[0][i]) c = {name}_u_min[0][i];
        if (c > {name}_u_max[0][i]) c = {name}_u_max[0][i];
        u[i] = c;
        du[i] = c - {name}_u0[0][i];
    }}
    for (i = 0; i < {n}; ++i) {{
        double v = 0.0;
        for (j = 0; j < {n}; ++j) v += {name}_F[i][j] * st->s[j];
        for (j = 0; j < {2 * p}; ++j) v += {name}_G[i][j] * w[j];
        for (j = 0; j < {q}; ++j) v += {name}_H[i][j] * du[j];
        s_next[i] = v;
    }}
    for (i = 0; i < {n}; ++i) st->s[i] = s_next[i];
    for (i = 0; i < {q}; ++i) st->u_prev[i] = u[i];
}}
"""
    return header, source


def controller_limits(result: Any) -> tuple[Mapping[str, Any], dict[str, list[float]]]:
    """The linear controller of an ``erakit control`` result and the input limits it was tested with."""
    if not isinstance(result, Mapping) or result.get("format") != "erakit-control-result/1":
        raise ParameterError("expected the result file of 'erakit control' (format erakit-control-result/1)")
    ctrl = result.get("controller")
    if not isinstance(ctrl, Mapping):
        raise ParameterError("the control result holds no controller")
    if ctrl.get("design") == "mpc":
        raise ParameterError("an MPC controller solves a QP each sample and is no linear map; export --to c "
                             "writes PI and LQI controllers (design one with erakit control --design lqi)")
    if not all(k in ctrl for k in ("F", "G", "H", "Ck", "Dk", "u0", "y0", "dt", "controller_inputs")):
        raise ParameterError("the control result has no anti-windup matrices F, G, H (an older file?); "
                             "run erakit control again")
    scen = result.get("scenario") or {}
    q = len(ctrl["u0"])
    limits = {}
    for k, none in (("u_min", -np.inf), ("u_max", np.inf), ("rate_max", np.inf)):
        vals = scen.get(k, [None] * q)
        if not isinstance(vals, list) or len(vals) != q:
            raise ParameterError(f"the control result's scenario.{k} must hold {q} numbers")
        limits[k] = [none if v is None else float(v) for v in vals]
    return ctrl, limits


def export_controller(result: Mapping[str, Any], path: str | os.PathLike[str], *, to: str = "c") -> tuple[Path, Path]:
    """Write the controller of an ``erakit control`` result as C: ``path`` (``.c``) and the header
    beside it (``.h``), both or neither; the C names start with the file's stem.

    Parameters
    ----------
    result : mapping
        The ``erakit-control-result/1`` object (the JSON that ``erakit control -o`` writes, or
        ``ControlStudy.to_dict()``): a PI or LQI controller and the scenario's input limits.
    path : path-like
        The ``.c`` file to write.
    to : {"c"}
        The target language.
    """
    check_choice(to, "to", ("c",))
    path = Path(path)
    if path.suffix != ".c":
        raise ParameterError(f"name the C source file with .c (got {path.name}); the header is written beside it")
    ctrl, limits = controller_limits(result)
    header, source = c_controller(ctrl, limits, name=path.stem)
    h, c = write_all({path.with_suffix(".h"): header, path: source})
    return c, h
