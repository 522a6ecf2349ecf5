"""erakit: control-ready state-space models from plant tests, by the Eigensystem Realization Algorithm.

The public API is what this module exports; implementation modules are private
in spirit (import from ``erakit``, not from its submodules, except
``erakit.benchmark``).

Layers, each importing only from those above it::

    exceptions, _validation      errors and argument checks
    data, models                 experiments (CSV) and state-space models (files)
    markov                       Markov parameters from step / impulse tests
    hankel, indicators           Hankel matrices and their SVD; modal indicators
    reduction                    balanced / DC-matched / modal reduction, H-infinity norm
    era, order                   the realization and its order choice
    validation, identify         fits; the whole pipeline
    control                      RGA pairing; PI (SIMC), LQI and MPC (OSQP) designs
    closed_loop, benchmark       closed-loop tests and margins; the cooling plant and test simulators
    plots, report, cli           figures, the HTML report, the command line
"""

__version__ = "0.1.0"

from .closed_loop import ControlStudy, LoopResult, Scenario, capacity_step, control_study, simulate_loop
from .control import Interaction, Limits, LinearController, MpcController, design_lqi, design_mpc, design_pi, interaction
from .data import Experiment, TestInfo, analyze_experiment, load_csv
from .era import EraResult, default_hankel_size, era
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
from .identify import Identification, identify
from .markov import MarkovEstimate, markov_from_experiments
from .models import Mode, ModalTable, StateSpaceModel, load_model
from .order import OrderChoice, select_order
from .planning import TestPlan, plan_test
from .reduction import HinfNorm, Reduction, hankel_singular_values, hinf_norm, reduce
from .validation import fit_percent, simulation_fit, step_fit

__all__ = sorted([
    "DataError", "EraResult", "ErakitError", "ExcitationError", "Experiment", "HankelOperator",
    "Identification", "MarkovEstimate", "ModalTable", "Mode", "ModelError", "ModelFileError",
    "OrderChoice", "ParameterError", "RealizationError", "StateSpaceModel", "TestInfo", "TestPlan",
    "__version__", "analyze_experiment", "block_hankel", "default_hankel_size", "era", "fit_percent",
    "hankel_svd", "identify", "load_csv", "load_model", "markov_from_experiments", "plan_test", "select_order",
    "simulation_fit", "step_fit",
    "ControlStudy", "HinfNorm", "Interaction", "Limits", "LinearController", "LoopResult", "MpcController",
    "Reduction", "Scenario", "capacity_step", "control_study", "design_lqi", "design_mpc", "design_pi",
    "hankel_singular_values", "hinf_norm", "interaction", "reduce", "simulate_loop",
])
