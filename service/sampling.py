"""Bringing a frame to a model's sampling: another band or another pixel scale.

A model sees the PSF in pixels. What it learnt is a pattern in units of
lambda/D per pixel, with the phase in waves at its band. A frame from another
camera can be put into those units:

- Rebin the frame so that one output pixel spans the model pixel's angle in
  lambda/D of the frame's band. The frame pixels per model pixel are
  ``zoom = (p_model / lambda_model) / (p_frame / lambda_frame)``. A K frame at
  50 mas read by the H model at 46.7 mas gives 1.23. An H frame at Nyquist
  (15.6 mas) read by the same model gives 3, that is 3 x 3 binning.
- The image then shows the phase of OPD ``W * lambda_model / lambda_frame`` in
  the model's band. So the model's focus is multiplied by
  ``focus_scale = lambda_frame / lambda_model`` to give nm at the frame's band.

Two things do not carry over. The astigmatism diversity (an OPD, the same nm
in every band) is seen as ``200 nm / focus_scale``, and the bandwidth differs.
Near best focus, where the estimate grows with focus times diversity, a
cross-band estimate is therefore low by about ``1 / focus_scale`` (measured in
``docs/results.md``). With the same band, only the pixel scale changes, and
the rebinning is exact where the zoom is a whole number.

The rebinning integrates the frame's pixels over each output pixel's span
(overlap weights, flux-conserving), and the frame's centre pixel maps to the
window's centre pixel. Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from service.model_meta import ModelMetadata

# conventions.md, band centres in um, converted to m here (the boundary)
BAND_CENTRE_M: Final[Mapping[str, float]] = MappingProxyType(
    {"H": 1.654e-6, "K": 2.179e-6, "Ks": 2.157e-6}
)

# Zooms outside this range are refused: below 1/4 the model would see a
# quarter of its field, above 8 a window would need > 256 px of frame.
MIN_ZOOM: Final = 0.25
MAX_ZOOM: Final = 8.0


class SamplingError(ValueError):
    """A frame that cannot be brought to the model's sampling (one-line message)."""


@dataclass(frozen=True)
class Resampling:
    """How frames of one camera are brought to a model's sampling.

    Attributes
    ----------
    zoom
        Frame pixels per model pixel, along each axis.
    focus_scale
        Factor from the model's focus (nm, its band) to the frame band's nm:
        ``lambda_frame / lambda_model``.
    window_px
        Side of the model window, pixels.
    source_px
        Side of the frame window cut around the star before rebinning.
    """

    zoom: float
    focus_scale: float
    window_px: int
    source_px: int

    @property
    def is_identity(self) -> bool:
        """True when nothing changes (same band and pixel scale)."""
        return self.zoom == 1.0 and self.focus_scale == 1.0

    @property
    def span_px(self) -> int:
        """Frame pixels the model window covers, along each axis (rounded up)."""
        return _span_px(self.window_px, self.zoom)


def _span_px(window_px: int, zoom: float) -> int:
    # the tolerance keeps a whole-number span (3 x 32 = 96) from rounding up to 97
    return math.ceil(window_px * zoom - 1e-9)


def band_centre_m(band: str) -> float:
    """Centre wavelength of ``band`` (H, K or Ks), m."""
    try:
        return BAND_CENTRE_M[band]
    except KeyError:
        raise SamplingError(f"band must be H, K or Ks, got {band!r}") from None


