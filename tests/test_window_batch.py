"""preprocess_batch must equal preprocess frame by frame, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import uniform_filter

from service.window import find_star, preprocess, preprocess_batch, subtract_background


def _star(rng: np.random.Generator, ny: int, nx: int, cy: float, cx: float) -> np.ndarray:
    yy, xx = np.mgrid[0:ny, 0:nx]
    star = 5e3 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 1.5**2))
    return (300.0 + star + rng.normal(0.0, 5.0, (ny, nx))).astype(np.float32)


def _per_frame(cube: np.ndarray, w: int, **kw: object) -> np.ndarray:
    return np.stack([preprocess(f, window_px=w, **kw)[np.newaxis] for f in cube])  # type: ignore[arg-type]


def _check(cube: np.ndarray, w: int, **kw: object) -> None:
    got = preprocess_batch(cube, window_px=w, **kw)  # type: ignore[arg-type]
    want = _per_frame(cube, w, **kw)
    assert got.dtype == np.float32 and got.shape == (len(cube), 1, w, w)
    np.testing.assert_array_equal(got, want)
    assert np.array_equal(np.signbit(got), np.signbit(want))


@pytest.mark.parametrize("w", [15, 16, 32, 33])
@pytest.mark.parametrize("with_bg", [False, True])
@pytest.mark.parametrize("with_mask", [False, True])
def test_random_noisy_stars(w: int, with_bg: bool, with_mask: bool) -> None:
    rng = np.random.default_rng(w * 4 + 2 * with_bg + with_mask)
    ny, nx = 40, 37
    cube = np.stack(
        [_star(rng, ny, nx, rng.uniform(-2, ny + 1), rng.uniform(-2, nx + 1)) for _ in range(24)]
    )
    bg = rng.normal(300.0, 3.0, (ny, nx)).astype(np.float32) if with_bg else None
    mask = rng.random((ny, nx)) < 0.03 if with_mask else None
    _check(cube, w, background=bg, bad_pixel_mask=mask)


def test_stars_near_every_edge_and_corner() -> None:
    rng = np.random.default_rng(7)
    ny, nx = 32, 32
    spots = [(y, x) for y in (0, 1, 2, 15.5, 29, 30, 31) for x in (0, 1, 2, 16, 29, 30, 31)]
    cube = np.stack([_star(rng, ny, nx, y, x) for y, x in spots])
    centres = {find_star(f - np.float32(np.median(f))) for f in cube}
    assert any(c[0] <= 1 for c in centres) and any(c[1] >= 30 for c in centres)
    for w in (7, 8, 31, 32):
        _check(cube, w)
        _check(cube, w, bad_pixel_mask=np.eye(ny, nx, dtype=bool))


def test_ties_take_the_first_maximum_and_round_half_to_even() -> None:
    cube = np.zeros((4, 20, 20), dtype=np.float32)
    cube[0, 5, 5] = cube[0, 14, 14] = 100.0  # two equal peaks: first in C order wins
    cube[1, 8, 8] = cube[1, 8, 9] = 50.0  # centroid exactly x.5
    cube[2, 9, 9:11] = cube[2, 10, 9:11] = 25.0  # centroid .5 in both axes
    cube[3, 3, 16] = cube[3, 16, 3] = 80.0  # anti-diagonal tie
    _check(cube, 9)
    _check(cube, 10)
    sm = uniform_filter(cube[0], size=3, mode="constant")
    assert np.count_nonzero(sm == sm.max()) > 1  # the tie is real


def test_all_zero_and_negative_frames_fall_back_to_the_peak() -> None:
    cube = np.zeros((3, 16, 18), dtype=np.float32)
    cube[1] = -1.0
    cube[2, 4, 4] = -50.0
    _check(cube, 8, background=np.zeros((16, 18), np.float32))
    _check(cube, 5)


def test_integer_frames_and_single_frame_input() -> None:
    rng = np.random.default_rng(3)
    frame = rng.integers(0, 1000, (24, 24)).astype(np.uint16)
    frame[10:13, 12:15] += 2000
    got = preprocess_batch(frame, window_px=11)
    np.testing.assert_array_equal(got[0, 0], preprocess(frame, window_px=11))


def test_bad_inputs_are_refused() -> None:
    cube = np.zeros((2, 8, 8), np.float32)
    with pytest.raises(ValueError, match="background shape"):
        preprocess_batch(cube, window_px=4, background=np.zeros((7, 8)))
    with pytest.raises(ValueError, match="window size"):
        preprocess_batch(cube, window_px=0)
    bad = cube.copy()
    bad[1, 3, 3] = np.nan
    with pytest.raises(ValueError):
        preprocess(bad[1], window_px=4)
    with pytest.raises(ValueError):
        preprocess_batch(bad, window_px=4)


def _find_star_mgrid(image: np.ndarray, smooth_px: int = 3) -> tuple[int, int]:
    """The earlier find_star (np.mgrid coordinates), kept to pin the results."""
    sm = uniform_filter(image, size=smooth_px, mode="constant") if smooth_px > 1 else image
    iy, ix = np.unravel_index(int(np.argmax(sm)), sm.shape)
    r = max(smooth_px // 2 + 1, 1)
    y0, y1 = max(int(iy) - r, 0), min(int(iy) + r + 1, image.shape[0])
    x0, x1 = max(int(ix) - r, 0), min(int(ix) + r + 1, image.shape[1])
    box = np.clip(image[y0:y1, x0:x1], 0.0, None)
    total = float(box.sum())
    if total <= 0.0:
        return int(iy), int(ix)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    return round(float((yy * box).sum()) / total), round(float((xx * box).sum()) / total)


@pytest.mark.parametrize("smooth_px", [1, 2, 3, 4, 5])
def test_find_star_matches_the_mgrid_version(smooth_px: int) -> None:
    rng = np.random.default_rng(smooth_px)
    for _ in range(60):
        ny, nx = rng.integers(4, 40, 2)
        img = _star(rng, int(ny), int(nx), rng.uniform(-1, ny), rng.uniform(-1, nx))
        img -= np.float32(np.median(img))
        assert find_star(img, smooth_px=smooth_px) == _find_star_mgrid(img, smooth_px)


@pytest.mark.parametrize("smooth_px", [1, 2, 4])
def test_batch_with_other_smoothing(smooth_px: int) -> None:
    rng = np.random.default_rng(11 + smooth_px)
    cube = np.stack([_star(rng, 30, 30, rng.uniform(0, 30), rng.uniform(0, 30)) for _ in range(12)])
    sub = cube - np.median(cube, axis=(1, 2), keepdims=True).astype(np.float32)
    got = preprocess_batch(
        sub, window_px=9, background=np.zeros((30, 30), np.float32), smooth_px=smooth_px
    )
    for k, f in enumerate(sub):
        cy, cx = find_star(f, smooth_px=smooth_px)
        want = np.zeros((9, 9), np.float32)
        y0, x0 = cy - 4, cx - 4
        for j in range(9):
            for i in range(9):
                if 0 <= y0 + j < 30 and 0 <= x0 + i < 30:
                    want[j, i] = f[y0 + j, x0 + i]
        np.testing.assert_array_equal(got[k, 0], want)


def test_border_median_is_numpys_median_bit_for_bit() -> None:
    rng = np.random.default_rng(21)
    specials = np.array([0.0, -0.0, 1.0, -1.0, 3.4e38, -3.4e38, 1e-45, np.inf, -np.inf], np.float32)
    for t in range(3000):
        n = int(rng.integers(3, 40))
        img = (
            rng.choice(specials, (n, n + t % 3))
            if t % 2
            else rng.normal(0, 1, (n, n + t % 3)).astype(np.float32) * np.float32(10 ** (t % 9))
        )
        border = np.concatenate([img[0], img[-1], img[1:-1, 0], img[1:-1, -1]])
        with np.errstate(invalid="ignore", over="ignore"):  # +-3.4e38 sums overflow
            want = img - np.float32(np.median(border))
            got = subtract_background(img)
        assert np.array_equal(got, want, equal_nan=True)
        assert np.array_equal(np.signbit(got), np.signbit(want))
    bad = np.ones((5, 5), np.float32)
    bad[0, 2] = np.nan
    assert np.isnan(subtract_background(bad)).all()
