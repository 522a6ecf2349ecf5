"""Reproduction of the founding paper's numbers on the cooling benchmark.

* Table 1: 2-norm condition numbers of the controllability and observability
  matrices, for the realization the paper used (each transfer-function entry
  realized on its own in controller-canonical form and the four stacked
  block-diagonally; for the discrete figures each entry ZOH-discretized first).
* The Hankel singular values of its Figures 9 (clean) and 10 (paper noise), from a
  1000 x 1000 block Hankel matrix of the ZOH model's Markov parameters.
* The models identified from clean and noisy step tests, for Figures 4 to 12.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..data import Experiment
from ..models import StateSpaceModel
from .plant import cooling_plant, simulate_step_tests

__all__ = ["PaperReproduction", "condition_numbers", "paper_hankel_singular_values", "reproduce_paper", "table1"]

#: The paper's Table 1 (controllability, observability), as printed.
TABLE1_PAPER = {"continuous": (8.6478e4, 5.4764e8), "discrete": (2.9896e5, 1.9499e9)}


def condition_numbers(model: StateSpaceModel) -> tuple[float, float]:
    """2-norm condition numbers of ``[B, AB, ..., A^(n-1) B]`` and ``[C; CA; ...; CA^(n-1)]``."""
    A, B, C = model.A, model.B, model.C
    n = A.shape[0]
    ctrb = [B]
    obsv = [C]
    for _ in range(n - 1):
        ctrb.append(A @ ctrb[-1])
        obsv.append(obsv[-1] @ A)
    return float(np.linalg.cond(np.hstack(ctrb))), float(np.linalg.cond(np.vstack(obsv)))


def table1() -> dict[str, tuple[float, float]]:
    """Table 1: condition numbers of the paper's realizations (and the alternative discretization).

    Returns
    -------
    dict
        ``"continuous"``, ``"discrete"`` (entries discretized, then realized: the
        paper's figures) and ``"discrete_zoh_of_continuous"`` (the continuous
        realization discretized instead, a different basis with other numbers).

    Examples
    --------
    >>> from erakit.benchmark.paper import table1
    >>> t = table1()
    >>> [f"{v:.4e}" for v in t["continuous"]]
    ['8.6478e+04', '5.4764e+08']
    >>> [f"{v:.4e}" for v in t["discrete"]]
    ['2.9896e+05', '1.9499e+09']
    """
    return {
        "continuous": condition_numbers(cooling_plant()),
        "discrete": condition_numbers(cooling_plant(dt=1.0, entrywise_discretization=True)),
        "discrete_zoh_of_continuous": condition_numbers(cooling_plant(dt=1.0)),
    }


def paper_hankel_singular_values(h: NDArray[np.float64], size: int = 1000, k: int = 12) -> NDArray[np.float64]:
    """The ``k`` largest singular values of the ``size`` x ``size`` block Hankel matrix of ``h``."""
    from ..hankel import hankel_svd

    return hankel_svd(h, size, size, k).s


@dataclass(frozen=True, eq=False)
class PaperReproduction:
    """Everything the paper-reproduction report shows.

    Attributes
    ----------
    table1 : dict
        See :func:`table1`.
    plant : StateSpaceModel
        The discrete (ZOH, dt = 1 s) plant.
    hsv_clean, hsv_noisy : ndarray
        Leading singular values of the 1000 x 1000 block Hankel matrices (Figures 9, 10).
    markov_clean, markov_noisy : ndarray, shape (L, 2, 2)
        Markov parameters from the clean and noisy step tests.
    clean, noisy : Identification
        erakit's identifications from the clean and the paper-noise step tests.
    clean_tests, noisy_tests : list of Experiment
    """

    table1: dict[str, tuple[float, float]]
    plant: StateSpaceModel
    hsv_clean: NDArray[np.float64]
    hsv_noisy: NDArray[np.float64]
    clean: object
    noisy: object
    clean_tests: list[Experiment]
    noisy_tests: list[Experiment]


def reproduce_paper(*, seed: int = 0, n_samples: int = 2051) -> PaperReproduction:
    """Run the paper's pipeline: step tests, differencing, Hankel SVD, ERA, clean and noisy.

    The tests follow the paper: unit steps on each input (here at t = 50 s after a
    rest period, the record long enough for the 1000 x 1000 block Hankel matrix),
    and for the noisy case 10 % paper noise on the Markov parameters.
    """
    from ..identify import identify

    plant = cooling_plant(dt=1.0)
    kw = dict(n_samples=n_samples, amplitudes=(1.0, 1.0))
    clean_tests = simulate_step_tests(noise="none", **kw)
    noisy_tests = simulate_step_tests(noise="paper", level=0.10, seed=seed, **kw)
    clean = identify(clean_tests)
    noisy = identify(noisy_tests)
    size = min(1000, (clean.markov.n_samples - 1) // 2)
    return PaperReproduction(
        table1=table1(), plant=plant,
        hsv_clean=paper_hankel_singular_values(clean.markov.h, size),
        hsv_noisy=paper_hankel_singular_values(noisy.markov.h, size),
        clean=clean, noisy=noisy, clean_tests=clean_tests, noisy_tests=noisy_tests)

