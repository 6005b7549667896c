"""Training augmentation that keeps the phase diversity's meaning.

The focus sign is read from the orientation of the astigmatic elongation:
with the Z6 diversity (cos 2 theta) a positive focus stretches the PSF along
one axis and a negative focus along the other. The x-flip, the y-flip and
the 180 degree rotation leave cos 2 theta unchanged, so they keep the label;
a transpose or a 90 degree rotation maps cos 2 theta to -cos 2 theta, which
looks like the opposite focus, so they are never used. A Z5 diversity
(sin 2 theta) is inverted by the x and y flips themselves; only the 180
degree rotation keeps it (``flip_set = "rotate"``). Besides the allowed
flips: sub-pixel shifts (the window centre is only good to a pixel), flux
scaling, extra Gaussian read noise for the noisy scenarios, and the "fainter
star" transform: scale the star's signal down by up to ``faint_max_mag``
magnitudes and add the photon and read noise that the fainter star would
have had on top of what the frame already carries, so that a model trained
on one magnitude sees the noise of fainter ones, consistently with the
scenario's detector (gain, read noise).

Batched torch operations on ``(n, 1, w, w)`` windows; the random generator
is injected.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import Tensor


class AugmentConfig(BaseModel):
    """Augmentation of training windows.

    Attributes
    ----------
    flips
        Random diversity-preserving flips, as ``flip_set`` says.
    flip_set
        ``"xy"``: random x-flip and y-flip (their product is the 180 degree
        rotation), for a Z6 diversity; ``"rotate"``: the 180 degree rotation
        only, for Z5, whose sign the x and y flips invert.
    shift_px
        Maximum sub-pixel shift along each axis, pixels (bilinear).
    int_shift_px
        Maximum whole-pixel shift of the window along each axis (zero fill,
        exact: no interpolation). Faint stars are centred less well by
        :func:`service.window.find_star`, so the model must tolerate windows
        a few pixels off the star.
    flux_scale
        Range ``(lo, hi)`` of the random flux factor, ``0 < lo <= hi``
        (log-uniform; ``lo == hi`` scales every window by that one factor).
    extra_read_noise_adu
        Maximum standard deviation of added Gaussian noise, ADU (0 for
        noiseless scenarios; for noisy ones a fraction of the read noise, so
        the data stay consistent with the scenario).
    faint_probability
        Fraction of windows made fainter (only where the data are noisy).
    faint_max_mag
        Largest magnitude offset of the fainter-star transform.
    read_noise_adu
        The data's read noise, ADU (0: noiseless data, no fainter-star transform).
    gain_e_per_adu
        The data's gain, e-/ADU (photon variance in ADU^2 is signal_adu / gain).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    flips: bool = True
    flip_set: Literal["xy", "rotate"] = "xy"
    shift_px: float = Field(default=0.0, ge=0, le=2)
    int_shift_px: int = Field(default=2, ge=0, le=8)
    flux_scale: tuple[float, float] = (0.8, 1.25)
    extra_read_noise_adu: float = Field(default=0.0, ge=0)
    faint_probability: float = Field(default=0.5, ge=0, le=1)
    faint_max_mag: float = Field(default=2.0, ge=0, le=5)
    read_noise_adu: float = Field(default=0.0, ge=0)
    gain_e_per_adu: float = Field(default=1.0, gt=0)

    @field_validator("flux_scale")
    @classmethod
    def _flux_scale_positive(cls, value: tuple[float, float]) -> tuple[float, float]:
        # a field's own check: its error names the field; a factor <= 0 makes the
        # log-uniform draw NaN, and hi < lo would turn the scaling off unsaid
        lo, hi = value
        if not 0 < lo <= hi:
            raise ValueError(f"the flux factors must satisfy 0 < lo <= hi, got {lo:g} .. {hi:g}")
        return value


def flip_x(x: Tensor) -> Tensor:
    """Mirror along x (last axis): theta -> pi - theta, cos 2 theta kept."""
    return torch.flip(x, dims=(-1,))


def flip_y(x: Tensor) -> Tensor:
    """Mirror along y: theta -> -theta, cos 2 theta kept."""
    return torch.flip(x, dims=(-2,))


def rotate_180(x: Tensor) -> Tensor:
    """Rotate by 180 degrees: theta -> theta + pi, cos 2 theta kept."""
    return torch.flip(x, dims=(-2, -1))


def transpose(x: Tensor) -> Tensor:
    """FORBIDDEN: swaps x and y, cos 2 theta -> -cos 2 theta (flips the focus sign)."""
    return x.transpose(-2, -1)


