"""The public surface is pinned, and imports flow one way down the layers."""

import ast
from pathlib import Path

import numpy as np

import erakit

SRC = Path(erakit.__file__).parent

PUBLIC = [
    "DataError", "EraResult", "ErakitError", "ExcitationError", "Experiment", "HankelOperator",
    "Identification", "IdentifyOptions", "MarkovEstimate", "ModalTable", "Mode", "ModelError", "ModelFileError",
    "OrderChoice", "ParameterError", "RealizationError", "SearchPolicy", "StateSpaceModel", "TestInfo", "TestPlan",
    "__version__", "analyze_experiment", "block_hankel", "default_hankel_size", "era", "fit_percent",
    "export_controller", "export_model", "hankel_svd", "identify", "load_csv", "load_model", "load_recording", "Recording", "markov_from_experiments",
    "plan_test", "select_order",
    "simulation_fit", "step_fit",
    # reduction and control
    "ControlStudy", "HinfNorm", "Interaction", "Limits", "LinearController", "LoopResult", "MpcController",
    "Reduction", "Scenario", "capacity_step", "control_study", "design_lqi", "design_mpc", "design_pi",
    "hankel_singular_values", "hinf_norm", "interaction", "reduce", "simulate_loop",
]

# each module may import only from modules of a lower layer number
LAYERS = {
    "exceptions": 0, "_progress": 0, "_version": 0, "_validation": 1, "_numerics": 1, "_tables": 1, "_html": 1, "data": 2, "models": 2,
    "markov": 3, "hankel": 3, "indicators": 3, "planning": 3, "reduction": 3, "_modal": 3, "order": 4,
    "_simulator": 4, "_predictor": 4, "era": 5, "refine": 5, "validation": 5, "search": 6, "control": 6, "diagnostics": 6,
    "identify": 7,
    "closed_loop": 8, "benchmark": 8, "export": 3, "fleet": 9, "plots": 9, "report": 10, "cli": 11,
}
ROOT = SRC.parents[1]


def test_public_api_is_pinned():
    assert erakit.__all__ == sorted(PUBLIC)
    for name in erakit.__all__:
        assert hasattr(erakit, name)


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level >= 1 and node.module:
            yield node.module.split(".")[0], node.level
        elif isinstance(node, ast.ImportFrom) and node.level >= 1:
            for a in node.names:
                yield a.name, node.level


def test_imports_flow_one_way():
    for path in SRC.rglob("*.py"):
        rel = path.relative_to(SRC)
        mod = rel.parts[0].removesuffix(".py")
        if mod == "__init__":
            continue
        here = LAYERS[mod]
        for target, level in _imports(path):
            if mod == "benchmark" and level == 1:
                continue  # inside the benchmark package
            if target == "__version__" or target not in LAYERS:
                continue
            allowed = LAYERS[target] < here or (mod == "benchmark" and target in ("identify", "hankel"))
            assert allowed, f"{rel} imports {target} (layer {LAYERS[target]} >= {here})"


def test_every_module_has_a_layer():
    mods = {p.relative_to(SRC).parts[0].removesuffix(".py") for p in SRC.rglob("*.py")} - {"__init__", "__pycache__"}
    assert mods == set(LAYERS)


def test_no_module_imports_another_modules_private_name():
    # private modules (_validation, _modal, ...) are fine; a private *name* from any module is not
    files = [*SRC.rglob("*.py"), *(ROOT / "tests").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")]
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                bad = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                assert not bad, f"{path.relative_to(ROOT)} imports {bad} from {node.module}"


def test_matplotlib_and_control_are_lazy():
    import subprocess
    import sys
    code = "import erakit, sys; print('matplotlib' in sys.modules, 'control' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_notebook_summaries_show_what_the_report_shows():
    from erakit.benchmark import cooling_plant, simulate_step_tests
    from erakit.closed_loop import capacity_step, control_study

    ident = erakit.identify(simulate_step_tests(noise="measurement", level=0.02, seed=0))
    page = ident._repr_html_()
    m = ident.model
    assert f"Order {m.n_states}" in page and ident.era.order.reason.split(";")[0] in page
    assert page.count("<circle") == min(40, ident.era.singular_values.size)  # the Hankel values, inline
    assert f"{m.modes()[0].time_constant_s:.4g}" in page and f"{m.dc_gain()[1, 1]:.4g}" in page
    assert f"{ident.fits[0, 0]:.2f} %" in page and "step_valve: step of +2 on valve" in page
    noisy = m.replace(noise_gain=np.zeros((m.n_states, 2)), innovations_covariance=np.eye(2))
    assert "innovations std superheat 1, power 1" in noisy._repr_html_()
    plant = cooling_plant(dt=1.0)
    study = control_study(plant, design="pi", plant=plant, scenario=capacity_step(plant))
    html = study._repr_html_()
    assert all(row[0] in html and row[1] in html for row in study.table())
