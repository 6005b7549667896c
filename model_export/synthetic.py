"""Small synthetic TRICK-like data sets, independent of ``sim_bench``.

A circular pupil with focus (Noll Z4), the 200 nm RMS Z6 astigmatism
diversity and a little per-batch static aberration, imaged by an FFT at a
chosen fraction of Nyquist, with optional photon and read noise. Written in
the ``fits-frames.md`` layout, so the training, export and evaluation code
paths are exercised exactly as with the simulator's data. Used by the tests
and by smoke runs; not a model of the Keck pupil or of the atmosphere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.fitsfiles import FileHeader
from service.fitswrite import write_frame_file
from service.sampling import BAND_CENTRE_M

# The frames are H-band frames (their BAND header says so), at the band's centre.
H_WAVELENGTH_M: Final = BAND_CENTRE_M["H"]
LAMBDA_OVER_2D_ARCSEC_H = 0.0156  # conventions.md: lambda/2D at 1.654 um for D = 10.949 m


class SyntheticConfig(BaseModel):
    """A synthetic data set.

    Attributes
    ----------
    frame_px
        Side of each frame, pixels.
    bin_factor
        Pixels per lambda/(2D): 1 is Nyquist (S1-like), 3 is 1/3 Nyquist (S4-like).
    wavelength_m
        Wavelength of the monochromatic PSF, m: the H band's centre
        (:data:`H_WAVELENGTH_M`), the only one, since the frames are labelled H.
    astig_nm
        Z6 diversity, nm RMS (positive: the sign convention of the focus labels).
    astig_rms_nm
        RMS of a random per-exposure Z6 added to the diversity, nm; labelled
        in ``ASTIGNM`` (diversity plus it), for training an astigmatism output.
    focus_range_nm
        Labels are drawn uniformly in this interval ``(lo, hi)``, ``lo <= hi``, nm RMS.
    static_rms_nm
        RMS of the random per-batch Z5, Z7, Z8 aberration, nm (batches differ).
    photons
        Photons per exposure; 0 means noiseless.
    read_noise_e
        Gaussian read noise, e- (gain 1).
    sky_adu
        Constant background level, ADU (subtracted by the master background).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    frame_px: int = Field(default=40, ge=8)
    bin_factor: int = Field(default=3, ge=1, le=4)
    wavelength_m: float = Field(default=H_WAVELENGTH_M, gt=0)
    astig_nm: float = Field(default=200.0, gt=0)
    astig_rms_nm: float = Field(default=0.0, ge=0)
    focus_range_nm: tuple[float, float] = (-1100.0, 1100.0)
    static_rms_nm: float = Field(default=20.0, ge=0)
    photons: float = Field(default=0.0, ge=0)
    read_noise_e: float = Field(default=0.0, ge=0)
    sky_adu: float = Field(default=10.0, ge=0)

    @field_validator("wavelength_m")
    @classmethod
    def _h_band(cls, value: float) -> float:
        # every frame's BAND header says H: another wavelength would be mislabelled
        if value != H_WAVELENGTH_M:
            raise ValueError(
                f"the synthetic frames are H-band frames: wavelength_m must be "
                f"{H_WAVELENGTH_M:g} m (the H centre), got {value:g}"
            )
        return value

    @field_validator("focus_range_nm")
    @classmethod
    def _range_ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        lo, hi = value
        if not lo <= hi:
            raise ValueError(
                f"the focus range must be (lo, hi) with lo <= hi, got {lo:g} .. {hi:g}"
            )
        return value