ALLOWED_TRANSFORMS = (flip_x, flip_y, rotate_180)
FORBIDDEN_TRANSFORMS = (transpose,)


def integer_shift(x: Tensor, shift_yx_px: Tensor) -> Tensor:
    """Shift each window by whole pixels ``shift_yx_px[i] = (dy, dx)``, zero fill."""
    n, _, h, w = x.shape
    k = int(shift_yx_px.abs().max()) if shift_yx_px.numel() else 0
    if k == 0:
        return x
    padded = F.pad(x, (k, k, k, k))
    out = torch.empty_like(x)
    for i in range(n):
        dy, dx = int(shift_yx_px[i, 0]), int(shift_yx_px[i, 1])
        out[i] = padded[i, :, k - dy : k - dy + h, k - dx : k - dx + w]
    return out


def subpixel_shift(x: Tensor, shift_yx_px: Tensor) -> Tensor:
    """Shift each window by ``shift_yx_px[i] = (dy, dx)`` pixels, bilinear, zero fill."""
    n, _, h, w = x.shape
    theta = torch.zeros(n, 2, 3, dtype=x.dtype, device=x.device)
    theta[:, 0, 0] = 1.0
    theta[:, 1, 1] = 1.0
    # affine_grid works in [-1, 1] coordinates: one pixel is 2 / size; the grid
    # samples the input at (out - shift), which moves the content by +shift.
    theta[:, 0, 2] = -2.0 * shift_yx_px[:, 1] / w
    theta[:, 1, 2] = -2.0 * shift_yx_px[:, 0] / h
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def fainter(
    x: Tensor, scale: Tensor, *, read_noise_adu: float, gain_e_per_adu: float, noise: Tensor
) -> Tensor:
    """The window of a star ``scale`` (<= 1) times as bright, with consistent noise.

    ``x`` already holds photon noise of variance ``signal / gain`` and read
    noise ``read_noise_adu``; after scaling both shrink, so the missing
    variance ``s (1 - s) signal / gain + (1 - s^2) rn^2`` is added (``noise``
    is standard normal, same shape as ``x``).
    """
    s = scale.view(-1, 1, 1, 1)
    var = s * (1.0 - s) * x.clamp(min=0.0) / gain_e_per_adu + (1.0 - s**2) * read_noise_adu**2
    return s * x + var.sqrt() * noise


def augment(x: Tensor, config: AugmentConfig, generator: torch.Generator) -> Tensor:
    """One random augmentation per window of ``x`` ``(n, 1, w, w)``; labels unchanged."""
    n = x.shape[0]

    def uniform(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=generator, dtype=x.dtype)

    out = x
    if config.flips and config.flip_set == "xy":
        fx = (uniform(n) < 0.5).view(n, 1, 1, 1)
        fy = (uniform(n) < 0.5).view(n, 1, 1, 1)
        out = torch.where(fx, flip_x(out), out)
        out = torch.where(fy, flip_y(out), out)
    elif config.flips:
        turn = (uniform(n) < 0.5).view(n, 1, 1, 1)
        out = torch.where(turn, rotate_180(out), out)
    if config.int_shift_px > 0:
        k = config.int_shift_px
        steps = torch.randint(-k, k + 1, (n, 2), generator=generator)
        out = integer_shift(out, steps)
    if config.shift_px > 0:
        shift = (uniform(n, 2) * 2.0 - 1.0) * config.shift_px
        out = subpixel_shift(out, shift)
    if config.faint_probability > 0 and config.read_noise_adu > 0 and config.faint_max_mag > 0:
        dm = uniform(n) * config.faint_max_mag
        dm = torch.where(uniform(n) < config.faint_probability, dm, torch.zeros_like(dm))
        out = fainter(
            out,
            10.0 ** (-0.4 * dm),
            read_noise_adu=config.read_noise_adu,
            gain_e_per_adu=config.gain_e_per_adu,
            noise=torch.randn(out.shape, generator=generator, dtype=x.dtype),
        )
    lo, hi = config.flux_scale
    if hi > lo:
        # log-uniform, so that the scale is symmetric about 1
        log_s = torch.log(torch.tensor(lo)) + uniform(n) * (torch.log(torch.tensor(hi / lo)))
        out = out * torch.exp(log_s).view(n, 1, 1, 1)
    elif lo != 1.0:  # one factor: no draw
        out = out * lo
    if config.extra_read_noise_adu > 0:
        sigma = uniform(n).view(n, 1, 1, 1) * config.extra_read_noise_adu
        out = out + sigma * torch.randn(out.shape, generator=generator, dtype=x.dtype)
    return out
