"""State-space models: simulation, responses, time-domain conversion, modes, files.

A :class:`StateSpaceModel` is the one model type of erakit. It is discrete when
``dt > 0`` (sample time in seconds) and continuous when ``dt == 0.0``::

    x[k+1] = A x[k] + B (u[k - input_delay] - u0)        (discrete)
    y[k]   = C x[k] + D (u[k - input_delay] - u0) + y0,  then y_i delayed by output_delay_i

so the model maps deviations ``u - u0`` to deviations ``y - y0`` in the data's own
units, and carries dead times instead of spending states on them. Dead times
are stored in seconds (``input_delay_s``, ``output_delay_s``); for a discrete
model they are whole samples (:attr:`StateSpaceModel.input_delay`).

Markov parameters follow ``h[0] = D``, ``h[k] = C A^(k-1) B`` with array layout
``(time, outputs, inputs)``.

The model file format ``erakit-model/1`` is written by :meth:`StateSpaceModel.save`
and read (strictly validated) by :func:`load_model`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as la
from numpy.typing import ArrayLike, NDArray

from ._validation import as_matrix, check_names, check_positive, jsonable, write_atomic
from .exceptions import ModelError, ModelFileError, ParameterError

__all__ = ["Mode", "ModalTable", "StateSpaceModel", "load_model", "nonminimum_phase_zeros", "FORMAT"]

FORMAT = "erakit-model/1"
_EIG_AT_ONE_TOL = 1e-9


def _pencil_zeros(A: NDArray, B: NDArray, C: NDArray, D: NDArray) -> NDArray[np.complex128]:
    """The finite generalized eigenvalues of the square Rosenbrock pencil ``[[A, B], [C, D]] - z diag(I, 0)``."""
    n = A.shape[0]
    M = np.block([[A, B], [C, D]])
    N = np.zeros_like(M)
    N[:n, :n] = np.eye(n)
    z = la.eigvals(M, N)
    z = z[np.isfinite(z)]
    return z[np.abs(z) < 1e8]

@dataclass(frozen=True)
class Mode:
    """One mode of a model: a real pole or a complex-conjugate pair.

    Attributes
    ----------
    eigenvalue : complex
        The pole in the model's own domain (``z`` for discrete, ``s`` for continuous);
        for a pair, the member with positive imaginary part.
    eigenvalue_continuous : complex or None
        ``s = ln(z) / dt`` (principal logarithm); ``None`` where it does not exist
        (a real negative or zero discrete pole).
    kind : str
        ``"real"`` (a first-order mode, described by its time constant), ``"complex"``
        (a pair, described by frequency and damping), or ``"aliased"`` (a discrete pole
        on the negative real axis or at 0, which has no continuous equivalent).
    time_constant_s : float or None
        ``-1 / Re(s)`` for a real mode; negative for an unstable one.
    frequency_hz, damping_ratio : float or None
        Natural frequency ``|s| / 2 pi`` and ``-Re(s) / |s|`` for a complex pair.
    stable : bool
        Whether the pole lies inside the stability region.
    indicators : dict
        Accuracy indicators computed by the identification (EMAC, MPC, MSV, CMI), if any.
    """

    eigenvalue: complex
    eigenvalue_continuous: complex | None
    kind: str
    time_constant_s: float | None
    frequency_hz: float | None
    damping_ratio: float | None
    stable: bool
    indicators: Mapping[str, float] = field(default_factory=dict)

    def describe(self) -> str:
        """A short human description, e.g. ``"real, tau = 45.0 s"``."""
        if self.kind == "real":
            return f"real, tau = {self.time_constant_s:.4g} s"
        if self.kind == "complex":
            return f"pair, f = {self.frequency_hz:.4g} Hz, zeta = {self.damping_ratio:.3g}"
        return f"aliased (z = {self.eigenvalue.real:.4g}): no continuous equivalent"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready representation (complex numbers as ``[re, im]``)."""
        s = self.eigenvalue_continuous
        return {
            "eigenvalue": [self.eigenvalue.real, self.eigenvalue.imag],
            "eigenvalue_continuous": None if s is None else [s.real, s.imag],
            "kind": self.kind,
            "time_constant_s": self.time_constant_s,
            "frequency_hz": self.frequency_hz,
            "damping_ratio": self.damping_ratio,
            "stable": self.stable,
            "indicators": {k: float(v) for k, v in self.indicators.items()},
        }


class ModalTable(tuple):
    """A tuple of :class:`Mode`, slowest first, with a text rendering."""

    def __str__(self) -> str:
        # ERA's accuracy indicators belong to its realization: a refined model's modes have none
        has = any(m.indicators for m in self)
        lines = [f"{'#':>3}  {'kind':8} {'time constant [s]':>18} {'freq [Hz]':>10} {'damping':>8}"
                 + ("  indicators" if has else "")]
        for i, m in enumerate(self, 1):
            tau = "" if m.time_constant_s is None else f"{m.time_constant_s:.6g}"
            f = "" if m.frequency_hz is None else f"{m.frequency_hz:.6g}"
            z = "" if m.damping_ratio is None else f"{m.damping_ratio:.4f}"
            ind = " ".join(f"{k}={v:.3f}" for k, v in m.indicators.items())
            lines.append(f"{i:>3}  {m.kind:8} {tau:>18} {f:>10} {z:>8}" + (f"  {ind}" if has else ""))
        return "\n".join(lines)

    def near_nyquist(self, dt: float) -> list[Mode]:
        """Modes the sampling cannot resolve: time constants under 2 dt, oscillations above
        0.2 / dt (a factor 2.5 below the Nyquist frequency), or aliased (negative real) poles."""
        return [m for m in self
                if (m.kind == "real" and m.time_constant_s is not None and 0 < m.time_constant_s < 2 * dt)
                or (m.kind == "complex" and m.frequency_hz > 0.2 / dt) or m.kind == "aliased"]

    @property
    def time_constants_s(self) -> NDArray[np.float64]:
        """Time constants of the real modes, ascending."""
        return np.sort([m.time_constant_s for m in self if m.kind == "real"])