def _pupil_grid(n: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(rho, theta) on an ``n`` x ``n`` grid whose central n/2 disk is the pupil."""
    c = (np.arange(n) - n / 2 + 0.5) / (n / 4)  # pupil radius n/4 samples -> Nyquist
    xx, yy = np.meshgrid(c, c)
    return np.hypot(xx, yy), np.arctan2(yy, xx)


def psf(
    focus_nm: float,
    *,
    astig_nm: float = 200.0,
    extra_nm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    frame_px: int = 40,
    bin_factor: int = 3,
    wavelength_m: float = H_WAVELENGTH_M,
) -> npt.NDArray[np.float64]:
    """Unit-flux PSF ``(frame_px, frame_px)`` for focus (Z4) and Z6 diversity.

    ``extra_nm`` are Z5, Z7, Z8 coefficients, nm RMS. Pixels are
    ``bin_factor`` x lambda/(2D).
    """
    n = frame_px * bin_factor
    rho, th = _pupil_grid(n)
    inside = rho <= 1.0
    z4 = np.sqrt(3.0) * (2 * rho**2 - 1)
    z5 = np.sqrt(6.0) * rho**2 * np.sin(2 * th)
    z6 = np.sqrt(6.0) * rho**2 * np.cos(2 * th)
    z7 = np.sqrt(8.0) * (3 * rho**3 - 2 * rho) * np.sin(th)
    z8 = np.sqrt(8.0) * (3 * rho**3 - 2 * rho) * np.cos(th)
    opd_nm = focus_nm * z4 + astig_nm * z6 + extra_nm[0] * z5 + extra_nm[1] * z7
    opd_nm = opd_nm + extra_nm[2] * z8
    # nm -> m for the phase
    field = inside * np.exp(2j * np.pi * opd_nm * 1e-9 / wavelength_m)
    img = np.abs(np.fft.fftshift(np.fft.fft2(field))) ** 2
    img = img.reshape(frame_px, bin_factor, frame_px, bin_factor).sum(axis=(1, 3))
    return img / img.sum()


def write_dataset(
    out_dir: str | Path,
    config: SyntheticConfig,
    *,
    n_batches: int,
    per_batch: int,
    seed: int,
) -> Path:
    """Write ``n_batches`` object files of ``per_batch`` frames, plus a background file."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    # lambda/2D scales with the wavelength (H_WAVELENGTH_M, as validated)
    pixscale_arcsec = (
        LAMBDA_OVER_2D_ARCSEC_H * config.bin_factor * config.wavelength_m / H_WAVELENGTH_M
    )
    n = config.frame_px
    noisy = config.photons > 0

    def header(kind: str) -> FileHeader:
        return FileHeader(
            imagetyp=kind,
            exptime_s=0.01,
            band="H",
            pixscale_arcsec=pixscale_arcsec,
            rdnoise_e=config.read_noise_e,
            gain_e_per_adu=1.0,
        )

    def detector(img: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        if noisy:
            img = rng.poisson(img).astype(np.float64)
        img = img + config.sky_adu + rng.normal(0.0, config.read_noise_e, img.shape)
        return img.astype(np.float32)

    bg = np.stack([detector(np.zeros((n, n))) for _ in range(8)])
    write_frame_file(out / "background.fits", bg, header("BACKGROUND"), overwrite=True)
    flux = config.photons if noisy else 1e4
    for b in range(n_batches):
        extra = tuple(rng.normal(0.0, config.static_rms_nm, 3))
        focus = rng.uniform(*config.focus_range_nm, per_batch)
        astig = np.full(per_batch, config.astig_nm)
        if config.astig_rms_nm > 0:  # drawn only when asked: other data sets stay as they were
            astig = astig + rng.normal(0.0, config.astig_rms_nm, per_batch)
        frames = np.empty((per_batch, n, n), dtype=np.float32)
        for i, f in enumerate(focus):
            p = psf(
                float(f),
                astig_nm=float(astig[i]),
                extra_nm=(float(extra[0]), float(extra[1]), float(extra[2])),
                frame_px=n,
                bin_factor=config.bin_factor,
                wavelength_m=config.wavelength_m,
            )
            frames[i] = detector(flux * p)
        table = {
            "FOCUSNM": focus,
            "ASTIGNM": astig,
            "BATCH": np.full(per_batch, b, dtype=np.int64),
            "SEED": np.full(per_batch, seed, dtype=np.int64),
        }
        write_frame_file(
            out / f"batch{b:04d}.fits", frames, header("OBJECT"), table, overwrite=True
        )
    return out


def write_ramp(
    out_dir: str | Path,
    config: SyntheticConfig,
    *,
    steps_nm: npt.ArrayLike,
    shots: int,
    seed: int,
) -> Path:
    """A focus ramp: one OBJECT cube of ``shots`` frames per step (FOCUSNM in the header)."""
    out = Path(out_dir)
    steps = np.asarray(steps_nm, dtype=np.float64)
    for i, f in enumerate(steps):
        step_cfg = config.model_copy(update={"focus_range_nm": (float(f), float(f))})
        tmp = out / f".step{i}"
        write_dataset(tmp, step_cfg, n_batches=1, per_batch=shots, seed=seed + i)
        if i == 0:
            (tmp / "background.fits").replace(out / "00_background.fits")
        src = tmp / "batch0000.fits"
        src.replace(out / f"step_{i:03d}.fits")
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    return out
