"""Frame checks before estimation: what the model cannot take, and bad exposures.

Each check returns a rejection reason (a short token, also the Prometheus
label of ``focusloop_frames_rejected_total``) or None. The header checks run
before any pixel work; the saturation check looks at the raw pixels; the flux
checks look at the background-subtracted model window.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.protocol import FrameHeader

SHAPE: Final = "shape"
BAND: Final = "band"
PIXSCALE: Final = "pixscale"
SATURATED: Final = "saturated"
LOW_FLUX: Final = "low_flux"
ZERO_FLUX: Final = "zero_flux"
BACKGROUND: Final = "background_shape"


class FrameCriteria(BaseModel):
    """What a frame must satisfy, from the configuration and the model metadata.

    Attributes
    ----------
    window_px
        Side of the model window; smaller frames are rejected (``shape``).
    accept_bands
        Bands accepted (``band``).
    pixscale_arcsec
        The model's pixel scale, arcsec/px.
    pixscale_rtol
        Allowed relative deviation of the frame's pixel scale (``pixscale``).
    saturation_adu
        A raw pixel at or above this is saturated (``saturated``), ADU.
    min_flux_adu
        Least window sum above background (``low_flux``), ADU.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    window_px: int = Field(ge=1)
    accept_bands: frozenset[str]
    pixscale_arcsec: float = Field(gt=0)
    pixscale_rtol: float = Field(ge=0)
    saturation_adu: float
    min_flux_adu: float = Field(ge=0)


def check_header(header: FrameHeader, crit: FrameCriteria) -> str | None:
    """Reject a frame the model cannot take: too small, wrong band or pixel scale."""
    ny, nx = header.shape
    if ny < crit.window_px or nx < crit.window_px:
        return SHAPE
    if header.band not in crit.accept_bands:
        return BAND
    rel = abs(header.pixscale_arcsec - crit.pixscale_arcsec) / crit.pixscale_arcsec
    if rel > crit.pixscale_rtol:
        return PIXSCALE
    return None


def check_saturation(pixels: npt.NDArray[Any], crit: FrameCriteria) -> str | None:
    """Reject a frame with any raw pixel at or above the saturation level."""
    return SATURATED if bool(saturated_rows(pixels[np.newaxis], crit)[0]) else None


def saturated_rows(stack: npt.NDArray[Any], crit: FrameCriteria) -> npt.NDArray[np.bool_]:
    """Per frame of an ``(n, ny, nx)`` raw stack: is any pixel at or above saturation?"""
    # max() of the raw dtype is cheap and avoids a float copy of the frames
    peak = stack.reshape(stack.shape[0], -1).max(axis=1)
    return np.asarray(peak >= crit.saturation_adu)


def check_flux(window: npt.NDArray[np.float32], crit: FrameCriteria) -> str | None:
    """Reject a window without the star: no flux at all, or too little."""
    return flux_reason(float(window.sum(dtype=np.float64)), crit)


def window_totals_adu(windows: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
    """Sum of each window of an ``(n, w, w)`` stack, ADU above background (float64)."""
    return windows.reshape(windows.shape[0], -1).sum(axis=1, dtype=np.float64)


def flux_reason(total_adu: float, crit: FrameCriteria) -> str | None:
    """The flux rejection of a window whose sum above background is ``total_adu``."""
    if total_adu <= 0.0:
        return ZERO_FLUX
    if total_adu < crit.min_flux_adu:
        return LOW_FLUX
    return None
