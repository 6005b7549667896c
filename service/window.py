"""Background subtraction and the model's window around the star.

This is the one implementation of the steps before the network: training,
evaluation, offline estimation and the daemon all call :func:`preprocess`
(or :func:`preprocess_batch`), so they cannot disagree about it. The flux
normalisation that follows lives inside the exported ONNX graph.

Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.ndimage import uniform_filter

FloatImage = npt.NDArray[np.float32]


def master_background(
    frames: npt.NDArray[Any], *, bad_pixel_mask: npt.NDArray[np.bool_] | None = None
) -> FloatImage:
    """Per-pixel master background from ``(n, ny, nx)`` background frames.

    The median rejects cosmic rays and the odd bad frame for n >= 3; for
    fewer frames the mean is used. Bad pixels (mask True) are set to 0, as
    they are zeroed again in :func:`subtract_background`.
    """
    cube = np.asarray(frames, dtype=np.float32)
    if cube.ndim == 2:
        cube = cube[np.newaxis]
    if cube.ndim != 3 or cube.shape[0] < 1:
        raise ValueError(f"background frames must be (n, ny, nx), got shape {cube.shape}")
    bg = np.median(cube, axis=0) if cube.shape[0] >= 3 else cube.mean(axis=0)
    bg = bg.astype(np.float32)
    if bad_pixel_mask is not None:
        bg[bad_pixel_mask] = 0.0
    return bg


def subtract_background(
    image: npt.NDArray[Any],
    background: npt.NDArray[Any] | None = None,
    *,
    bad_pixel_mask: npt.NDArray[np.bool_] | None = None,
) -> FloatImage:
    """``image - background`` in float32; bad pixels (mask True) become 0.

    Without a background, the median of the image border is removed so that a
    constant bias does not dominate the flux normalisation.
    """
    img = np.asarray(image, dtype=np.float32)
    if background is not None:
        bg = np.asarray(background, dtype=np.float32)
        if bg.shape != img.shape:
            raise ValueError(f"background shape {bg.shape} does not match frame {img.shape}")
        out = img - bg
    else:
        border = np.concatenate([img[0], img[-1], img[1:-1, 0], img[1:-1, -1]])
        out = img - np.float32(np.median(border))
    if bad_pixel_mask is not None:
        out[bad_pixel_mask] = 0.0
    return out


def find_star(image: FloatImage, *, smooth_px: int = 3) -> tuple[int, int]:
    """Pixel ``(y, x)`` of the star: the peak of the box-smoothed image.

    Smoothing over ``smooth_px`` pixels makes the peak robust to single hot
    pixels and to photon noise at faint magnitudes.
    """
    sm = uniform_filter(image, size=smooth_px, mode="constant") if smooth_px > 1 else image
    iy, ix = np.unravel_index(int(np.argmax(sm)), sm.shape)
    # Refine to the rounded centroid of the positive flux around the peak, so
    # that ties in the smoothed image do not bias the centre by a pixel.
    r = max(smooth_px // 2 + 1, 1)
    y0, y1 = max(int(iy) - r, 0), min(int(iy) + r + 1, image.shape[0])
    x0, x1 = max(int(ix) - r, 0), min(int(ix) + r + 1, image.shape[1])
    box = np.clip(image[y0:y1, x0:x1], 0.0, None)
    total = float(box.sum())
    if total <= 0.0:
        return int(iy), int(ix)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    return round(float((yy * box).sum()) / total), round(float((xx * box).sum()) / total)


def extract_window(image: FloatImage, size_px: int, center: tuple[int, int]) -> FloatImage:
    """The ``size_px`` x ``size_px`` window whose centre pixel is ``center``.

    For even sizes the centre pixel is at index ``size_px // 2``. Parts that
    fall outside the frame are zero (background-subtracted zero).
    """
    if size_px < 1:
        raise ValueError(f"window size must be >= 1 px, got {size_px}")
    ny, nx = image.shape
    cy, cx = center
    y0, x0 = cy - size_px // 2, cx - size_px // 2
    out = np.zeros((size_px, size_px), dtype=np.float32)
    sy0, sx0 = max(y0, 0), max(x0, 0)
    sy1, sx1 = min(y0 + size_px, ny), min(x0 + size_px, nx)
    if sy1 > sy0 and sx1 > sx0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return out


def preprocess(
    image: npt.NDArray[Any],
    *,
    window_px: int,
    background: npt.NDArray[Any] | None = None,
    bad_pixel_mask: npt.NDArray[np.bool_] | None = None,
) -> FloatImage:
    """Background-subtract a frame and cut the model's window around the star.

    Parameters
    ----------
    image
        One ``(ny, nx)`` frame, any numeric dtype, ADU.
    window_px
        Side of the square model window, pixels (from the model's metadata).
    background
        Master background, same shape, ADU; see :func:`master_background`.
    bad_pixel_mask
        True where a pixel is bad; those pixels are zeroed.

    Returns
    -------
    ``(window_px, window_px)`` float32, ADU above background.
    """
    sub = subtract_background(image, background, bad_pixel_mask=bad_pixel_mask)
    return extract_window(sub, window_px, find_star(sub))


def preprocess_batch(
    images: npt.NDArray[Any],
    *,
    window_px: int,
    background: npt.NDArray[Any] | None = None,
    bad_pixel_mask: npt.NDArray[np.bool_] | None = None,
) -> FloatImage:
    """:func:`preprocess` over ``(n, ny, nx)``; returns ``(n, 1, w, w)`` float32 for the model."""
    cube = np.asarray(images)
    if cube.ndim == 2:
        cube = cube[np.newaxis]
    out = np.empty((cube.shape[0], 1, window_px, window_px), dtype=np.float32)
    for i in range(cube.shape[0]):
        out[i, 0] = preprocess(
            cube[i], window_px=window_px, background=background, bad_pixel_mask=bad_pixel_mask
        )
    return out
