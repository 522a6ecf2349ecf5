"""Models to MATLAB and python-control, controllers to C: each read back equals the original."""

import re
import shutil
import subprocess

import numpy as np
import pytest

from erakit import ParameterError, StateSpaceModel, export_controller, export_model
from erakit.benchmark import cooling_plant
from erakit.closed_loop import capacity_step, control_study
from erakit.control import Limits
from erakit.cli import main


@pytest.fixture(scope="module")
def model():
    m = cooling_plant(dt=1.0, output_delay_s=(3.0, 1.0))
    rng = np.random.default_rng(0)
    K = 0.05 * rng.standard_normal((m.n_states, m.n_outputs))
    return m.replace(noise_gain=K, innovations_covariance=np.diag([0.01, 4.0]))


def _matlab_matrices(text):
    """The numeric assignments of a .m script, parsed as MATLAB would."""
    out = {}
    for name, body in re.findall(r"^(\w+) = (\[.*?\]|[-+\d.eEInf]+);", text, re.M | re.S):
        rows = [r for r in body.strip("[]").split(";")]
        out[name] = np.array([[float(v.replace("Inf", "inf")) for v in r.split()] for r in rows])
    return out


def test_matlab_script_reads_back_exactly(model, tmp_path):
    p = export_model(model, tmp_path / "plant.m", to="matlab")
    text = p.read_text()
    mats = _matlab_matrices(text)
    for key, want in [("A", model.A), ("B", model.B), ("C", model.C), ("D", model.D),
                      ("K", model.noise_gain), ("innovations_covariance", model.innovations_covariance),
                      ("u0", model.u0[:, None]), ("y0", model.y0[:, None])]:
        np.testing.assert_allclose(mats[key], want, rtol=1e-12, atol=0)
    assert mats["Ts"][0, 0] == model.dt
    assert "sys = ss(A, B, C, D, Ts);" in text
    assert "sys.InputName = {'valve', 'speed'};" in text and "sys.OutputName = {'superheat', 'power'};" in text
    assert "sys.OutputDelay = [3;\n     1];" in text and "sys.InputDelay = [0;\n     0];" in text


def test_mat_file_reads_back_exactly(model, tmp_path):
    import scipy.io

    back = scipy.io.loadmat(export_model(model, tmp_path / "plant.mat", to="mat"))
    for key, want in [("A", model.A), ("B", model.B), ("C", model.C), ("D", model.D), ("K", model.noise_gain)]:
        np.testing.assert_array_equal(back[key], want)
    assert back["Ts"][0, 0] == 1.0 and back["OutputDelay"].ravel().tolist() == [3.0, 1.0]
    assert [str(v[0]) for v in back["InputName"].ravel()] == ["valve", "speed"]
    np.testing.assert_array_equal(back["y0"].ravel(), model.y0)


def test_python_snippet_builds_the_same_system(model, tmp_path):
    control = pytest.importorskip("control")
    p = export_model(model, tmp_path / "plant.py", to="python")
    ns = {}
    exec(p.read_text(), ns)
    np.testing.assert_array_equal(ns["sys"].A, model.A)
    d = model.with_delays_as_states()
    np.testing.assert_array_equal(ns["sys_delayed"].A, d.A)
    np.testing.assert_array_equal(ns["sys_delayed"].C, d.C)
    assert ns["sys"].dt == 1.0 and list(ns["sys"].input_labels) == ["valve", "speed"]
    # the delayed system's step response is the model's (delays included)
    t, y = control.step_response(ns["sys_delayed"], T=np.arange(60.0))
    np.testing.assert_allclose(y[0, 0], model.step_response(60)[:, 0, 0], atol=1e-12)


def test_continuous_models_are_refused(tmp_path):
    m = StateSpaceModel([[-1.0]], [[1.0]], [[1.0]], [[0.0]], dt=0.0)
    from erakit import ModelError

    with pytest.raises(ModelError, match="c2d"):
        export_model(m, tmp_path / "x.m", to="matlab")
    with pytest.raises(ParameterError, match="'matlab', 'mat', 'python'"):
        export_model(m, tmp_path / "x.m", to="simulink")


