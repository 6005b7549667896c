"""Zernike modes (Noll indexing and normalisation) and weighted mode fitting.

Noll: Z_j is RMS 1 over the unit disk; even j carry cos(m theta), odd j
sin(m theta); Z4 = sqrt(3)(2 rho^2 - 1), Z5 = sqrt(6) rho^2 sin 2theta,
Z6 = sqrt(6) rho^2 cos 2theta. On the simulation grid (see
:mod:`sim_bench.pupil`) rho = r / (diameter_m / 2) with the circumscribed
diameter, and the modes are 0 outside rho > 1.

On the segmented, obscured Keck pupil the modes are no longer orthogonal, so
:class:`ModeProjector` fits them by weighted least squares (weights = pupil
transmission) instead of by inner products; a sum of modes is then separated
exactly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from sim_bench.pupil import KECK_DIAMETER_M, grid_coordinates_m


def noll_orders(j: int) -> tuple[int, int]:
    """Radial order n and signed azimuthal frequency m of Noll index ``j`` (>= 1).

    m > 0 is the cos(m theta) term (even j), m < 0 the sin term (odd j).
    """
    if j < 1:
        raise ValueError(f"Noll index j must be >= 1, got {j}")
    n = int((math.isqrt(8 * j - 7) - 1) // 2)  # j lies in row n: n(n+1)/2 < j <= (n+1)(n+2)/2
    first = n * (n + 1) // 2 + 1
    k = j - first  # position within the row, 0..n
    # |m| takes the values of parity n in increasing order, each twice except m = 0.
    ms = sorted({abs(m) for m in range(-n, n + 1, 2)})
    seq = [m for m in ms for _ in ((0,) if m == 0 else (0, 1))]
    m_abs = seq[k]
    if m_abs == 0:
        return n, 0
    return n, (m_abs if j % 2 == 0 else -m_abs)


def _radial(n: int, m_abs: int, rho: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    out = np.zeros_like(rho)
    for s in range((n - m_abs) // 2 + 1):
        c = (-1) ** s * math.factorial(n - s)
        c /= math.factorial(s) * math.factorial((n + m_abs) // 2 - s)
        c /= math.factorial((n - m_abs) // 2 - s)
        out += c * rho ** (n - 2 * s)
    return out


def zernike(j: int, rho: npt.NDArray[Any], theta: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
    """Noll Zernike ``j`` at polar coordinates (rho unitless, theta rad); no support cut."""
    n, m = noll_orders(j)
    r = np.asarray(rho, dtype=np.float64)
    t = np.asarray(theta, dtype=np.float64)
    rad = _radial(n, abs(m), r)
    if m == 0:
        return math.sqrt(n + 1) * rad
    ang = np.cos(m * t) if m > 0 else np.sin(-m * t)
    return math.sqrt(2 * (n + 1)) * rad * ang


def polar_grid(
    *, n_px: int, diameter_m: float = KECK_DIAMETER_M
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(rho, theta) on the pupil grid, rho = r / (diameter_m / 2), theta from +x to +y."""
    c = grid_coordinates_m(n_px, diameter_m / n_px)
    yy, xx = np.meshgrid(c, c, indexing="ij")
    return np.hypot(xx, yy) / (diameter_m / 2.0), np.arctan2(yy, xx)


def zernike_basis(
    js: Sequence[int], *, n_px: int, diameter_m: float = KECK_DIAMETER_M
) -> npt.NDArray[np.float64]:
    """Modes ``js`` on the pupil grid, shape ``(k, n_px, n_px)``, 0 where rho > 1."""
    rho, theta = polar_grid(n_px=n_px, diameter_m=diameter_m)
    inside = rho <= 1.0
    out = np.empty((len(js), n_px, n_px), dtype=np.float64)
    for i, j in enumerate(js):
        out[i] = np.where(inside, zernike(j, rho, theta), 0.0)
    return out


class ModeProjector:
    """Weighted least-squares fit of a fixed set of modes to OPD maps.

    Parameters
    ----------
    basis
        ``(k, n_px, n_px)`` modes (e.g. :func:`zernike_basis`), per unit coefficient.
    weights
        ``(n_px, n_px)`` non-negative weights, normally the pupil amplitude.

    Notes
    -----
    Coefficients minimise sum w (opd - sum_i c_i B_i)^2, so modes that are not
    orthogonal on the pupil are still separated exactly; only pixels with
    w > 0 matter. OPD and coefficients share units (m in, m out).
    """

    def __init__(self, *, basis: npt.NDArray[Any], weights: npt.NDArray[Any]) -> None:
        b = np.asarray(basis, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64)
        if b.ndim != 3 or w.shape != b.shape[1:]:
            raise ValueError(f"basis (k, n, n) and weights (n, n) disagree: {b.shape}, {w.shape}")
        if np.any(w < 0):
            raise ValueError("weights must be >= 0")
        self._shape = w.shape
        self._index = np.flatnonzero(w.ravel() > 0)
        bw = b.reshape(b.shape[0], -1)[:, self._index]  # (k, n_valid)
        wv = w.ravel()[self._index]
        gram = (bw * wv) @ bw.T
        if np.linalg.cond(gram) > 1e12:
            raise ValueError("basis modes are degenerate on the weighted pupil")
        # c = G^-1 B W opd, precomputed as one (k, n^2) matrix, 0 where w = 0
        # (cheaper than gathering the valid pixels of every map).
        self._fit64 = np.zeros((b.shape[0], w.size))
        self._fit64[:, self._index] = np.linalg.solve(gram, bw * wv)
        self._fit32 = self._fit64.astype(np.float32)
        self._basis64 = b.reshape(b.shape[0], -1)
        self._basis32 = self._basis64.astype(np.float32)

    @property
    def n_modes(self) -> int:
        """Number of modes k."""
        return int(self._fit64.shape[0])

    def _flat(self, opd_m: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], bool]:
        a = np.asarray(opd_m)
        if a.shape[-2:] != self._shape or a.ndim not in (2, 3):
            raise ValueError(f"opd must be (n_px, n_px) or (n, n_px, n_px), got {a.shape}")
        if a.dtype != np.float32:
            a = a.astype(np.float64, copy=False)
        return a.reshape(-1, self._shape[0] * self._shape[1]), a.ndim == 2

    def coefficients(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """Fitted coefficients, ``(k,)`` for one map or ``(n, k)`` for a stack."""
        flat, single = self._flat(opd_m)
        fit = self._fit32 if flat.dtype == np.float32 else self._fit64
        c = np.empty((flat.shape[0], fit.shape[0]), dtype=flat.dtype)
        # One matrix-vector product per map: OpenBLAS runs these 2x faster
        # than one (n, n^2) x (n^2, k) GEMM of tiny k.
        for i in range(flat.shape[0]):
            np.matmul(fit, flat[i], out=c[i])
        return c[0] if single else c

    def remove(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """``opd_m`` minus its fitted modes (same shape and float dtype)."""
        flat, single = self._flat(opd_m)
        c = self.coefficients(opd_m)
        basis = self._basis32 if flat.dtype == np.float32 else self._basis64
        out = np.atleast_2d(c) @ basis
        np.subtract(flat, out, out=out)
        return out.reshape(self._shape) if single else out.reshape(-1, *self._shape)
