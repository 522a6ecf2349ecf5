"""erakit: control-ready state-space models from plant tests, by the Eigensystem Realization Algorithm.

The public API is what this module exports; implementation modules are private
in spirit (import from ``erakit``, not from its submodules, except
``erakit.benchmark``).

Layers, each importing only from those above it (private modules hold one
mechanism each and are used only by the layer below them)::

    exceptions, _progress, _version   errors, the progress line, the version
    _validation, _numerics, _tables,  argument checks and files; robust noise, least squares, the solver;
    _html                             columns from CSV, Parquet and DataFrames (pyarrow); notebook HTML
    data, models                      records (segments at gaps, resampled jitter) and state-space models (files)
    markov, hankel, indicators        Markov parameters, dead times, OKID; Hankel SVDs; modal indicators
    reduction, planning, _modal       balanced / modal reduction and channel models; test plans;
                                      the modal parameterization of the refinement
    export                            models to MATLAB (.m, .mat) and python-control; PI / LQI controllers as C
    order, _simulator                 the order from the singular values; the refinement's simulator
    era, refine, validation           ERA; the maximum-likelihood fit problem; fits and residual tests
    search, control, diagnostics      order / dead-time / structure searches; PI, LQI and MPC designs;
                                      warnings on the data and the model (feedback included)
    identify                          the pipeline (IdentifyOptions: one options object for all entry points)
    closed_loop, benchmark            closed-loop tests and margins; the cooling plant and test simulators
    fleet, plots, report, cli         Dask fleets, figures, the HTML report, the command line
"""

from ._version import __version__

from .closed_loop import ControlStudy, LoopResult, Scenario, capacity_step, control_study, simulate_loop
from .control import Interaction, Limits, LinearController, MpcController, design_lqi, design_mpc, design_pi, interaction
from .data import Experiment, Recording, TestInfo, analyze_experiment, load_csv, load_recording
from .era import EraResult, default_hankel_size, era
from .export import export_controller, export_model
from .exceptions import (
    DataError,
    ErakitError,
    ExcitationError,
    ModelError,
    ModelFileError,
    ParameterError,
    RealizationError,
)
from .hankel import HankelOperator, block_hankel, hankel_svd
from .identify import Identification, IdentifyOptions, identify
from .markov import MarkovEstimate, markov_from_experiments
from .models import Mode, ModalTable, StateSpaceModel, load_model
from .order import OrderChoice, select_order
from .planning import TestPlan, plan_test
from .reduction import HinfNorm, Reduction, hankel_singular_values, hinf_norm, reduce
from .search import SearchPolicy
from .validation import fit_percent, simulation_fit, step_fit

__all__ = sorted([
    "DataError", "EraResult", "ErakitError", "ExcitationError", "Experiment", "HankelOperator",
    "Identification", "IdentifyOptions", "MarkovEstimate", "ModalTable", "Mode", "ModelError", "ModelFileError",
    "OrderChoice", "ParameterError", "RealizationError", "SearchPolicy", "StateSpaceModel", "TestInfo", "TestPlan",
    "__version__", "analyze_experiment", "block_hankel", "default_hankel_size", "era", "fit_percent",
    "export_controller", "export_model", "hankel_svd", "identify", "load_csv", "load_model", "load_recording", "Recording", "markov_from_experiments", "plan_test", "select_order",
    "simulation_fit", "step_fit",
    "ControlStudy", "HinfNorm", "Interaction", "Limits", "LinearController", "LoopResult", "MpcController",
    "Reduction", "Scenario", "capacity_step", "control_study", "design_lqi", "design_mpc", "design_pi",
    "hankel_singular_values", "hinf_norm", "interaction", "reduce", "simulate_loop",
])
