"""Modal accuracy indicators of an ERA realization (Juang & Pappa 1985; Juang 1994).

For mode ``i`` with eigenvalue ``lam_i`` of the realized ``A = Psi Lam Psi^-1``,
``b_i`` = row i of ``Psi^-1 B`` and ``c_i`` = column i of ``C Psi``:

* **EMAC** (extended modal amplitude coherence): how well each shape coefficient
  at the end of the Hankel window matches its value at the start propagated by
  ``lam_i^(K-1)``; output side from the observability factor ``O Psi`` (block row
  ``K-1``), input side from ``Psi^-1 C_beta`` (block column ``K-1``), ``K`` = the
  10 %-decay sample of the mode capped at the Hankel size (pyyeti's choice).
  ``EMAC = EMACo x EMACi``, each the ``|c|^2`` (``|b|^2``) weighted mean.
* **EMACO**: the output factor alone.
* **MPC** (modal phase collinearity) of ``c_i``, *without* mean-centring:
  ``((l1 - l2) / (l1 + l2))^2`` of the 2x2 real/imaginary scatter matrix. It is 1
  by construction for a real (first-order) mode and for one output, so it says
  nothing there; it is still reported, and CMI then equals EMAC.
* **MSV** (mode singular value, Juang 1994 eq. 5.50): ``sqrt(|c_i| (1 + |lam_i| +
  ... + |lam_i|^(beta-1)) |b_i|)``, normalised by the largest.
* **CMI** (consistent-mode indicator): ``EMAC x MPC``.

All lie in [0, 1]; 1 is a mode the data support perfectly.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["modal_indicators"]


def _coherence(first: NDArray[np.complex128], last: NDArray[np.complex128],
               lam_pow: complex) -> NDArray[np.float64]:
    """Per-coefficient EMAC: magnitude ratio x phase weight (formulas.md section 4)."""
    expected = first * lam_pow
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(last) / np.abs(expected)
        R = np.where(ratio > 1, 1 / ratio, ratio)
        P = np.abs(np.angle(last / expected))
    W = np.where(P <= math.pi / 4, 1 - 4 * P / math.pi, 0.0)
    out = R * W
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def _weighted(values: NDArray[np.float64], weights: NDArray[np.float64]) -> float:
    tot = weights.sum()
    return float((values * weights).sum() / tot) if tot > 0 else 0.0


def _mpc(phi: NDArray[np.complex128]) -> float:
    re, im = phi.real, phi.imag
    sxx, syy, sxy = re @ re, im @ im, re @ im
    tr = sxx + syy
    if tr <= 0:
        return 0.0
    disc = math.sqrt(max((sxx - syy) ** 2 + 4 * sxy * sxy, 0.0))
    l1, l2 = (tr + disc) / 2, (tr - disc) / 2
    return float(((l1 - l2) / (l1 + l2)) ** 2)


def modal_indicators(A: NDArray[np.float64], B: NDArray[np.float64], C: NDArray[np.float64],
                     U: NDArray[np.float64], s: NDArray[np.float64], V: NDArray[np.float64],
                     rows: int, cols: int, p: int, q: int) -> tuple[NDArray[np.complex128], list[dict[str, float]]]:
    """Indicators for every eigenvalue of an ERA realization.

    Parameters
    ----------
    A, B, C : ndarray
        The realization (balanced ERA coordinates).
    U, s, V : ndarray
        The kept singular triplets of ``H(0)`` (``O = U s^1/2``, ``C_beta = s^1/2 V^T``).
    rows, cols, p, q : int
        Hankel block sizes and signal counts.

    Returns
    -------
    eigenvalues : ndarray
    indicators : list of dict
        Keys ``EMAC``, ``EMACO``, ``MPC``, ``MSV``, ``CMI`` per eigenvalue.
    """
    lam, Psi = np.linalg.eig(A)
    Psi_inv = np.linalg.inv(Psi)
    Bm = Psi_inv @ B
    Cm = C @ Psi
    sq = np.sqrt(s)
    out = []
    msv = np.empty(lam.size)
    for i, z in enumerate(lam):
        az = abs(z)
        k10 = math.log(0.1) / math.log(az) if 0 < az < 1 else float(min(rows, cols))
        Ko = int(np.clip(round(k10), 2, rows))
        Ki = int(np.clip(round(k10), 2, cols))
        # output side: rows of O Psi at block rows 0 and Ko-1
        o_last = (U[(Ko - 1) * p: Ko * p] * sq) @ Psi[:, i]
        emaco_j = _coherence(Cm[:, i], o_last, z ** (Ko - 1))
        emaco = _weighted(emaco_j, np.abs(Cm[:, i]) ** 2)
        # input side: columns of Psi^-1 C_beta at block columns 0 and Ki-1
        i_last = Psi_inv[i] @ (sq[:, None] * V[(Ki - 1) * q: Ki * q].T)
        emaci_k = _coherence(Bm[i], i_last, z ** (Ki - 1))
        emaci = _weighted(emaci_k, np.abs(Bm[i]) ** 2)
        mpc = _mpc(Cm[:, i])
        geo = cols if az == 1 else (1 - az ** cols) / (1 - az)
        msv[i] = math.sqrt(np.linalg.norm(Cm[:, i]) * geo * np.linalg.norm(Bm[i]))
        out.append({"EMAC": emaco * emaci, "EMACO": emaco, "MPC": mpc})
    top = msv.max() if msv.size else 1.0
    for d, m in zip(out, msv):
        d["MSV"] = float(m / top) if top > 0 else 0.0
        d["CMI"] = d["EMAC"] * d["MPC"]
    return lam, out
