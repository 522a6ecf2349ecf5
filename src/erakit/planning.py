"""Plan the next plant test: sampling time, record length, rest period, step sizes, order of tests.

The rules, each stated in the plan's sentences:

* **Sampling time**: about a tenth of the fastest time constant (or a twentieth of the
  fastest period), rounded down to 1, 2 or 5 x 10^k seconds; also no coarser than the
  dead time, so it is resolved in whole samples.
* **Rest period** before each step: enough samples to measure the operating point to
  a tenth of the noise (100 samples), and at least half the slowest time constant, so
  the plant is seen at rest.
* **Record after the step**: 7 slowest time constants (the response is within 0.1 % of
  steady state), plus the dead time.
* **Step size**: large enough that the steady change is at least 50 noise standard
  deviations on every output (with a model), and inside the input's range from the
  operating point, with a margin; larger steps beat longer records against noise, as
  long as the plant stays linear (stay within about 10 % of the range).
* **Order**: one record per input, each input stepped alone, the others held; repeat
  each step once in the other direction if time allows (the average halves the noise
  variance and shows nonlinearity).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .exceptions import ParameterError
from .models import StateSpaceModel

__all__ = ["TestPlan", "plan_test"]


@dataclass(frozen=True)
class TestPlan:
    """A recommended step-test protocol.

    Attributes
    ----------
    sample_time_s, rest_s, record_s : float
        Sampling time, rest period before each step, and record length after it.
    step_sizes : dict
        Recommended step per input, in input units.
    n_samples : int
        Samples per record (rest + record).
    sentences : tuple of str
        Why, in plain words, one sentence per recommendation.
    """

    __test__ = False

    sample_time_s: float
    rest_s: float
    record_s: float
    step_sizes: Mapping[str, float]
    n_samples: int
    sentences: tuple[str, ...]

    def table(self) -> str:
        """The plan as a short text table followed by the sentences."""
        rows = [("sample time", f"{self.sample_time_s:g} s"), ("rest before each step", f"{self.rest_s:g} s"),
                ("record after each step", f"{self.record_s:g} s"), ("samples per record", f"{self.n_samples}")]
        rows += [(f"step on {k}", f"{v:+.4g}") for k, v in self.step_sizes.items()]
        w = max(len(a) for a, _ in rows)
        return "\n".join([f"{a:<{w}}  {b}" for a, b in rows] + [""] + [f"- {s}" for s in self.sentences])


def _nice_floor(x: float) -> float:
    """Largest of 1, 2, 5 x 10^k not above x."""
    k = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10 ** k <= x * (1 + 1e-12):
            return float(m * 10 ** k)
    return float(10 ** k)


def plan_test(*, time_constants_s: Sequence[float] | None = None, model: StateSpaceModel | None = None,
              noise_std: Mapping[str, float] | None = None, noise_level: float = 0.02,
              inputs: Sequence[str] = (), input_ranges: Mapping[str, tuple[float, float]] | None = None,
              operating_point: Mapping[str, float] | None = None, dead_time_s: float = 0.0) -> TestPlan:
    """Recommend a step test from rough time constants or a first model.

    Parameters
    ----------
    time_constants_s : sequence of float, optional
        Rough time constants of the plant in seconds (or give ``model``).
    model : StateSpaceModel, optional
        A first model: its modes, dead times and DC gains are used.
    noise_std : mapping output -> std, optional
        Sensor noise in output units (with ``model``: sizes the steps).
    noise_level : float
        Without absolute noise figures: the noise as a fraction of the steady step
        change, used to say what accuracy to expect.
    inputs : sequence of str
        Input names (default from the model, else ``u1, u2, ...`` from the ranges).
    input_ranges : mapping input -> (low, high), optional
        Absolute input limits.
    operating_point : mapping input -> value, optional
        Where the plant rests during the test.
    dead_time_s : float
        Longest dead time, if known.

    Examples
    --------
    >>> from erakit import plan_test
    >>> plan = plan_test(time_constants_s=[26, 45, 60, 68, 80, 90], inputs=["valve", "speed"],
    ...                  input_ranges={"valve": (0, 100), "speed": (0, 100)},
    ...                  operating_point={"valve": 40, "speed": 55})
    >>> plan.sample_time_s, plan.record_s, dict(plan.step_sizes)
    (2.0, 630.0, {'valve': 10.0, 'speed': 10.0})
    """
    taus: list[float] = []
    periods: list[float] = []
    if model is not None:
        m = model if model.is_discrete else model.c2d(1.0)
        for mode in m.modes():
            if mode.kind == "real" and mode.time_constant_s and mode.time_constant_s > 0:
                taus.append(mode.time_constant_s)
            elif mode.kind == "complex":
                periods.append(1 / mode.frequency_hz)
                taus.append(1 / (2 * math.pi * mode.frequency_hz * max(mode.damping_ratio, 1e-3)))
        dead_time_s = max(dead_time_s, float(np.max(np.r_[m.input_delay_s, 0.0]) + np.max(np.r_[m.output_delay_s, 0.0])))
        inputs = inputs or m.inputs
    if time_constants_s is not None:
        taus += [float(t) for t in time_constants_s]
    if not taus:
        raise ParameterError("plan_test needs rough time constants (time_constants_s) or a first model")
    if any(not t > 0 for t in taus):
        raise ParameterError(f"time constants must be positive seconds; got {list(time_constants_s or [])}")
    tmin, tmax = min(taus), max(taus)
    ts = tmin / 10
    if periods:
        ts = min(ts, min(periods) / 20)
    if dead_time_s > 0:
        ts = min(ts, dead_time_s)
    ts = _nice_floor(ts)
    record = 7 * tmax + dead_time_s
    record = math.ceil(record / ts) * ts
    rest = max(100 * ts, 0.5 * tmax)
    rest = math.ceil(rest / ts) * ts
    names = list(inputs) or list((input_ranges or {}).keys())
    if not names:
        raise ParameterError("name the inputs (inputs=...) or give input_ranges so step sizes can be planned")
    steps: dict[str, float] = {}
    sentences = [
        f"Sample every {ts:g} s: about a tenth of the fastest time constant ({tmin:.3g} s)"
        + (f" and of the dead time ({dead_time_s:g} s)" if dead_time_s else "")
        + "; faster costs nothing but file size, slower loses the fast mode (aliasing).",
        f"Record {rest:g} s of rest before each step (the operating point from {int(rest / ts)} samples) and "
        f"{record:g} s after it: 7 x the slowest time constant ({tmax:.3g} s), so the response is within 0.1 % of "
        "steady state and the gains are measured, not extrapolated.",
    ]
    ranges = input_ranges or {}
    op = operating_point or {}
    for k, name in enumerate(names):
        lo, hi = ranges.get(name, (None, None))
        at = op.get(name)
        if lo is not None and hi is not None:
            span = hi - lo
            size = 0.10 * span
            if at is not None:
                room_up, room_dn = hi - at, at - lo
                direction = 1.0 if room_up >= size or room_up >= room_dn else -1.0  # up unless there is no room
                size = min(size, 0.8 * (room_up if direction > 0 else room_dn))
            else:
                direction = 1.0
        else:
            direction, size = 1.0, float("nan")
        if model is not None and noise_std:
            gains = np.abs(model.dc_gain()[:, k]) if k < model.n_inputs else np.zeros(0)
            sig = np.array([noise_std.get(o, 0.0) for o in model.outputs])
            need = [50 * s / g for s, g in zip(sig, gains) if g > 0 and s > 0]
            if need:
                size = max(size, max(need)) if not math.isnan(size) else max(need)
                if lo is not None and hi is not None and at is not None:
                    size = min(size, 0.8 * max(hi - at, at - lo))  # never past the input's limits
        steps[name] = direction * size
    step_txt = ", ".join(f"{n} {v:+.3g}" for n, v in steps.items())
    sentences.append(f"Step one input at a time ({step_txt}): about 10 % of each input's range, inside the limits "
                     "from the operating point; a larger step beats a longer record against noise while the plant "
                     "stays linear. Hold every other input constant.")
    sentences.append(f"With sensor noise about {100 * noise_level:g} % of the steady change, expect a model whose "
                     "step responses fit within a few percent; repeat each step once in the other direction if time "
                     "allows (averaging halves the noise variance and shows any nonlinearity).")
    n_samples = int(round((rest + record) / ts)) + 1
    return TestPlan(ts, rest, record, steps, n_samples, tuple(sentences))
