"""erakit: control-ready state-space models from plant tests, by the Eigensystem Realization Algorithm.

The public API is what this module exports; implementation modules are private
in spirit (import from ``erakit``, not from its submodules, except
``erakit.benchmark``).

Layers, each importing only from those above it::

    exceptions, _validation      errors and argument checks
    data, models                 experiments (CSV) and state-space models (files)
    markov                       Markov parameters from step / impulse tests
    hankel, indicators           Hankel matrices and their SVD; modal indicators
    era, order                   the realization and its order choice
    validation, identify         fits; the whole pipeline
    benchmark                    the cooling plant and test simulators (data, models only)
    plots, report, cli           figures, the HTML report, the command line
"""

__version__ = "0.1.0"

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
from .validation import fit_percent, simulation_fit, step_fit

__all__ = sorted([
    "DataError", "EraResult", "ErakitError", "ExcitationError", "Experiment", "HankelOperator",
    "Identification", "MarkovEstimate", "ModalTable", "Mode", "ModelError", "ModelFileError",
    "OrderChoice", "ParameterError", "RealizationError", "StateSpaceModel", "TestInfo", "TestPlan",
    "__version__", "analyze_experiment", "block_hankel", "default_hankel_size", "era", "fit_percent",
    "hankel_svd", "identify", "load_csv", "load_model", "markov_from_experiments", "plan_test", "select_order",
    "simulation_fit", "step_fit",
])
