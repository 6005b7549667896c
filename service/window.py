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

from service.sampling import Resampling, SamplingError, rebin_windows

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
        out = img - _median_f32(border)
    if bad_pixel_mask is not None:
        out[bad_pixel_mask] = 0.0
    return out


def _median_f32(values: FloatImage) -> np.float32:
    """``np.float32(np.median(values))`` of a 1-d float32 array, bit for bit.

    The same partition and the same float32 mean of the middle pair as
    ``np.median`` (numpy 2's float32 mean starts from +0, so a -0 median is +0), NaN
    when any value is NaN; without its general-purpose overhead, which is
    most of the cost on a small frame's border (tested against ``np.median``).
    """
    n = values.size
    if n == 0:
        return np.float32(np.median(values))  # NaN with numpy's warning
    k = n // 2
    part = np.partition(values, [k, n - 1] if n % 2 else [k - 1, k, n - 1])
    if np.isnan(part[-1]):
        return np.float32(np.nan)
    if n % 2:
        return np.float32(np.float32(0.0) + part[k])  # the mean's 0 start: -0 becomes +0
    return np.float32((part[k - 1] + (np.float32(0.0) + part[k])) / np.float32(2.0))


def find_star(image: FloatImage, *, smooth_px: int = 3) -> tuple[int, int]:
    """Pixel ``(y, x)`` of the star: the peak of the box-smoothed image.

    Smoothing over ``smooth_px`` pixels makes the peak robust to single hot
    pixels and to photon noise at faint magnitudes.
    """
    sm = uniform_filter(image, size=smooth_px, mode="constant") if smooth_px > 1 else image
    iy, ix = divmod(int(np.argmax(sm)), sm.shape[1])
    # Refine to the rounded centroid of the positive flux around the peak, so
    # that ties in the smoothed image do not bias the centre by a pixel.
    r = max(smooth_px // 2 + 1, 1)
    y0, y1 = max(iy - r, 0), min(iy + r + 1, image.shape[0])
    x0, x1 = max(ix - r, 0), min(ix + r + 1, image.shape[1])
    box = np.clip(image[y0:y1, x0:x1], 0.0, None)
    total = float(box.sum())
    if total <= 0.0:
        return iy, ix
    # int64 coordinates times float32 flux: float64 products, as np.mgrid gave
    yy = np.arange(y0, y1)[:, np.newaxis]
    xx = np.arange(x0, x1)[np.newaxis, :]
    return round(float((yy * box).sum()) / total), round(float((xx * box).sum()) / total)


def extract_window(image: FloatImage, size_px: int, center_px: tuple[int, int]) -> FloatImage:
    """The ``size_px`` x ``size_px`` window whose centre pixel is ``center_px`` (y, x).

    For even sizes the centre pixel is at index ``size_px // 2``. Parts that
    fall outside the frame are zero (background-subtracted zero).
    """
    if size_px < 1:
        raise ValueError(f"window size must be >= 1 px, got {size_px}")
    ny, nx = image.shape
    cy, cx = center_px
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
    resampling: Resampling | None = None,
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
    resampling
        For a frame of another band or pixel scale than the model's: cut
        ``resampling.source_px`` around the star and rebin it to the model's
        sampling (:mod:`service.sampling`). None or identity: no rebinning.

    Returns
    -------
    ``(window_px, window_px)`` float32, ADU above background.
    """
    sub = subtract_background(image, background, bad_pixel_mask=bad_pixel_mask)
    if resampling is None or resampling.is_identity:
        return extract_window(sub, window_px, find_star(sub))
    _check_resampling(window_px, resampling)
    cut = extract_window(sub, resampling.source_px, find_star(sub))
    return rebin_windows(cut[np.newaxis], resampling)[0]


def _check_resampling(window_px: int, resampling: Resampling) -> None:
    if resampling.window_px != window_px:
        raise SamplingError(
            f"resampling is for a {resampling.window_px} px window, not {window_px} px"
        )


def preprocess_batch(
    images: npt.NDArray[Any],
    *,
    window_px: int,
    background: npt.NDArray[Any] | None = None,
    bad_pixel_mask: npt.NDArray[np.bool_] | None = None,
    smooth_px: int = 3,
    resampling: Resampling | None = None,
) -> FloatImage:
    """:func:`preprocess` over ``(n, ny, nx)``; returns ``(n, 1, w, w)`` float32 for the model.

    The same steps as :func:`preprocess` with array operations over the
    stack, and bit-identical results (tested): the per-frame border median,
    the scipy box filter (run once over the stack with size 1 along the frame
    axis), the first maximum in C order, and the centroid sums over the same
    contiguous boxes in the same dtypes, so every float rounds as it does
    per frame. ``resampling`` as in :func:`preprocess`.
    """
    if window_px < 1:
        raise ValueError(f"window size must be >= 1 px, got {window_px}")
    cube = np.asarray(images, dtype=np.float32)
    if cube.ndim == 2:
        cube = cube[np.newaxis]
    if cube.ndim != 3:
        raise ValueError(f"frames must be (n, ny, nx), got shape {cube.shape}")
    sub = _subtract_batch(cube, background, bad_pixel_mask)
    cy, cx = _find_stars(sub, smooth_px)
    if resampling is None or resampling.is_identity:
        return _extract_windows(sub, window_px, cy, cx)[:, np.newaxis]
    _check_resampling(window_px, resampling)
    cut = _extract_windows(sub, resampling.source_px, cy, cx)
    return rebin_windows(cut, resampling)[:, np.newaxis]


def _subtract_batch(
    cube: FloatImage,
    background: npt.NDArray[Any] | None,
    bad_pixel_mask: npt.NDArray[np.bool_] | None,
) -> FloatImage:
    """:func:`subtract_background` of every frame of a float32 stack."""
    if background is not None:
        bg = np.asarray(background, dtype=np.float32)
        if bg.shape != cube.shape[1:]:
            raise ValueError(f"background shape {bg.shape} does not match frame {cube.shape[1:]}")
        out = cube - bg
    else:
        border = np.concatenate(
            [cube[:, 0], cube[:, -1], cube[:, 1:-1, 0], cube[:, 1:-1, -1]], axis=1
        )
        # float32 median per row, as np.median of each frame's border
        out = cube - np.median(border, axis=1).astype(np.float32)[:, np.newaxis, np.newaxis]
    if bad_pixel_mask is not None:
        out[:, bad_pixel_mask] = 0.0
    return out


def _find_stars(sub: FloatImage, smooth_px: int) -> tuple[npt.NDArray[np.int64], ...]:
    """:func:`find_star` of every frame of a stack: ``(cy, cx)`` int arrays."""
    n, ny, nx = sub.shape
    sm = (
        uniform_filter(sub, size=(1, smooth_px, smooth_px), mode="constant")
        if smooth_px > 1
        else sub
    )
    iy, ix = np.divmod(sm.reshape(n, -1).argmax(axis=1), nx)
    r = max(smooth_px // 2 + 1, 1)
    y0, y1 = np.maximum(iy - r, 0), np.minimum(iy + r + 1, ny)
    x0, x1 = np.maximum(ix - r, 0), np.minimum(ix + r + 1, nx)
    cy, cx = iy.copy(), ix.copy()
    # Boxes clipped by the frame edge are smaller; each box size is one group
    # so that every box is a contiguous (h, w) array summed as per frame.
    h, w = y1 - y0, x1 - x0
    for hh, ww in set(zip(h.tolist(), w.tolist(), strict=True)):
        sel = np.flatnonzero((h == hh) & (w == ww))
        ys = y0[sel, np.newaxis] + np.arange(hh)
        xs = x0[sel, np.newaxis] + np.arange(ww)
        box = np.clip(sub[sel[:, None, None], ys[:, :, None], xs[:, None, :]], 0.0, None)
        total = box.reshape(len(sel), -1).sum(axis=1)
        pos = ~(total <= 0.0)  # NaN goes on, to fail below as round(nan) does per frame
        if not pos.any():
            continue
        sel, box, ys, xs, tot = sel[pos], box[pos], ys[pos], xs[pos], total[pos].astype(np.float64)
        # int64 coordinates times float32 flux: float64 products, as in find_star
        my = (ys[:, :, None] * box).reshape(len(sel), -1).sum(axis=1) / tot
        mx = (xs[:, None, :] * box).reshape(len(sel), -1).sum(axis=1) / tot
        if not (np.isfinite(my).all() and np.isfinite(mx).all()):
            raise ValueError("frame with non-finite pixels: cannot centre the star")
        # np.rint rounds half to even, as Python's round()
        cy[sel], cx[sel] = np.rint(my).astype(np.int64), np.rint(mx).astype(np.int64)
    return cy, cx


def _extract_windows(
    sub: FloatImage, size_px: int, cy: npt.NDArray[np.int64], cx: npt.NDArray[np.int64]
) -> FloatImage:
    """:func:`extract_window` of every frame: ``(n, size_px, size_px)``, zero outside."""
    n, ny, nx = sub.shape
    out = np.zeros((n, size_px, size_px), dtype=np.float32)
    # Frames whose star sits on the same pixel share one slice copy; a steady
    # star gives a handful of groups per batch, far cheaper than a gather.
    centres = cy * nx + cx
    for c in np.unique(centres).tolist():
        sel = np.flatnonzero(centres == c)
        y0, x0 = c // nx - size_px // 2, c % nx - size_px // 2
        sy0, sx0 = max(y0, 0), max(x0, 0)
        sy1, sx1 = min(y0 + size_px, ny), min(x0 + size_px, nx)
        if sy1 > sy0 and sx1 > sx0:
            out[sel, sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = sub[sel, sy0:sy1, sx0:sx1]
    return out
