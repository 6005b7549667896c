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

Normalisation (Parseval): with pupil pitch dx and sub-pixel pitch dtheta, a
sub-pixel holds |E|^2 (dx dtheta / lambda)^2 / sum(A^2) of the energy, so
that the PSF summed over one alias period lambda / dx (5 arcsec in H, far
larger than any window) is exactly 1. :attr:`MFTPropagator.window_fraction`
states the diffraction-limited energy inside the window.

Monochromatic at the band centre (see docs/simulator.md). The optical axis
falls on the centre of pixel ``(ny // 2, nx // 2)``, the pixel that
:func:`service.window.extract_window` centres on.

Speed: complex64, precomputed matrices, phasors computed only on lit pupil
pixels, and the 10 loop steps of an exposure batched into two large GEMMs.
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from sim_bench.pupil import Pupil, grid_coordinates_m

ARCSEC_PER_RAD: Final = 180.0 / math.pi * 3600.0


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
) -> npt.NDArray[np.complex64]:
    """M[k, x] = exp(-2 pi i x theta_k / lambda), complex64, shape (n_angles, n_coords)."""
    arg = -2.0 * math.pi / wavelength_m * np.outer(angles_rad, coords_m)
    return np.exp(1j * arg).astype(np.complex64)


def _subpixel_angles_rad(n_pixels: int, q: int, pixscale_arcsec: float) -> npt.NDArray:
    """Sub-pixel centre angles (rad); pixel n // 2 is centred on the optical axis."""
    pix_rad = pixscale_arcsec / ARCSEC_PER_RAD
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
        self._amp_grid = amp.ravel().astype(np.float32)
        self._ws_b = -1
        self._ws: dict[str, npt.NDArray[Any]] = {}
        coords = grid_coordinates_m(n, pupil.pixel_m)
        self._my = _mft_matrix(
            coords, _subpixel_angles_rad(ny, self.q, pixscale_arcsec), wavelength_m
        )
        mx = _mft_matrix(coords, _subpixel_angles_rad(nx, self.q, pixscale_arcsec), wavelength_m)
        self._mxt = np.ascontiguousarray(mx.T)
        dtheta_rad = pixscale_arcsec / ARCSEC_PER_RAD / self.q
        # Parseval: energy per sub-pixel = |E|^2 (dx dtheta / lambda)^2 / sum(A^2).
        self._norm = float((pupil.pixel_m * dtheta_rad / wavelength_m) ** 2 / np.sum(amp**2))
        self._k = np.float32(2.0 * math.pi / wavelength_m)
        self.window_fraction = float(self.psf(np.zeros((n, n), dtype=np.float32)).sum())

    def _workspace(self, b: int) -> dict[str, npt.NDArray[Any]]:
        """Buffers for a batch of ``b`` steps, reused across calls (no page faults)."""
        if self._ws_b != b:
            n, nys, nxs = self._n, self._my.shape[0], self._mxt.shape[1]
            self._ws = {
                "phase": np.empty((b, n * n), dtype=np.float32),
                "trig": np.empty((b, n * n), dtype=np.float32),
                "field": np.empty((b, n * n), dtype=np.complex64),
                "rows": np.empty((b * n, nxs), dtype=np.complex64),
                "focal": np.empty((b, nys, nxs), dtype=np.complex64),
                "inten": np.empty((b, nys, nxs), dtype=np.float32),
            }
            self._ws_b = b
        return self._ws

    def _field(self, opd_m: npt.NDArray[Any], ws: dict[str, npt.NDArray[Any]]) -> None:
        """Pupil fields A exp(i k W) into ``ws["field"]`` for OPDs ``(b, n, n)`` in m."""
        b = opd_m.shape[0]
        phase, trig = ws["phase"], ws["trig"]
        np.multiply(opd_m.reshape(b, -1), self._k, out=phase, casting="same_kind")
        pairs = ws["field"].view(np.float32).reshape(b, -1, 2)
        # Whole-grid trig (0.6 ns/element) is cheaper than gathering lit pixels.
        np.cos(phase, out=trig)
        np.multiply(trig, self._amp_grid, out=pairs[..., 0])
        np.sin(phase, out=trig)
        np.multiply(trig, self._amp_grid, out=pairs[..., 1])

    def _subpixel_intensity(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """Normalised sub-pixel intensities ``(b, ny q, nx q)`` float32 (a reused buffer)."""
        opd = np.asarray(opd_m)
        if opd.ndim == 2:
            opd = opd[np.newaxis]
        if opd.ndim != 3 or opd.shape[1:] != (self._n, self._n):
            raise ValueError(f"opd_m must be (n, {self._n}, {self._n}), got {opd.shape}")
        if not np.issubdtype(opd.dtype, np.floating):
            opd = opd.astype(np.float32)
        b = opd.shape[0]
        ws = self._workspace(b)
        self._field(opd, ws)
        # Both transforms as large GEMMs: rows of all steps at once, then columns.
        rows = ws["rows"]
        np.matmul(ws["field"].reshape(b * self._n, self._n), self._mxt, out=rows)
        focal = ws["focal"]
        np.matmul(self._my, rows.reshape(b, self._n, -1), out=focal)
        sq = focal.view(np.float32)
        inten = ws["inten"]
        np.multiply(sq[..., 0::2], sq[..., 0::2], out=inten)
        inten += np.square(sq[..., 1::2])
        inten *= np.float32(self._norm)
        return inten

    def _bin(self, sub: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        q = self.q
        if q == 1:
            return sub
        ny, nx = self.frame_shape
        return sub.reshape(-1, ny, q, nx, q).sum(axis=(2, 4))

    def psf(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """Pixel-integrated PSFs: ``(ny, nx)`` for one OPD, ``(b, ny, nx)`` for a stack.

        Each is the fraction of the energy falling in each pixel (sums to
        about :attr:`window_fraction` for a diffraction-limited OPD).
        """
        out = self._bin(self._subpixel_intensity(opd_m)).copy()
        return out[0] if np.ndim(opd_m) == 2 else out

    def psf_sum(self, opd_m: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
        """Sum over the stack of :meth:`psf`, ``(ny, nx)``: the steps of one exposure."""
        sub = self._subpixel_intensity(opd_m).sum(axis=0, keepdims=True)
        return self._bin(sub)[0].copy()
