"""Augmentation keeps the astigmatic diversity; a transpose would flip the focus sign."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import torch

from model_export.augment import (
    ALLOWED_TRANSFORMS,
    FORBIDDEN_TRANSFORMS,
    AugmentConfig,
    augment,
    subpixel_shift,
)
from model_export.synthetic import psf


def elongation(img: npt.NDArray[np.float64]) -> float:
    """(Ixx - Iyy) / (Ixx + Iyy) of the second moments: > 0 means stretched along x."""
    y, x = np.mgrid[: img.shape[0], : img.shape[1]]
    w = img / img.sum()
    cx, cy = (w * x).sum(), (w * y).sum()
    ixx, iyy = (w * (x - cx) ** 2).sum(), (w * (y - cy) ** 2).sum()
    return float((ixx - iyy) / (ixx + iyy))


def as_tensor(img: npt.NDArray[np.float64]) -> torch.Tensor:
    return torch.from_numpy(img.astype(np.float32))[None, None]


def test_focus_sign_sets_the_elongation_axis() -> None:
    plus, minus = psf(700.0), psf(-700.0)
    assert elongation(plus) > 0.1
    assert elongation(minus) < -0.1


def test_transpose_of_plus_focus_looks_like_minus_focus() -> None:
    plus, minus = psf(700.0), psf(-700.0)
    for forbidden in FORBIDDEN_TRANSFORMS:
        t = forbidden(as_tensor(plus))[0, 0].numpy().astype(np.float64)
        assert np.sign(elongation(t)) == np.sign(elongation(minus))
        # closer to the -focus PSF than to the +focus one
        assert np.abs(t - minus).sum() < 0.1 * np.abs(t - plus).sum()


def test_allowed_transforms_keep_the_elongation_axis() -> None:
    plus = psf(700.0)
    for allowed in ALLOWED_TRANSFORMS:
        t = allowed(as_tensor(plus))[0, 0].numpy().astype(np.float64)
        assert elongation(t) > 0.1
        assert abs(elongation(t) - elongation(plus)) < 1e-6


def test_random_augmentation_keeps_elongation_and_is_seeded() -> None:
    plus = as_tensor(psf(700.0) * 1e4).repeat(16, 1, 1, 1)
    cfg = AugmentConfig(shift_px=0.5, extra_read_noise_adu=0.0)
    a = augment(plus, cfg, torch.Generator().manual_seed(1))
    b = augment(plus, cfg, torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    assert a.shape == plus.shape
    # the generator drives it: another seed, another augmentation; each window its own
    assert not torch.equal(a, augment(plus, cfg, torch.Generator().manual_seed(2)))
    assert all(not torch.equal(a[0], a[i]) for i in range(1, len(a)))
    for img in a[:, 0].numpy().astype(np.float64):
        assert elongation(img) > 0.1


def test_subpixel_shift_moves_the_centroid() -> None:
    img = as_tensor(psf(0.0))
    out = subpixel_shift(img, torch.tensor([[0.0, 0.5]]))[0, 0].numpy()
    x = np.arange(img.shape[-1])
    c0 = (img[0, 0].numpy().sum(axis=0) * x).sum() / img.sum().item()
    c1 = (out.sum(axis=0) * x).sum() / out.sum()
    assert abs((c1 - c0) - 0.5) < 0.02


def test_fainter_star_has_the_noise_of_a_fainter_star() -> None:
    # A flat 400 e- signal seen with photon noise and 5 e- read noise, gain 2 e-/ADU,
    # made 1.5 mag fainter, must have the variance of the fainter star's frame.
    from model_export.augment import fainter

    gen = torch.Generator().manual_seed(0)
    gain, rn_e, signal_e, n = 2.0, 5.0, 400.0, 200_000
    frame_e = torch.poisson(torch.full((n, 1, 1, 1), signal_e), generator=gen)
    frame_e = frame_e + rn_e * torch.randn(frame_e.shape, generator=gen)
    frame_adu = frame_e / gain
    s = torch.full((n,), 10.0 ** (-0.4 * 1.5))
    out = fainter(
        frame_adu,
        s,
        read_noise_adu=rn_e / gain,
        gain_e_per_adu=gain,
        noise=torch.randn(frame_adu.shape, generator=gen),
    )
    expected_var_adu = (s[0] * signal_e + rn_e**2) / gain**2
    assert float(out.mean()) == pytest.approx(float(s[0]) * signal_e / gain, rel=0.01)
    assert float(out.var()) == pytest.approx(float(expected_var_adu), rel=0.03)


def test_fainter_augmentation_only_for_noisy_data() -> None:
    x = as_tensor(psf(300.0) * 1e4).repeat(4, 1, 1, 1)
    cfg = AugmentConfig(flips=False, int_shift_px=0, flux_scale=(1.0, 1.0), faint_probability=1.0)
    out = augment(x, cfg, torch.Generator().manual_seed(0))
    assert torch.equal(out, x)  # read_noise_adu = 0: noiseless data stay noiseless
    # with the data's read noise known, every window is made fainter
    noisy = cfg.model_copy(update={"read_noise_adu": 2.5, "gain_e_per_adu": 2.0})
    faint = augment(x, noisy, torch.Generator().manual_seed(0))
    assert torch.all(faint.sum(dim=(1, 2, 3)) < x.sum(dim=(1, 2, 3)))


def test_integer_shift_moves_by_whole_pixels_with_zero_fill() -> None:
    from model_export.augment import integer_shift

    x = torch.arange(25.0).view(1, 1, 5, 5).repeat(2, 1, 1, 1)
    out = integer_shift(x, torch.tensor([[1, -2], [0, 0]]))
    # content moves down by 1 and left by 2: out[y, x] = in[y - 1, x + 2]
    assert torch.equal(out[0, 0, 1:, :3], x[0, 0, :4, 2:])
    assert torch.all(out[0, 0, 0] == 0) and torch.all(out[0, 0, :, 3:] == 0)
    assert torch.equal(out[1], x[1])


def _diagonal_star(n: int = 24) -> npt.NDArray[np.float64]:
    """A star stretched along x = y, as a Z5 (sin 2 theta) diversity with focus makes it,
    a little off centre so that a rotation shows."""
    y, x = np.mgrid[:n, :n].astype(np.float64)
    u, v = (x - 12.6 + y - 11.7) / np.sqrt(2), (x - 12.6 - (y - 11.7)) / np.sqrt(2)
    return np.exp(-0.5 * ((u / 4.0) ** 2 + (v / 1.5) ** 2))


def diagonal(img: npt.NDArray[np.float64]) -> float:
    """Ixy / (Ixx + Iyy): > 0 means stretched along x = y."""
    y, x = np.mgrid[: img.shape[0], : img.shape[1]]
    w = img / img.sum()
    cx, cy = (w * x).sum(), (w * y).sum()
    ixy = (w * (x - cx) * (y - cy)).sum()
    return float(ixy / (w * ((x - cx) ** 2 + (y - cy) ** 2)).sum())


def test_a_z5_diversity_is_kept_by_the_rotation_and_inverted_by_the_xy_flips() -> None:
    star = as_tensor(_diagonal_star() * 1e4).repeat(64, 1, 1, 1)
    plain: dict[str, Any] = dict(int_shift_px=0, flux_scale=(1.0, 1.0), faint_probability=0.0)
    rotated = augment(
        star, AugmentConfig(flip_set="rotate", **plain), torch.Generator().manual_seed(3)
    )
    assert all(diagonal(img) > 0.2 for img in rotated[:, 0].numpy().astype(np.float64))
    turned = sum(not torch.equal(r, star[0]) for r in rotated)
    assert 16 < turned < 48  # about half the windows turned by 180 degrees
    flipped = augment(star, AugmentConfig(flip_set="xy", **plain), torch.Generator().manual_seed(3))
    # one flip (x or y, not both) turns x = y into x = -y: the opposite focus for Z5
    assert sum(diagonal(img) < -0.2 for img in flipped[:, 0].numpy().astype(np.float64)) > 16
