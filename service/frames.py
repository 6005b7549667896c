"""Frame checks before estimation: what the model cannot take, and bad exposures.

The reasons are short tokens, also the Prometheus label of
``focusloop_frames_rejected_total``. The header check runs before any pixel
work; the saturation check looks at the raw pixels and the flux check at the
background-subtracted model windows, both over a batch's stack at once.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.protocol import FrameHeader
from service.sampling import Resampling

if TYPE_CHECKING:
    # config imports this module (DEFAULT_SATURATION_ADU): its sections are types only here
    from service.config import ChecksConfig, ModelConfig
    from service.model_meta import ModelMetadata

SHAPE: Final = "shape"
BAND: Final = "band"
PIXSCALE: Final = "pixscale"
SATURATED: Final = "saturated"
PIXEL_RANGE: Final = "pixel_range"  # a float pixel beyond any detector's ADU
LOW_FLUX: Final = "low_flux"
ZERO_FLUX: Final = "zero_flux"
BACKGROUND: Final = "background_shape"
NONFINITE: Final = "nonfinite"  # as the protocol's decode reason: values beyond float32
INFERENCE: Final = "inference"  # the session call for the frame's batch failed
NONFINITE_ESTIMATE: Final = "nonfinite_estimate"  # the model returned NaN or inf
INTERNAL: Final = "internal"  # the frame tripped an unforeseen error in the daemon

# Every reason the checks and the daemon give; the protocol's decode reasons
# are service.protocol.DECODE_REASONS.
CHECK_REASONS: Final = (
    SHAPE, BAND, PIXSCALE, BACKGROUND, SATURATED, PIXEL_RANGE, NONFINITE, ZERO_FLUX, LOW_FLUX
)  # fmt: skip

# No integer camera gives an ADU beyond 32 bits. A float pixel past it is not a
# detector's, and near the float32 limit the subtraction and the model's sums
# overflow to inf and NaN.
MAX_PIXEL_ADU: Final = float(2**32)
# checks.saturation_adu's default, ADU (below a 16-bit camera's 65535); the
# offline paths judge master backgrounds by it too
DEFAULT_SATURATION_ADU: Final = 60_000.0
DAEMON_REASONS: Final = (INFERENCE, NONFINITE_ESTIMATE, INTERNAL)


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
    resample
        Frames of another pixel scale or band are rebinned to the model's
        sampling (:mod:`service.sampling`) instead of being held to
        ``pixscale_rtol``.
    max_frame_px
        Largest frame side, pixels (``shape``); None: no limit.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    window_px: int = Field(ge=1)
    accept_bands: frozenset[str]
    pixscale_arcsec: float = Field(gt=0)
    pixscale_rtol: float = Field(ge=0)
    saturation_adu: float
    min_flux_adu: float = Field(ge=0)
    resample: bool = False
    max_frame_px: int | None = Field(default=None, ge=1)

    @classmethod
    def for_model(
        cls, meta: ModelMetadata, model: ModelConfig, checks: ChecksConfig | None = None
    ) -> FrameCriteria:
        """The daemon's criteria for the model ``meta`` under the config's sections.

        Parameters
        ----------
        meta
            The model's metadata (window, band, pixel scale).
        model
            The config's ``model`` section (``accept_bands``, unset: the
            model's band; ``pixscale_rtol``; ``resample``).
        checks
            The config's ``checks`` section; None judges the frame's camera
            only (shape, band, pixel scale): no saturation, flux or size limit.
        """
        return cls(
            window_px=meta.window_px,
            accept_bands=frozenset(model.accept_bands or (meta.band,)),
            pixscale_arcsec=meta.pixscale_arcsec,
            pixscale_rtol=model.pixscale_rtol,
            saturation_adu=checks.saturation_adu if checks is not None else math.inf,
            min_flux_adu=checks.min_flux_adu if checks is not None else 0.0,
            resample=model.resample,
            max_frame_px=checks.max_frame_px if checks is not None else None,
        )


def check_header(
    header: FrameHeader, crit: FrameCriteria, resampling: Resampling | None = None
) -> str | None:
    """Reject a frame the model cannot take: too small or too large, wrong band or pixel scale.

    With ``crit.resample``, ``resampling`` is the frame camera's
    :class:`~service.sampling.Resampling` (None: it cannot be brought to the
    model's sampling, ``pixscale``), and the frame must hold the window's
    span in its own pixels.
    """
    ny, nx = header.shape
    if crit.max_frame_px is not None and max(ny, nx) > crit.max_frame_px:
        return SHAPE
    if crit.resample:
        if header.band not in crit.accept_bands:
            return BAND
        if resampling is None:
            return PIXSCALE
        span = resampling.span_px
        return SHAPE if ny < span or nx < span else None
    if ny < crit.window_px or nx < crit.window_px:
        return SHAPE
    if header.band not in crit.accept_bands:
        return BAND
    rel = abs(header.pixscale_arcsec - crit.pixscale_arcsec) / crit.pixscale_arcsec
    if rel > crit.pixscale_rtol:
        return PIXSCALE
    return None


def saturated_rows(stack: npt.NDArray[Any], crit: FrameCriteria) -> npt.NDArray[np.bool_]:
    """Per frame of an ``(n, ny, nx)`` raw stack: is any pixel at or above saturation?

    For an integer frame the level is at most its dtype's largest value: a
    signed 16-bit camera clips at 32767, below the default 60000 ADU.
    """
    level = crit.saturation_adu
    if stack.dtype.kind in "ui":
        level = min(level, float(np.iinfo(stack.dtype).max))
    # max() of the raw dtype is cheap and avoids a float copy of the frames
    peak = stack.reshape(stack.shape[0], -1).max(axis=1)
    return np.asarray(peak >= level)


def out_of_range_rows(stack: npt.NDArray[Any], *, above: bool = True) -> npt.NDArray[np.bool_]:
    """Per frame of an ``(n, ny, nx)`` raw stack: a pixel beyond +-:data:`MAX_PIXEL_ADU`?

    Only float and 64-bit integer frames can hold one (the wire's integer
    dtypes are 32-bit at most; a FITS file read offline may be 64-bit).
    ``above=False`` looks below only: where the saturation level is
    under the limit, :func:`saturated_rows` has already caught every frame
    with a pixel above it, and one pass over the pixels is saved.
    """
    if stack.dtype.kind not in "iuf" or (stack.dtype.kind != "f" and stack.dtype.itemsize < 8):
        return np.zeros(stack.shape[0], dtype=bool)
    flat = stack.reshape(stack.shape[0], -1)
    low = flat.min(axis=1) < -MAX_PIXEL_ADU
    return np.asarray(low | (flat.max(axis=1) > MAX_PIXEL_ADU) if above else low)


def window_totals_adu(windows: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
    """Sum of each window of an ``(n, w, w)`` stack, ADU above background (float64)."""
    return windows.reshape(windows.shape[0], -1).sum(axis=1, dtype=np.float64)


def flux_reason(total_adu: float, crit: FrameCriteria) -> str | None:
    """The flux rejection of a window whose sum above background is ``total_adu``.

    A sum that is not finite (pixels near the float32 limit overflow in the
    subtraction) is ``nonfinite``: NaN would pass both comparisons below.
    """
    if not math.isfinite(total_adu):
        return NONFINITE
    if total_adu <= 0.0:
        return ZERO_FLUX
    if total_adu < crit.min_flux_adu:
        return LOW_FLUX
    return None