def _array_readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


def nonminimum_phase_zeros(z: ArrayLike, discrete: bool) -> NDArray[np.complex128]:
    """The zeros among ``z`` that make a plant non-minimum phase: in the right half-plane, or for a
    discrete model outside the unit circle in the right half of the z-plane.

    A right-half-plane zero ``s = 1 / tau`` of a sampled plant maps to ``z = e^(dt / tau)`` (below half
    the Nyquist frequency, where a sampled plant's dynamics are, ``Re z > 0``). Zeros in the left half of
    the z-plane outside the unit circle are sampling zeros: sampling a plant whose response starts with
    the second or a higher power of time (three lags in series: a zero near -3.7) puts them there, and
    they do not make its response start the wrong way (a discrete controller still must not cancel them).
    Discrete zeros beyond ``|z| = 10`` come from a negligible direct feedthrough (a noisy ``D`` near zero
    puts a zero near infinity) and are left out too.
    """
    z = np.asarray(z, dtype=complex).ravel()
    if discrete:
        return z[(np.abs(z) >= 1) & (np.abs(z) <= 10) & (z.real > 0)]
    return z[z.real >= 0]


class StateSpaceModel:
    """A discrete (``dt > 0``) or continuous (``dt == 0``) state-space model.

    Parameters
    ----------
    A, B, C, D : array_like
        System matrices, shapes (n, n), (n, q), (p, n), (p, q). ``A`` may be 0x0.
    dt : float
        Sample time in seconds; ``0.0`` for a continuous model.
    inputs, outputs : sequence of str, optional
        Signal names (default ``u1, u2, ...`` and ``y1, y2, ...``).
    u0, y0 : array_like, optional
        Operating point in the data's units (default zeros).
    input_delay_s, output_delay_s : array_like, optional
        Dead times in seconds, one per input / output (default zeros). For a
        discrete model they must be whole multiples of ``dt``.
    hankel_singular_values : array_like, optional
        Singular values from the identification that produced the model.
    mode_indicators : sequence of dict, optional
        Accuracy indicators per mode, in the order of :meth:`modes`.
    provenance : mapping, optional
        Free-form record of how the model was made (stored in the model file).
    uncertainty : mapping, optional
        95 % confidence intervals from the identification (DC gains, time
        constants, frequencies, damping), stored in the model file as ``"uncertainty"``.
    noise_gain : array_like, shape (n, p), optional
        The innovations form's gain ``K`` (``x+ = A x + B u + K e``, ``y = C x + D u + e``): how
        the disturbances the records showed move the states. Dropped by :meth:`replace` when
        ``A``, ``B`` or ``C`` change (its state basis or meaning is then gone) unless given again.
    innovations_covariance : array_like, shape (p, p), optional
        Covariance of the innovations ``e`` (output units squared), beside ``noise_gain``.

    Examples
    --------
    >>> import numpy as np
    >>> from erakit import StateSpaceModel
    >>> m = StateSpaceModel([[0.9]], [[1.0]], [[0.5]], [[0.0]], dt=1.0)
    >>> round(float(m.dc_gain()[0, 0]), 12)
    5.0
    >>> m.modes()[0].describe()
    'real, tau = 9.491 s'
    """

    def __init__(self, A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, *, dt: float,
                 inputs: Sequence[str] | None = None, outputs: Sequence[str] | None = None,
                 u0: ArrayLike | None = None, y0: ArrayLike | None = None,
                 input_delay_s: ArrayLike | None = None, output_delay_s: ArrayLike | None = None,
                 hankel_singular_values: ArrayLike | None = None,
                 mode_indicators: Sequence[Mapping[str, float]] | None = None,
                 provenance: Mapping[str, Any] | None = None,
                 uncertainty: Mapping[str, Any] | None = None,
                 noise_gain: ArrayLike | None = None,
                 innovations_covariance: ArrayLike | None = None) -> None:
        D = as_matrix(D, "D", error=ModelError)
        p, q = D.shape
        A = np.asarray(A, dtype=float)
        n = A.shape[0] if A.size else 0

        def mat(M: ArrayLike, name: str, shape: tuple[int, int]) -> NDArray[np.float64]:
            M = np.asarray(M, dtype=float)
            if M.size == 0 and 0 in shape:
                return M.reshape(shape)  # a 0-state model has empty A, B, C
            return as_matrix(M, name, shape=shape, error=ModelError)

        A, B, C = mat(A, "A", (n, n)), mat(B, "B", (n, q)), mat(C, "C", (p, n))
        try:
            self.dt = check_positive(dt, "dt", allow_zero=True)
        except ParameterError as exc:
            raise ModelError(str(exc)) from None
        self.A, self.B, self.C, self.D = (_array_readonly(M) for M in (A, B, C, D))
        self.inputs = check_names(inputs, q, "u")
        self.outputs = check_names(outputs, p, "y")
        self.u0 = _array_readonly(self._vector(u0, q, "u0"))
        self.y0 = _array_readonly(self._vector(y0, p, "y0"))
        self.input_delay_s = _array_readonly(self._delay(input_delay_s, q, "input_delay_s"))
        self.output_delay_s = _array_readonly(self._delay(output_delay_s, p, "output_delay_s"))
        hsv = [] if hankel_singular_values is None else hankel_singular_values
        self.hankel_singular_values = _array_readonly(np.ravel(np.asarray(hsv, dtype=float)))
        self.mode_indicators = tuple(dict(d) for d in (mode_indicators or ()))
        self.provenance = dict(provenance or {})
        self.uncertainty = dict(uncertainty or {})
        self.noise_gain: NDArray[np.float64] | None = None
        self.innovations_covariance: NDArray[np.float64] | None = None
        if noise_gain is not None:
            self.noise_gain = _array_readonly(mat(noise_gain, "noise_gain", (n, p)))
            if not np.all(np.isfinite(self.noise_gain)):
                raise ModelError("noise_gain must be finite")
            cov = np.eye(p) if innovations_covariance is None else mat(innovations_covariance,
                                                                      "innovations_covariance", (p, p))
            if not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T, rtol=1e-8, atol=0) \
                    or np.any(np.linalg.eigvalsh((cov + cov.T) / 2) < 0):
                raise ModelError("innovations_covariance must be a finite symmetric positive semi-definite "
                                 f"{p} x {p} matrix")
            self.innovations_covariance = _array_readonly((cov + cov.T) / 2)
        elif innovations_covariance is not None:
            raise ModelError("innovations_covariance is given without noise_gain; give both or neither")

    # ------------------------------------------------------------------ basics
    @staticmethod
    def _vector(v: ArrayLike | None, size: int, name: str) -> NDArray[np.float64]:
        if v is None:
            return np.zeros(size)
        arr = np.ravel(np.asarray(v, dtype=float))
        if arr.shape != (size,) or not np.all(np.isfinite(arr)):
            raise ModelError(f"{name} must hold {size} finite value(s); got {arr.tolist()}")
        return arr

    def _delay(self, v: ArrayLike | None, size: int, name: str) -> NDArray[np.float64]:
        arr = self._vector(v, size, name)
        if np.any(arr < 0):
            raise ModelError(f"{name} must be >= 0; got {arr.tolist()}")
        if self.dt > 0:
            samples = arr / self.dt
            if np.any(np.abs(samples - np.round(samples)) > 1e-9 * np.maximum(1, samples)):
                raise ModelError(f"{name} of a discrete model must be whole multiples of dt={self.dt}; "
                                 f"got {arr.tolist()}")
        return arr

    @property
    def is_discrete(self) -> bool:
        """True for a discrete model (``dt > 0``)."""
        return self.dt > 0

    @property
    def n_states(self) -> int:
        """Number of states n."""
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of inputs q."""
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        """Number of outputs p."""
        return self.C.shape[0]

    @property
    def input_delay(self) -> NDArray[np.int64]:
        """Input dead times in samples (discrete models only)."""
        self._require_discrete("input_delay")
        return np.round(self.input_delay_s / self.dt).astype(np.int64)

    @property
    def output_delay(self) -> NDArray[np.int64]:
        """Output dead times in samples (discrete models only)."""
        self._require_discrete("output_delay")
        return np.round(self.output_delay_s / self.dt).astype(np.int64)

    @property
    def has_delays(self) -> bool:
        """Whether any dead time is nonzero."""
        return bool(np.any(self.input_delay_s > 0) or np.any(self.output_delay_s > 0))

    def _require_discrete(self, what: str) -> None:
        if not self.is_discrete:
            raise ModelError(f"{what} needs a discrete model; this one is continuous (dt=0). "
                             "Use c2d(dt) first.")

    def replace(self, **changes: Any) -> StateSpaceModel:
        """A copy with some constructor arguments replaced."""
        kw: dict[str, Any] = dict(
            A=self.A, B=self.B, C=self.C, D=self.D, dt=self.dt, inputs=self.inputs,
            outputs=self.outputs, u0=self.u0, y0=self.y0, input_delay_s=self.input_delay_s,
            output_delay_s=self.output_delay_s, hankel_singular_values=self.hankel_singular_values,
            mode_indicators=self.mode_indicators, provenance=self.provenance, uncertainty=self.uncertainty,
            noise_gain=self.noise_gain, innovations_covariance=self.innovations_covariance)
        if "noise_gain" not in changes and any(k in changes for k in ("A", "B", "C", "dt")):
            # another state basis or another meaning of the states: the old gain no longer applies
            kw.update(noise_gain=None, innovations_covariance=None)
        kw.update(changes)
        return StateSpaceModel(**kw)

    def __repr__(self) -> str:
        kind = f"dt={self.dt:g} s" if self.is_discrete else "continuous"
        return (f"StateSpaceModel(n={self.n_states}, inputs={list(self.inputs)}, "
                f"outputs={list(self.outputs)}, {kind})")

    def _repr_html_(self) -> str:
        """The notebook summary: size, sample time, dead times, modes, DC gain, noise model."""
        from ._html import block, model_parts

        return block(f"StateSpaceModel: {self.n_states} states", model_parts(self))

    # ------------------------------------------------------------- responses
    def poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of A (z-plane for discrete, s-plane for continuous)."""
        return la.eigvals(self.A) if self.n_states else np.zeros(0, complex)

    def zeros(self) -> NDArray[np.complex128]:
        """Invariant (transmission) zeros: finite generalized eigenvalues of the Rosenbrock pencil.

        A square system's (p = q) directly. A non-square one's are the zeros that every square
        compression keeps: the pencil of ``(A, B, R C, R D)`` (more outputs than inputs) or
        ``(A, B R, C, D R)`` (more inputs) has the invariant zeros of the system and others that
        depend on ``R``; of two fixed random compressions, the zeros they share are the system's.
        A channel's own zero is no transmission zero of a non-square system (one output or input more
        generically leaves it none): the channels' zeros are :meth:`channel_zeros`.
        """
        n, p, q = self.n_states, self.n_outputs, self.n_inputs
        if n == 0:
            return np.zeros(0, complex)
        if p == q:
            return _pencil_zeros(self.A, self.B, self.C, self.D)
        rng = np.random.default_rng(0)      # fixed: the same model gives the same zeros
        found = []
        for _ in range(2):
            R = rng.standard_normal((q, p))     # outputs to q combinations, or q inputs from p
            found.append(_pencil_zeros(self.A, self.B, R @ self.C, R @ self.D) if p > q else
                         _pencil_zeros(self.A, self.B @ R, self.C, self.D @ R))
        a, b = found
        tol = 1e-6 * max(1.0, float(np.abs(self.poles()).max(initial=0)))
        return np.array([w for w in a if b.size and np.min(np.abs(b - w)) <= tol * max(1.0, abs(w))], dtype=complex)

    def channel_zeros(self) -> list[list[NDArray[np.complex128]]]:
        """Zeros of each input-output channel (its minimal SISO part), ``[output][input]``."""
        out = []
        for i in range(self.n_outputs):
            row = []
            for j in range(self.n_inputs):
                sub = StateSpaceModel(self.A, self.B[:, j:j + 1], self.C[i:i + 1], self.D[i:i + 1, j:j + 1],
                                      dt=self.dt)
                M = np.block([[sub.A, sub.B], [sub.C, sub.D]])
                N = np.zeros_like(M)
                N[: self.n_states, : self.n_states] = np.eye(self.n_states)
                z = la.eigvals(M, N) if self.n_states else np.zeros(0, complex)
                z = z[np.isfinite(z)]
                # a SISO channel of a MIMO model keeps the other channels' poles as
                # (near-)cancelled zeros: drop those that sit on a pole
                lam = self.poles()
                keep = [w for w in z[np.abs(z) < 1e8]
                        if lam.size == 0 or np.min(np.abs(lam - w)) > 1e-6 * max(1.0, abs(w))]
                row.append(np.array(keep, dtype=complex))
            out.append(row)
        return out

    def is_minimum_phase(self) -> bool:
        """Whether the model has no right-half-plane zero (:func:`nonminimum_phase_zeros` of its
        invariant zeros): whether its response to an input can start the wrong way."""
        return not nonminimum_phase_zeros(self.zeros(), self.is_discrete).size

    def is_stable(self) -> bool:
        """Asymptotic stability of the state matrix."""
        lam = self.poles()
        if not lam.size:
            return True
        return bool(np.max(np.abs(lam)) < 1) if self.is_discrete else bool(np.max(lam.real) < 0)

    def dc_gain(self) -> NDArray[np.float64]:
        """Steady-state gain (p, q): ``D + C (I - A)^-1 B`` or ``D - C A^-1 B``.

        Raises
        ------
        ModelError
            If the model has a pole at z = 1 (s = 0), where the gain is infinite.
        """
        n = self.n_states
        M = np.eye(n) - self.A if self.is_discrete else -self.A
        try:
            if n and np.linalg.cond(M) > 1e14:
                raise np.linalg.LinAlgError
            return self.D + (self.C @ np.linalg.solve(M, self.B) if n else 0.0)
        except np.linalg.LinAlgError:
            raise ModelError("the model has a pole at z = 1 (an integrator): its DC gain is infinite") from None

    def markov_parameters(self, n: int) -> NDArray[np.float64]:
        """The first ``n`` Markov parameters, shape (n, p, q), delays included.

        ``h[0] = D``, ``h[k] = C A^(k-1) B``; a channel with total delay d has its
        sequence shifted right by d samples.
        """
        self._require_discrete("markov_parameters")
        p, q = self.n_outputs, self.n_inputs
        h = np.zeros((n, p, q))
        if n == 0:
            return h
        h[0] = self.D
        # blocks of m: h[k0 + i] = (C A^k0) (A^i B), one product per block instead of one per sample
        m = min(64, n)
        X = np.zeros((m, self.n_states, q))
        if self.n_states:
            X[0] = self.B
            for i in range(1, m):
                X[i] = self.A @ X[i - 1]
        Am = np.linalg.matrix_power(self.A, m)
        M = self.C.copy()
        for k0 in range(1, n, m):
            cnt = min(m, n - k0)
            h[k0: k0 + cnt] = np.einsum("an,inq->iaq", M, X[:cnt])
            M = M @ Am
        return self.delay_sequence(h)

    def delay_sequence(self, h: NDArray[np.float64]) -> NDArray[np.float64]:
        """Shift a per-channel sequence (n, p, q) right by each channel's total dead time."""
        self._require_discrete("delay_sequence")
        if not self.has_delays:
            return h
        return _delay_markov(h, self.input_delay, self.output_delay)

    def impulse_response(self, n: int) -> NDArray[np.float64]:
        """Response to a unit pulse on each input, shape (n, p, q) (= Markov parameters)."""
        return self.markov_parameters(n)

    def step_response(self, n: int) -> NDArray[np.float64]:
        """Response to a unit step on each input at k = 0, shape (n, p, q), deviations.

        For a continuous model the response is sampled exactly at ``t = 0, 1, ..., n-1``
        seconds (use :meth:`c2d` for another grid).
        """
        model = self if self.is_discrete else self.c2d(1.0)
        return np.cumsum(model.markov_parameters(n), axis=0)

    def simulate(self, u: ArrayLike, *, x0: ArrayLike | None = None,
                 deviation: bool = False) -> NDArray[np.float64]:
        """Response to the input sequence ``u`` (N, q), sampled at the model's dt.

        Parameters
        ----------
        u : array_like, shape (N, q)
            Inputs at samples 0..N-1, absolute values (or deviations if ``deviation``).
            The system is assumed at rest at the operating point before sample 0.
        x0 : array_like, shape (n,), optional
            Initial state (default zero, i.e. at the operating point).
        deviation : bool
            If True, ``u`` and the returned outputs are deviations from ``u0``/``y0``.

        Returns
        -------
        ndarray, shape (N, p)
        """
        self._require_discrete("simulate")
        u = as_matrix(u, "u", shape=(None, self.n_inputs))
        du = u if deviation else u - self.u0
        if self.has_delays:
            du = _shift_columns(du, self.input_delay)
        n = self.n_states
        x = np.zeros(n) if x0 is None else self._vector(x0, n, "x0")
        y = _lsim(self.A, self.B, self.C, self.D, du, x)
        if self.has_delays:
            # before the delayed output sees anything it shows the initial state's output
            y = _shift_columns(y, self.output_delay, fill=self.C @ x if n else np.zeros(self.n_outputs))
        return y if deviation else y + self.y0

    def frequency_response(self, frequency_hz: ArrayLike) -> NDArray[np.complex128]:
        """Complex frequency response, shape (len(f), p, q), dead times included."""
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
        w = 2 * np.pi * f
        s = np.exp(1j * w * self.dt) if self.is_discrete else 1j * w
        n = self.n_states
        out = np.empty((f.size, self.n_outputs, self.n_inputs), complex)
        eye = np.eye(n)
        for i, si in enumerate(s):
            out[i] = self.D + (self.C @ np.linalg.solve(si * eye - self.A, self.B) if n else 0)
        delay = self.output_delay_s[None, :, None] + self.input_delay_s[None, None, :]
        return out * np.exp(-1j * w[:, None, None] * delay)

    # ----------------------------------------------------------- conversions
    def d2c(self) -> StateSpaceModel:
        """Continuous equivalent by the inverse zero-order hold (matrix logarithm).

        ``A_c = logm(A)/dt`` and ``B_c`` from the logarithm of ``[[A, B], [0, I]]``,
        exact for a ZOH-held input. Dead times carry over in seconds.

        Raises
        ------
        ModelError
            If A has an eigenvalue on the negative real axis or at 0 (no real
            logarithm: the mode is aliased or a pure delay) or at 1 (an integrator).
        """
        self._require_discrete("d2c")
        n, q = self.n_states, self.n_inputs
        lam = self.poles()
        bad = [z for z in lam if abs(z.imag) <= 1e-12 * max(1, abs(z)) and z.real <= 0]
        if bad:
            raise ModelError(f"d2c: pole(s) {np.round(np.real(bad), 6).tolist()} lie on the negative real "
                             "axis or at 0 and have no continuous equivalent (aliased or delay modes); "
                             "reduce the order or remove them before d2c")
        if np.any(np.abs(lam - 1) < _EIG_AT_ONE_TOL):
            raise ModelError("d2c: the model has a pole at z = 1 (an integrator); the inverse ZOH is "
                             "ill-defined there")
        M = np.zeros((n + q, n + q))
        M[:n, :n], M[:n, n:], M[n:, n:] = self.A, self.B, np.eye(q)
        L = la.logm(M) / self.dt
        L = np.real_if_close(L, tol=1e6)
        if np.iscomplexobj(L):
            raise ModelError("d2c: the matrix logarithm is not real; the model has no real continuous equivalent")
        return self.replace(A=L[:n, :n], B=L[:n, n:], dt=0.0)

    def c2d(self, dt: float) -> StateSpaceModel:
        """Zero-order-hold discretization at sample time ``dt`` (seconds).

        Dead times must be whole multiples of ``dt``.
        """
        if self.is_discrete:
            raise ModelError("c2d needs a continuous model; this one is already discrete")
        dt = check_positive(dt, "dt")
        n, q = self.n_states, self.n_inputs
        M = np.zeros((n + q, n + q))
        M[:n, :n], M[:n, n:] = self.A, self.B
        E = la.expm(M * dt)
        return self.replace(A=E[:n, :n], B=E[:n, n:], dt=dt)

    def with_delays_as_states(self) -> StateSpaceModel:
        """An equivalent delay-free discrete model, dead times realized as shift registers."""
        self._require_discrete("with_delays_as_states")
        if not self.has_delays:
            return self
        total = self.n_states + int(self.input_delay.sum() + self.output_delay.sum())
        if total > MAX_STATES:
            raise ModelError(f"the dead times ({self.input_delay.tolist()} / {self.output_delay.tolist()} samples) "
                             f"would make {total} states, above erakit's {MAX_STATES}; resample the model to a "
                             "longer sample time (fewer delay samples) or design without the delays")
        A, B, C, D = self.A, self.B, self.C, self.D
        for j, d in enumerate(self.input_delay):
            for _ in range(int(d)):
                A, B, C, D = _append_input_delay(A, B, C, D, j)
        for i, d in enumerate(self.output_delay):
            for _ in range(int(d)):
                A, B, C, D = _append_output_delay(A, B, C, D, i)
        return self.replace(A=A, B=B, C=C, D=D, input_delay_s=None, output_delay_s=None,
                            mode_indicators=(), hankel_singular_values=None)

    def modes(self) -> ModalTable:
        """The modal table: real poles as time constants, pairs as frequency and damping.

        Slowest mode first. Indicators stored with the model are attached in that order.
        """
        lam = self.poles()
        order = np.argsort(-np.abs(lam) if self.is_discrete else np.abs(lam))
        lam = lam[order]
        modes = []
        used = np.zeros(lam.size, bool)
        for i, z in enumerate(lam):
            if used[i]:
                continue
            used[i] = True
            if abs(z.imag) > 1e-10 * max(1.0, abs(z)):
                # pair: skip its conjugate
                j = next((k for k in range(i + 1, lam.size) if not used[k]
                          and abs(lam[k] - np.conj(z)) < 1e-8 * max(1.0, abs(z))), None)
                if j is not None:
                    used[j] = True
                z = complex(z.real, abs(z.imag))
            modes.append(_mode(complex(z), self.dt))
        if self.mode_indicators and len(self.mode_indicators) == len(modes):
            modes = [replace(m, indicators=ind) for m, ind in zip(modes, self.mode_indicators)]
        return ModalTable(modes)

    def to_control(self) -> Any:
        """A python-control ``StateSpace`` with the same matrices, dt and names.

        Dead times of a discrete model are realized as extra states (exact);
        a continuous model with dead times is refused (python-control state-space
        models carry no delays).
        """
        import control  # lazy: python-control is an interop dependency only

        model = self
        if self.has_delays:
            if not self.is_discrete:
                raise ModelError("to_control: a continuous model with dead times has no exact "
                                 "state-space form; discretize it first with c2d(dt)")
            model = self.with_delays_as_states()
        return control.ss(model.A, model.B, model.C, model.D, model.dt,
                          inputs=list(model.inputs), outputs=list(model.outputs))

    @classmethod
    def from_control(cls, sys: Any, *, dt: float | None = None, **kwargs: Any) -> StateSpaceModel:
        """Build a model from a python-control ``StateSpace`` or ``TransferFunction``.

        python-control's ``dt=True`` (discrete, unspecified sample time) and
        ``dt=None`` are refused unless ``dt`` is given here, since erakit models
        always carry a float sample time.
        """
        import control

        ss = control.ss(sys)
        sdt = ss.dt if dt is None else dt
        if sdt is True or sdt is None:
            raise ParameterError(f"the python-control system has dt={ss.dt!r}; pass dt= explicitly "
                                 "(seconds, 0.0 for continuous)")
        names = dict(inputs=list(ss.input_labels), outputs=list(ss.output_labels))
        names.update(kwargs)
        return cls(ss.A, ss.B, ss.C, ss.D, dt=float(sdt), **names)

    # ----------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        """The ``erakit-model/1`` JSON object (discrete models only)."""
        self._require_discrete("the model file")
        return {
            "format": FORMAT,
            "dt": self.dt,
            "inputs": list(self.inputs),
            "outputs": list(self.outputs),
            "A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(), "D": self.D.tolist(),
            "u0": self.u0.tolist(), "y0": self.y0.tolist(),
            "input_delay": self.input_delay.tolist(),
            "output_delay": self.output_delay.tolist(),
            "hankel_singular_values": self.hankel_singular_values.tolist(),
            "modes": [m.to_dict() for m in self.modes()],
            "provenance": jsonable(self.provenance),
            "uncertainty": jsonable(self.uncertainty),
            **({} if self.noise_gain is None else {"K": self.noise_gain.tolist(),
                                                    "innovations_covariance": self.innovations_covariance.tolist()}),
        }

    def to_json(self) -> str:
        """The ``erakit-model/1`` file's text."""
        return json.dumps(self.to_dict(), indent=1) + "\n"

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model file atomically (no half-written file on failure)."""
        return write_atomic(path, self.to_json())


# ---------------------------------------------------------------- helpers
def _mode(z: complex, dt: float) -> Mode:
    if dt > 0:
        stable = abs(z) < 1
        if abs(z.imag) <= 1e-12 * max(1, abs(z)) and z.real <= 0:
            return Mode(z, None, "aliased", None, None, None, stable)
        s = complex(np.log(z)) / dt
    else:
        s = z
        stable = z.real < 0
    if abs(s.imag) <= 1e-10 * max(1.0, abs(s)):
        tau = -1.0 / s.real if s.real != 0 else math.inf
        return Mode(z, s, "real", tau, None, None, stable)
    wn = abs(s)
    return Mode(z, s, "complex", None, wn / (2 * np.pi), -s.real / wn, stable)


def coupled_groups(A: NDArray) -> list[NDArray[np.int64]]:
    """The groups of states ``A`` couples (connected components of its nonzero pattern), in order
    of their first state. A block-diagonal (modal) model falls apart into its blocks."""
    n = A.shape[0]
    R = (A != 0) | (A.T != 0) | np.eye(n, dtype=bool)
    if R.all():
        return [np.arange(n)]
    # transitive closure by repeated squaring: log2(n) small boolean products
    while True:
        Rf = R.astype(float)              # path counts: exact in floating point, no overflow
        R2 = (Rf @ Rf) > 0
        if np.array_equal(R2, R):
            break
        R = R2
    first = np.argmax(R, axis=1)                      # each state's group, named by its first state
    return [np.flatnonzero(first == f) for f in np.unique(first)]


def _lsim(A: NDArray, B: NDArray, C: NDArray, D: NDArray, u: NDArray, x0: NDArray) -> NDArray:
    """Discrete simulation from state ``x0``; the output in one product of the state sequence."""
    if A.shape[0] == 0:
        return u @ D.T
    return _states(A, u @ B.T, x0.astype(float)) @ C.T + u @ D.T


def _states(A: NDArray, Bu: NDArray, x0: NDArray) -> NDArray:
    """The states ``X[k]`` of ``x[k+1] = A x[k] + Bu[k]``, ``X[0] = x0``.

    The groups of states ``A`` couples (its connected components) run separately; a group of
    one or two states with well-conditioned eigenvectors (every mode of a modal-form model) is
    diagonalized and each eigen-coordinate runs as a first-order recursion in compiled code
    (``scipy.signal.lfilter``), the rest in a loop over samples.
    """
    from scipy.signal import lfilter
    N, n = Bu.shape
    X = np.empty((N, n))
    rest = []
    for idx in coupled_groups(A):
        if idx.size <= 2:
            lam, V = np.linalg.eig(A[np.ix_(idx, idx)])
            if np.linalg.cond(V) < 1e6:
                if not np.iscomplexobj(lam) or not lam.imag.any():
                    lam, V = lam.real, V.real
                W = np.linalg.solve(V, Bu[:, idx].T)               # (k, N) eigen-coordinates
                w0 = np.linalg.solve(V, x0[idx])
                # z[k] = lam z[k-1] + w[k-1], z[0] = w0 (the filter's initial state)
                Z = np.array([lfilter([0.0, 1.0], [1.0, -lam[i]], W[i], zi=w0[i: i + 1])[0]
                              for i in range(idx.size)])
                X[:, idx] = (V @ Z).real.T
                continue
        rest.extend(idx.tolist())
    if rest:
        r = np.array(rest)
        Ar, Bur, x = A[np.ix_(r, r)].T, Bu[:, r], x0[r]
        Xr = np.empty((N, r.size))
        for k in range(N):
            Xr[k] = x
            x = x @ Ar + Bur[k]
        X[:, r] = Xr
    return X


def _shift_columns(v: NDArray, delay: NDArray, fill: Any = 0.0) -> NDArray:
    """Delay column i of ``v`` by ``delay[i]`` samples, padding the start."""
    out = np.empty_like(v)
    fill = np.broadcast_to(np.asarray(fill, dtype=float), (v.shape[1],))
    for i, d in enumerate(np.asarray(delay, dtype=int)):
        d = min(int(d), v.shape[0])
        out[:d, i] = fill[i]
        out[d:, i] = v[: v.shape[0] - d, i]
    return out


def _delay_markov(h: NDArray, input_delay: NDArray, output_delay: NDArray) -> NDArray:
    out = np.zeros_like(h)
    n = h.shape[0]
    for i, di in enumerate(output_delay):
        for j, dj in enumerate(input_delay):
            d = int(di + dj)
            if d < n:
                out[d:, i, j] = h[: n - d, i, j]
    return out


def _append_input_delay(A, B, C, D, j):
    n, q = B.shape
    p = C.shape[0]
    A2 = np.zeros((n + 1, n + 1))
    A2[:n, :n] = A
    A2[:n, n] = B[:, j]
    B2 = np.zeros((n + 1, q))
    B2[:n] = B
    B2[:n, j] = 0
    B2[n, j] = 1
    C2 = np.zeros((p, n + 1))
    C2[:, :n] = C
    C2[:, n] = D[:, j]
    D2 = D.copy()
    D2[:, j] = 0
    return A2, B2, C2, D2


def _append_output_delay(A, B, C, D, i):
    n, q = B.shape
    p = C.shape[0]
    A2 = np.zeros((n + 1, n + 1))
    A2[:n, :n] = A
    A2[n, :n] = C[i]
    B2 = np.zeros((n + 1, q))
    B2[:n] = B
    B2[n] = D[i]
    C2 = np.zeros((p, n + 1))
    C2[:, :n] = C
    C2[i, :] = 0
    C2[i, n] = 1
    D2 = D.copy()
    D2[i] = 0
    return A2, B2, C2, D2


# -------------------------------------------------------------- model files
_REQUIRED = ("format", "dt", "inputs", "outputs", "A", "B", "C", "D", "u0", "y0",
             "input_delay", "output_delay", "hankel_singular_values", "modes", "provenance")
# optional: "uncertainty" (95 % intervals from the identification)


#: Bounds of a model file: its size, the nesting of its JSON, the digits of one integer, the states,
#: and the dead time in samples (realized as states by control design and export: beyond this
#: a model stands for a record far longer than any it could have come from).
MAX_MODEL_FILE_BYTES = 64 * 2 ** 20
MAX_JSON_DEPTH = 64
MAX_STATES = 2000
MAX_DELAY_SAMPLES = 10_000


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [k for k, _ in pairs]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ModelFileError(f"the key(s) {', '.join(repr(k) for k in dup)} appear more than once in one object; "
                             "a model file names each field once")
    return dict(pairs)


def _int(text: str) -> int:
    if len(text.lstrip("-")) > 30:
        raise ModelFileError(f"an integer of {len(text)} digits; a model file's numbers are at most 30 digits")
    return int(text)


def _constant(name: str) -> float:
    raise ModelFileError(f"{name} is not a JSON number; a model file holds finite numbers only")


def _depth(text: str) -> int:
    """The deepest nesting of brackets outside strings (JSON's own parser recurses on it)."""
    import re

    bare = np.frombuffer(re.sub(r'"(?:\\.|[^"\\])*"', '""', text).encode(), dtype=np.uint8)
    step = np.isin(bare, (ord("["), ord("{"))).astype(np.int64) - np.isin(bare, (ord("]"), ord("}")))
    return int(np.max(np.cumsum(step), initial=0))


def load_model(path: str | os.PathLike[str]) -> StateSpaceModel:
    """Read and validate an ``erakit-model/1`` file.

    Raises
    ------
    ModelFileError
        If the file is missing, not a regular file, larger than ``MAX_MODEL_FILE_BYTES``,
        not UTF-8 JSON, nested deeper than ``MAX_JSON_DEPTH``, has a key twice in one
        object, or any field is missing or malformed; the message names the field.
    """
    import stat

    path = Path(path)
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ModelFileError(f"model file {path} is not a regular file (a folder, a pipe or a device)")
        if st.st_size > MAX_MODEL_FILE_BYTES:
            raise ModelFileError(f"model file {path} is {st.st_size / 2 ** 20:.0f} MiB; model files are at most "
                                 f"{MAX_MODEL_FILE_BYTES // 2 ** 20} MiB (is it a model file?)")
        raw = path.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"cannot read model file {path}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ModelFileError(f"model file {path} is not UTF-8 text (a model file is JSON written by erakit)") from None
    if _depth(text) > MAX_JSON_DEPTH:
        raise ModelFileError(f"model file {path} nests deeper than {MAX_JSON_DEPTH} levels; it is no model file")
    try:
        obj = json.loads(text, object_pairs_hook=_no_duplicates, parse_int=_int, parse_constant=_constant)
    except ModelFileError as exc:
        raise ModelFileError(f"model file {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"model file {path} is not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except (RecursionError, ValueError, OverflowError) as exc:
        raise ModelFileError(f"model file {path} cannot be read as JSON ({type(exc).__name__})") from None
    return model_from_dict(obj, source=str(path))


def model_from_dict(obj: Any, *, source: str = "model") -> StateSpaceModel:
    """Validate an ``erakit-model/1`` object and build the model."""
    if not isinstance(obj, dict):
        raise ModelFileError(f"{source}: expected a JSON object at the top level")
    missing = [k for k in _REQUIRED if k not in obj]
    if missing:
        raise ModelFileError(f"{source}: missing field(s) {', '.join(repr(m) for m in missing)} "
                             f"required by {FORMAT}")
    if obj["format"] != FORMAT:
        raise ModelFileError(f"{source}: field 'format' is {obj['format']!r}; expected {FORMAT!r}")
    dt = obj["dt"]
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0 < dt <= 1e9 or not math.isfinite(dt):
        raise ModelFileError(f"{source}: field 'dt' must be a number of seconds in (0, 1e9]; got {str(dt)[:40]}")
    for key in ("inputs", "outputs"):
        if not isinstance(obj[key], list) or not all(isinstance(s, str) for s in obj[key]):
            raise ModelFileError(f"{source}: field {key!r} must be a list of names")
    q, p = len(obj["inputs"]), len(obj["outputs"])

    def matrix(key: str, rows: int | None, cols: int | None) -> NDArray[np.float64]:
        val = obj[key]
        if not isinstance(val, list) or any(not isinstance(r, list) for r in val):
            raise ModelFileError(f"{source}: field {key!r} must be a list of rows")
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for r in val for v in r):
            raise ModelFileError(f"{source}: field {key!r} must hold numbers only (no strings, booleans or null)")
        try:
            arr = np.array(val, dtype=float)
        except (TypeError, ValueError):
            raise ModelFileError(f"{source}: field {key!r} must be a numeric matrix with rows of equal length") from None
        if arr.size == 0:
            arr = arr.reshape(rows or 0, cols or 0)
        if arr.ndim != 2 or (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
            raise ModelFileError(f"{source}: field {key!r} has shape {arr.shape}; expected "
                                 f"({'n' if rows is None else rows}, {'n' if cols is None else cols})")
        if not np.all(np.isfinite(arr)):
            raise ModelFileError(f"{source}: field {key!r} contains non-finite numbers")
        return arr

    if isinstance(obj["A"], list) and len(obj["A"]) > MAX_STATES:
        raise ModelFileError(f"{source}: field 'A' has {len(obj['A'])} rows; erakit models have at most "
                             f"{MAX_STATES} states")
    A = matrix("A", None, None)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ModelFileError(f"{source}: field 'A' must be square; got shape {A.shape}")
    B, C, D = matrix("B", n, q), matrix("C", p, n), matrix("D", p, q)

    def vector(key: str, size: int, integer: bool = False) -> NDArray[np.float64]:
        val = obj[key]
        if not isinstance(val, list) or len(val) != size or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in val):
            raise ModelFileError(f"{source}: field {key!r} must be a list of {size} number(s)")
        arr = np.array(val, dtype=float)
        if integer and (np.any(arr < 0) or np.any(arr != np.round(arr)) or np.any(arr > MAX_DELAY_SAMPLES)):
            raise ModelFileError(f"{source}: field {key!r} must hold whole numbers of samples from 0 to "
                                 f"{MAX_DELAY_SAMPLES}")
        if not np.all(np.isfinite(arr)):
            raise ModelFileError(f"{source}: field {key!r} must hold finite numbers")
        return arr

    u0, y0 = vector("u0", q), vector("y0", p)
    din, dout = vector("input_delay", q, True), vector("output_delay", p, True)
    hsv = obj["hankel_singular_values"]
    if not isinstance(hsv, list):
        raise ModelFileError(f"{source}: field 'hankel_singular_values' must be a list")
    if not isinstance(obj["modes"], list):
        raise ModelFileError(f"{source}: field 'modes' must be a list")
    if not isinstance(obj["provenance"], dict):
        raise ModelFileError(f"{source}: field 'provenance' must be an object")
    if not isinstance(obj.get("uncertainty", {}), dict):
        raise ModelFileError(f"{source}: field 'uncertainty' must be an object")
    indicators = [m.get("indicators", {}) if isinstance(m, dict) else {} for m in obj["modes"]]
    # the innovations form's gain and covariance are optional (older files have neither)
    K = matrix("K", n, p) if "K" in obj else None
    cov = matrix("innovations_covariance", p, p) if "innovations_covariance" in obj else None
    if (K is None) != (cov is None):
        raise ModelFileError(f"{source}: fields 'K' and 'innovations_covariance' come together; one is missing")
    try:
        return StateSpaceModel(A, B, C, D, dt=float(dt), inputs=obj["inputs"], outputs=obj["outputs"],
                               u0=u0, y0=y0, input_delay_s=din * dt, output_delay_s=dout * dt,
                               hankel_singular_values=hsv, mode_indicators=indicators,
                               provenance=obj["provenance"], uncertainty=obj.get("uncertainty"),
                               noise_gain=K, innovations_covariance=cov)
    except (ModelError, ParameterError, ValueError, TypeError) as exc:
        raise ModelFileError(f"{source}: {exc}") from None
