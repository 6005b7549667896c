"""PSF formation: pupil amplitude and OPD to detector pixels, by matrix Fourier transform.

Fraunhofer diffraction, computed only on the detector window with a matrix
Fourier transform (MFT, Soummer et al. 2007): E = M_y F M_x^T, with
F = A exp(2 pi i W / lambda) the pupil field on the n_px x n_px grid and
M[k, x] = exp(-2 pi i x theta_k / lambda) for sub-pixel angles theta_k.

Pixel integration: each detector pixel is split into ``q x q`` sub-pixels
whose intensities are sampled at their centres and summed (midpoint rule);
``q`` is chosen so that a sub-pixel is no larger than ``lambda / (2 D)``
divided by ``subpixel_per_nyquist``. One code path thus serves sampling
factor 1 (q = 1 by default), 1/3 (q = 3) and TRICK's 50 mas in K (q = 3).

Normalisation: with pupil pitch dx and sub-pixel pitch dtheta, a sub-pixel
holds |E|^2 (dx dtheta / lambda)^2 / sum(A) of the light collected by the
aperture (area sum(A) dx^2). Near the core the field of the grey-edged
(area-fraction) pupil equals that of the true sharp-edged aperture, so this
is the true PSF: its peak is area dtheta^2 / lambda^2, as Airy's. Summed over
one alias period lambda / dx (5 arcsec in H) it gives sum(A^2) / sum(A)
(Parseval), 0.985 for the Keck pupil at 160 px: the rest is the light the
aperture's sharp edges and gaps scatter beyond the period, which the grid
cannot hold. Dividing by sum(A^2) instead, as a plain Parseval
normalisation would, hands that light back to the core (1.5 % too much).
:attr:`MFTPropagator.window_fraction` states the diffraction-limited energy
inside the window.

One wavelength per propagator (the camera may average several; see
docs/simulator.md). The optical axis falls on the centre of pixel
``(ny // 2, nx // 2)``, the pixel that :func:`service.window.extract_window`
centres on.

Speed: float32, precomputed matrices, the bounding box of the lit pupil
only, the complex products done as 3 real GEMMs each (Gauss's trick, 25 %
fewer flops than complex GEMM) with all the 10 loop steps of an exposure
in each GEMM, and reused work buffers.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from sim_bench.pupil import Pupil, grid_coordinates_m

# re-exported: tests and callers take it from here
from sim_bench.units import ARCSEC_PER_RAD as ARCSEC_PER_RAD


def nyquist_pixscale_arcsec(wavelength_m: float, diameter_m: float) -> float:
    """lambda / (2 D) in arcsec: the pixel of sampling factor 1."""
    return wavelength_m / (2.0 * diameter_m) * ARCSEC_PER_RAD


def pixscale_for_sampling_arcsec(
    sampling_nyquist: float, wavelength_m: float, diameter_m: float
) -> float:
    """Pixel scale (arcsec) for a sampling factor: 1 -> lambda/(2D), 1/3 -> 3 lambda/(2D)."""
    if not sampling_nyquist > 0:
        raise ValueError(f"sampling_nyquist must be > 0, got {sampling_nyquist}")
    return nyquist_pixscale_arcsec(wavelength_m, diameter_m) / sampling_nyquist


def subpixels_per_pixel(
    pixscale_arcsec: float, wavelength_m: float, diameter_m: float, subpixel_per_nyquist: float
) -> int:
    """Sub-pixels q per pixel axis so that a sub-pixel is <= lambda/(2D) / subpixel_per_nyquist."""
    ratio = pixscale_arcsec / nyquist_pixscale_arcsec(wavelength_m, diameter_m)
    # The 1e-6 keeps an exact multiple (1/3 sampling -> 3) from rounding up.
    return max(1, math.ceil(ratio * subpixel_per_nyquist - 1e-6))


def _mft_matrix(
    coords_m: npt.NDArray[np.float64], angles_rad: npt.NDArray[np.float64], wavelength_m: float
) -> npt.NDArray[np.complex128]:
    """M[k, x] = exp(-2 pi i x theta_k / lambda), shape (n_angles, n_coords)."""
    arg = -2.0 * math.pi / wavelength_m * np.outer(angles_rad, coords_m)
    return np.exp(1j * arg)


def _subpixel_angles_rad(n_pixels: int, q: int, pixscale_arcsec: float) -> npt.NDArray[np.float64]:
    """Sub-pixel centre angles (rad); pixel n // 2 is centred on the optical axis."""
    pix_rad = pixscale_arcsec / ARCSEC_PER_RAD  # arcsec -> rad
    j = np.arange(n_pixels * q, dtype=np.float64)
    return ((j + 0.5) / q - 0.5 - n_pixels // 2) * pix_rad


class MFTPropagator:
    """Precomputed MFT from one pupil to one detector window at one wavelength.

    Parameters
    ----------
    pupil
        The pupil amplitude (field transmission) and grid.
    wavelength_m
        Wavelength, m.
    pixscale_arcsec
        Detector pixel scale, arcsec per pixel.
    frame_shape
        ``(ny, nx)`` pixels of the detector window.
    subpixel_per_nyquist
        Sub-pixel density: sub-pixels are at most ``lambda/(2D) / this``.
        1 (default) costs least; 2 resolves pixel integration at sampling 1.

    Notes
    -----
    Holds reusable work buffers, so one instance must not be shared between
    threads (each worker process or thread builds its own).
    """

    def __init__(
        self,
        *,
        pupil: Pupil,
        wavelength_m: float,
        pixscale_arcsec: float,
        frame_shape: tuple[int, int],
        subpixel_per_nyquist: float = 1.0,
    ) -> None:
        if not wavelength_m > 0:
            raise ValueError(f"wavelength_m must be > 0, got {wavelength_m}")
        if not pixscale_arcsec > 0:
            raise ValueError(f"pixscale_arcsec must be > 0, got {pixscale_arcsec}")
        ny, nx = frame_shape
        if ny < 1 or nx < 1:
            raise ValueError(f"frame_shape must be positive, got {frame_shape}")
        if not subpixel_per_nyquist > 0:
            raise ValueError(f"subpixel_per_nyquist must be > 0, got {subpixel_per_nyquist}")
        self.wavelength_m = float(wavelength_m)
        self.pixscale_arcsec = float(pixscale_arcsec)
        self.frame_shape = (int(ny), int(nx))
        self.q = subpixels_per_pixel(
            pixscale_arcsec, wavelength_m, pupil.diameter_m, subpixel_per_nyquist
        )
        n = pupil.n_px
        self._n = n
        amp = pupil.amplitude.astype(np.float64)
        # Only the bounding box of the lit pupil enters the transforms (the
        # Keck pupil fills 160 rows but only 146 columns at 160 px).
        rows_lit = np.flatnonzero(amp.any(axis=1))
        cols_lit = np.flatnonzero(amp.any(axis=0))
        if rows_lit.size == 0:
            raise ValueError("pupil amplitude is zero everywhere")
        self._ys = slice(int(rows_lit[0]), int(rows_lit[-1]) + 1)
        self._xs = slice(int(cols_lit[0]), int(cols_lit[-1]) + 1)
        self._amp = amp[self._ys, self._xs].astype(np.float32)
        self._ws_b = -1
        self._ws: dict[str, npt.NDArray[Any]] = {}
        coords = grid_coordinates_m(n, pupil.pixel_m)
        my = _mft_matrix(
            coords[self._ys], _subpixel_angles_rad(ny, self.q, pixscale_arcsec), wavelength_m
        )
        mx = _mft_matrix(
            coords[self._xs], _subpixel_angles_rad(nx, self.q, pixscale_arcsec), wavelength_m
        )
        mxt = mx.T
        # Real and imaginary planes for the 3-multiplication (Gauss) complex
        # product: 3 real GEMMs per complex one, 25 % fewer flops than cgemm.
        f32 = np.float32
        self._a = np.ascontiguousarray(my.real, dtype=f32)
        self._a_plus_b = np.ascontiguousarray(my.real + my.imag, dtype=f32)
        self._b_minus_a = np.ascontiguousarray(my.imag - my.real, dtype=f32)
        self._yr = np.ascontiguousarray(mxt.real, dtype=f32)
        self._yi = np.ascontiguousarray(mxt.imag, dtype=f32)
        self._yr_plus_yi = np.ascontiguousarray(mxt.real + mxt.imag, dtype=f32)
        dtheta_rad = pixscale_arcsec / ARCSEC_PER_RAD / self.q  # arcsec -> rad, per sub-pixel
        # Fraction per sub-pixel = |E|^2 (dx dtheta / lambda)^2 / sum(A): the collected
        # light (the area sum(A) dx^2), not Parseval's sum(A^2), which would credit the
        # core with the light the sharp edges scatter beyond the alias period
        self._norm = float((pupil.pixel_m * dtheta_rad / wavelength_m) ** 2 / np.sum(amp))
        self._k = np.float32(2.0 * math.pi / wavelength_m)
        self.window_fraction = float(self.psf(np.zeros((n, n), dtype=np.float32)).sum())

    def _workspace(self, b: int) -> dict[str, npt.NDArray[Any]]:
        """Buffers for a batch of ``b`` steps, reused across calls (no page faults)."""
        if self._ws_b != b:
            nys, nyp = self._a.shape
            nxp, nxs = self._yr.shape
            # Layout (pupil row, step, pupil column): each transform is one GEMM
            # over all the steps at once.
            pupil_shape, mid_shape = (nyp, b, nxp), (nys, b, nxp)
            self._ws = {
                name: np.empty(shape, dtype=np.float32)
                for name, shape in (
                    ("phase", pupil_shape),
                    ("cos", pupil_shape),
                    ("sin", pupil_shape),
                    ("sum", pupil_shape),
                    ("k1", mid_shape),
                    ("tr", mid_shape),
                    ("ti", mid_shape),
                    ("t_sum", mid_shape),
                    ("t_diff", mid_shape),
                    ("e1", (nys, b, nxs)),
                    ("er", (nys, b, nxs)),
                    ("ei", (nys, b, nxs)),
                )
            }
            self._ws_b = b
        return self._ws

    def _subpixel_intensity(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """Normalised sub-pixel intensities ``(ny q, b, nx q)`` float32 (a reused buffer)."""
        opd = np.asarray(opd_m)
        if opd.ndim == 2:
            opd = opd[np.newaxis]
        if opd.ndim != 3 or opd.shape[1:] != (self._n, self._n):
            raise ValueError(f"opd_m must be (n, {self._n}, {self._n}), got {opd.shape}")
        if not np.issubdtype(opd.dtype, np.floating):
            opd = opd.astype(np.float32)
        b = opd.shape[0]
        ws = self._workspace(b)
        nys, nyp = self._a.shape
        nxp, nxs = self._yr.shape
        # Pupil field c + i d = A cos(kW) + i A sin(kW).
        phase, c, d, cd = ws["phase"], ws["cos"], ws["sin"], ws["sum"]
        np.multiply(
            opd[:, self._ys, self._xs].transpose(1, 0, 2), self._k, out=phase, casting="same_kind"
        )
        np.cos(phase, out=c)
        np.multiply(c, self._amp[:, np.newaxis, :], out=c)
        np.sin(phase, out=d)
        np.multiply(d, self._amp[:, np.newaxis, :], out=d)
        np.add(c, d, out=cd)
        # T = (a + i b) F over pupil rows: k1 = a(c + d), Tr = k1 - (a + b) d,
        # Ti = k1 + (b - a) c.
        k1, tr, ti = ws["k1"], ws["tr"], ws["ti"]
        flat = (nyp, b * nxp)
        np.matmul(self._a, cd.reshape(flat), out=k1.reshape(nys, -1))
        np.matmul(self._a_plus_b, d.reshape(flat), out=tr.reshape(nys, -1))
        np.subtract(k1, tr, out=tr)
        np.matmul(self._b_minus_a, c.reshape(flat), out=ti.reshape(nys, -1))
        np.add(ti, k1, out=ti)
        # E = T (yr + i yi) over pupil columns: e1 = Tr (yr + yi),
        # Er = e1 - (Tr + Ti) yi, Ei = e1 + (Ti - Tr) yr.
        t_sum, t_diff = ws["t_sum"], ws["t_diff"]
        np.add(tr, ti, out=t_sum)
        np.subtract(ti, tr, out=t_diff)
        e1, er, ei = ws["e1"], ws["er"], ws["ei"]
        rows = (nys * b, nxp)
        np.matmul(tr.reshape(rows), self._yr_plus_yi, out=e1.reshape(-1, nxs))
        np.matmul(t_sum.reshape(rows), self._yi, out=er.reshape(-1, nxs))
        np.subtract(e1, er, out=er)
        np.matmul(t_diff.reshape(rows), self._yr, out=ei.reshape(-1, nxs))
        np.add(ei, e1, out=ei)
        np.square(er, out=er)
        np.square(ei, out=ei)
        np.add(er, ei, out=er)
        er *= np.float32(self._norm)
        return er

    def _bin(self, sub: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Sum ``(b, ny q, nx q)`` sub-pixels into ``(b, ny, nx)`` pixels (a new array)."""
        q = self.q
        if q == 1:
            return sub.copy()
        ny, nx = self.frame_shape
        return sub.reshape(-1, ny, q, nx, q).sum(axis=(2, 4))

    def psf(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """Pixel-integrated PSFs: ``(ny, nx)`` for one OPD, ``(b, ny, nx)`` for a stack.

        Each is the fraction of the energy falling in each pixel (sums to
        about :attr:`window_fraction` for a diffraction-limited OPD).
        """
        out = self._bin(self._subpixel_intensity(opd_m).transpose(1, 0, 2))
        return out[0] if np.ndim(opd_m) == 2 else out

    def psf_sum(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """Sum over the stack of :meth:`psf`, ``(ny, nx)``: the steps of one exposure."""
        sub = self._subpixel_intensity(opd_m).sum(axis=1)
        return self._bin(sub[np.newaxis])[0]