def resampling_for(
    *,
    model_band: str,
    model_pixscale_arcsec: float,
    frame_band: str,
    frame_pixscale_arcsec: float,
    window_px: int,
) -> Resampling:
    """The :class:`Resampling` from a camera (band, arcsec/px) to a model's.

    Raises
    ------
    SamplingError
        For an unknown band, a non-positive pixel scale, or a zoom outside
        :data:`MIN_ZOOM` .. :data:`MAX_ZOOM`.
    """
    if not (model_pixscale_arcsec > 0.0 and frame_pixscale_arcsec > 0.0):
        raise SamplingError(
            f"pixel scales must be > 0, got model {model_pixscale_arcsec}, "
            f"frame {frame_pixscale_arcsec} arcsec/px"
        )
    if window_px < 1:
        raise SamplingError(f"window must be >= 1 px, got {window_px}")
    lam_model, lam_frame = band_centre_m(model_band), band_centre_m(frame_band)
    if model_band == frame_band and math.isclose(
        model_pixscale_arcsec, frame_pixscale_arcsec, rel_tol=1e-9
    ):
        return Resampling(zoom=1.0, focus_scale=1.0, window_px=window_px, source_px=window_px)
    # both pixel scales in lambda/D of their own band; D cancels
    zoom = (model_pixscale_arcsec / lam_model) / (frame_pixscale_arcsec / lam_frame)
    if not MIN_ZOOM <= zoom <= MAX_ZOOM:
        raise SamplingError(
            f"frame ({frame_band}, {frame_pixscale_arcsec:g} arcsec/px) needs a zoom of "
            f"{zoom:.3g} to the model's sampling ({model_band}, "
            f"{model_pixscale_arcsec:g} arcsec/px); allowed {MIN_ZOOM}..{MAX_ZOOM}"
        )
    # the window's span in frame pixels, a pixel of margin each side for the
    # half-pixel offset of even sizes, and the same parity as the window so
    # that centre pixels line up
    source = _span_px(window_px, zoom) + 2
    if (source - window_px) % 2:
        source += 1
    return Resampling(
        zoom=zoom, focus_scale=lam_frame / lam_model, window_px=window_px, source_px=source
    )


def resampling_to_model(
    meta: ModelMetadata, *, frame_band: str, frame_pixscale_arcsec: float
) -> Resampling:
    """:func:`resampling_for` a model's band, pixel scale and window (from its metadata)."""
    return resampling_for(
        model_band=meta.band,
        model_pixscale_arcsec=meta.pixscale_arcsec,
        frame_band=frame_band,
        frame_pixscale_arcsec=frame_pixscale_arcsec,
        window_px=meta.window_px,
    )


@functools.lru_cache(maxsize=16)
def rebin_matrix(n_out: int, n_in: int, zoom: float) -> npt.NDArray[np.float64]:
    """``(n_out, n_in)`` overlap weights: output pixel j integrates ``zoom`` input pixels.

    Input pixel i spans ``[i - 1/2, i + 1/2]``. Output pixel j spans
    ``zoom`` input pixels, centred so that output pixel ``n_out // 2`` and
    input pixel ``n_in // 2`` share a centre. A weight is the overlapped
    length in input pixels, so each row sums to ``zoom`` where it lies inside
    the input, and the rebinned image keeps the flux it covers.

    Cached (the daemon rebins every frame of a camera with the same
    weights); the returned array is read-only.
    """
    edges = np.arange(n_in + 1, dtype=np.float64) - 0.5
    lo = n_in // 2 + (np.arange(n_out, dtype=np.float64) - n_out // 2 - 0.5) * zoom
    hi = lo + zoom
    overlap = np.minimum(edges[1:], hi[:, None]) - np.maximum(edges[:-1], lo[:, None])
    weights = np.clip(overlap, 0.0, None)
    weights.flags.writeable = False
    return weights


def rebin_windows(
    windows: npt.NDArray[np.float32], resampling: Resampling
) -> npt.NDArray[np.float32]:
    """``(n, s, s)`` frame windows (``s = source_px``) to ``(n, w, w)`` model windows.

    Computed in float64 and rounded once to float32; each frame's result
    does not depend on the others in the stack.
    """
    if windows.ndim != 3:
        raise SamplingError(f"windows must be (n, s, s), got shape {windows.shape}")
    _, sy, sx = windows.shape
    if sy != resampling.source_px or sx != resampling.source_px:
        raise SamplingError(f"windows must be {resampling.source_px} px square, got {sy} x {sx}")
    a = rebin_matrix(resampling.window_px, resampling.source_px, resampling.zoom)
    w64 = windows.astype(np.float64)
    # (w, s) @ (n, s, s) @ (s, w): one small product per frame
    out = np.matmul(np.matmul(a, w64), a.T)
    return out.astype(np.float32)
