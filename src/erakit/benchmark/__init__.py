"""Built-in benchmark plants: the cooling machine of the founding paper and a light structure.

The cooling plant (:func:`cooling_plant`) and its test simulators
(:func:`simulate_step_tests`, :func:`simulate_impulse_tests`) follow
``benchmark.md``; :mod:`erakit.benchmark.paper` reproduces the paper's tables and
figures; :func:`structure_model` is a lightly damped 3x3 structure for modal tests.
"""

from .plant import (
    COOLING_INPUTS,
    COOLING_OPERATING_POINT,
    COOLING_OUTPUTS,
    COOLING_TIME_CONSTANTS_S,
    cooling_entries,
    cooling_plant,
    simulate_closed_loop_test,
    simulate_impulse_tests,
    simulate_random_binary_test,
    simulate_staggered_test,
    simulate_step_tests,
)
from .structure import STRUCTURE_DAMPING, STRUCTURE_FREQUENCIES_HZ, STRUCTURE_SHAPES, simulate_hammer_tests, structure_model

__all__ = sorted([
    "COOLING_INPUTS", "COOLING_OPERATING_POINT", "COOLING_OUTPUTS", "COOLING_TIME_CONSTANTS_S",
    "STRUCTURE_DAMPING", "STRUCTURE_FREQUENCIES_HZ", "STRUCTURE_SHAPES", "cooling_entries", "cooling_plant",
    "simulate_closed_loop_test", "simulate_hammer_tests", "simulate_impulse_tests", "simulate_random_binary_test",
    "simulate_staggered_test", "simulate_step_tests", "structure_model",
])