@pytest.fixture(scope="module", params=["pi", "lqi"])
def study(request):
    plant = cooling_plant(dt=1.0, output_delay_s=(2.0, 0.0))
    return control_study(plant, design=request.param, plant=plant, scenario=capacity_step(plant))


HARNESS = r"""
#include <stdio.h>
#include "NAME.h"
int main(void) {
    NAME_state st;
    double r[NY], y[NY], u[NU];
    int j;
    NAME_reset(&st);
    while (1) {
        for (j = 0; j < NY; ++j) if (scanf("%lf", &r[j]) != 1) return 0;
        for (j = 0; j < NY; ++j) if (scanf("%lf", &y[j]) != 1) return 1;
        NAME_step(&st, r, y, u);
        for (j = 0; j < NU; ++j) printf("%.17g ", u[j]);
        printf("\n");
    }
}
"""


def test_c_controller_matches_the_python_controller(study, tmp_path):
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.skip("no C compiler (gcc or cc) on this machine")
    res = study.to_dict()
    c, h = export_controller(res, tmp_path / "superheat_ctrl.c")
    assert h.name == "superheat_ctrl.h" and "malloc" not in c.read_text() + h.read_text()
    p, q = 2, 2
    (tmp_path / "main.c").write_text(HARNESS.replace("NAME", "superheat_ctrl").replace("NY", str(p))
                                     .replace("NU", str(q)))
    exe = tmp_path / "ctrl"
    subprocess.run([gcc, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror", "-o", str(exe), str(tmp_path / "main.c"), str(c),
                    "-lm"], check=True, capture_output=True)
    # references that step hard (the rate and range limits engage: the anti-windup path runs)
    ctrl = study.controller
    y0, N = ctrl.y0, 600
    rng = np.random.default_rng(1)
    r = np.tile(y0, (N, 1))
    r[50:, 1] += 0.6 * y0[1]
    r[300:, 0] -= 3.0
    y = y0 + np.cumsum(rng.normal(size=(N, p)) * [0.05, 5.0], axis=0)
    text = "\n".join(" ".join(f"{v:.17g}" for v in np.r_[rk, yk]) for rk, yk in zip(r, y))
    out = subprocess.run([str(exe)], input=text, capture_output=True, text=True, check=True).stdout
    u_c = np.array([[float(v) for v in line.split()] for line in out.splitlines()])
    scen = study.scenario
    lim = Limits(scen.u_min, scen.u_max, scen.rate_max, scen.y_min)
    ctrl.reset()
    u_prev, u_py, clipped = ctrl.u0.copy(), np.zeros((N, q)), 0
    for k in range(N):
        uc = ctrl.command(r[k] - y0, y[k] - y0) + ctrl.u0
        ua = lim.clip(uc, u_prev, ctrl.dt)
        clipped += int(np.any(np.abs(ua - uc) > 1e-9))
        ctrl.commit(ua - ctrl.u0)
        u_py[k] = u_prev = ua
    assert clipped > 10  # the limits were active: the comparison covers the anti-windup
    np.testing.assert_allclose(u_c, u_py, rtol=0, atol=1e-9 * np.max(np.abs(u_py)))


def test_export_cli(model, tmp_path, capsys):
    mfile = tmp_path / "m.json"
    model.save(mfile)
    assert main(["export", str(mfile), "--to", "matlab", "-o", str(tmp_path / "p.m")]) == 0
    assert "wrote" in capsys.readouterr().out
    # an MPC result cannot become C, and says what can
    assert main(["export", str(mfile), "--to", "c", "-o", str(tmp_path / "c.c")]) == 2
    assert "erakit-control-result/1" in capsys.readouterr().err
    assert main(["export", str(mfile), "--to", "mat", "-o", str(mfile)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is also an input" in err
