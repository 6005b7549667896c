"""TRICK's H2RG detector model: electrons in, ADU out.

Pure functions taking an injected ``numpy.random.Generator``. Order of
operations, per pixel: expected electrons (star + background, sky + dark)
-> Poisson draw (when photon noise is on) -> + Gaussian read noise (e-)
-> / gain (e-/ADU) + bias (ADU) -> rounded and clipped to 0..65535 (uint16).

Noiseless frames (no photon noise, no read noise) are returned as float32
ADU without quantisation: at 10 ms and magnitude 15 most pixels hold well
under one electron, so rounding would be the only noise in a frame that is
meant to have none.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np
import numpy.typing as npt

ADU_MAX: Final = 65535


def quantize_adu(adu: npt.NDArray[Any]) -> npt.NDArray[np.uint16]:
    """Round to integer ADU and clip to the 16-bit range (saturation at 65535)."""
    return np.clip(np.rint(adu), 0, ADU_MAX).astype(np.uint16)


def read_out(
    electrons: npt.NDArray[Any],
    *,
    rng: np.random.Generator,
    photon_noise: bool,
    read_noise_e: float,
    background_e_per_px: float,
    bias_adu: float,
    gain_e_per_adu: float,
) -> npt.NDArray[np.uint16] | npt.NDArray[np.float32]:
    """Detector frames from expected star electrons.

    Parameters
    ----------
    electrons
        Expected star photo-electrons per pixel, any shape (e.g. ``(n, ny, nx)``).
    rng
        Source of all randomness.
    photon_noise
        Draw Poisson counts of star + background; otherwise use expectations.
    read_noise_e
        Gaussian read noise, e- RMS per pixel per read.
    background_e_per_px
        Expected sky + dark electrons per pixel per exposure.
    bias_adu
        Electronic offset, ADU.
    gain_e_per_adu
        Conversion gain, e- per ADU.

    Returns
    -------
    uint16 ADU when any noise is on; float32 ADU (unquantised) when noiseless.
    """
    if read_noise_e < 0:
        raise ValueError(f"read_noise_e must be >= 0, got {read_noise_e}")
    if background_e_per_px < 0:
        raise ValueError(f"background_e_per_px must be >= 0, got {background_e_per_px}")
    if not gain_e_per_adu > 0:
        raise ValueError(f"gain_e_per_adu must be > 0, got {gain_e_per_adu}")
    expected = np.asarray(electrons, dtype=np.float64) + background_e_per_px
    if np.any(expected < 0):
        raise ValueError("expected electrons must be >= 0")
    signal = rng.poisson(expected).astype(np.float64) if photon_noise else expected
    if read_noise_e > 0:
        signal = signal + rng.normal(0.0, read_noise_e, size=signal.shape)
    adu = signal / gain_e_per_adu + bias_adu
    if not photon_noise and read_noise_e == 0:
        return adu.astype(np.float32)
    return quantize_adu(adu)
