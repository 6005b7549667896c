"""Configurations of the simulated TRICK camera and of the paper's scenarios S1-S8.

:class:`CameraConfig` describes the focal-plane sensor (band, star, noise,
sampling, window, detector) and :class:`ScenarioConfig` a full simulated data
set (camera, batches, atmosphere, AO loop). :func:`scenario` gives the
paper's Table 2: S1-S4 at H = 13 (13,500 exposures), S5-S8 at H = 15
(8,800), alternating noiseless / photon + 5 e- read noise and sampling 1 /
1/3 of Nyquist.
"""

from __future__ import annotations

import math
from typing import Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from service.sodium import SODIUM_MAX_M, SODIUM_MIN_M
from sim_bench.aoloop import AOLoopConfig
from sim_bench.atmosphere import AtmosphereConfig
from sim_bench.photometry import (
    DEFAULT_THROUGHPUT,
    KECK_COLLECTING_AREA_M2,
    Band,
    band_data,
    photons_per_exposure,
)
from sim_bench.propagation import nyquist_pixscale_arcsec
from sim_bench.pupil import KECK_DIAMETER_M
from sim_bench.units import M_PER_KM

MIN_FRAME_ARCSEC: Final = 1.5
# Noll 1-4 (piston, tip, tilt, focus) are fitted and removed from every
# residual, and focus is the label: a diversity must be a higher mode.
MIN_DIVERSITY_MODE: Final = 5


# Beyond 1000 nm RMS the diversity would swamp the focus it is there to sign.
MAX_DIVERSITY_NM: Final = 1000.0
# A sodium layer outside 70-110 km is a typing error, not a layer (it lies at 80-100 km).
SODIUM_RANGE_LIMITS_M: Final = (70.0 * M_PER_KM, 110.0 * M_PER_KM)
# A star brighter than 0 mag saturates TRICK in one exposure and is no guide
# star for this loop; negative values are typing errors.
MIN_MAGNITUDE: Final = 0.0
MAX_MAGNITUDE: Final = 30.0


def check_diversity_range(lo_nm: float, hi_nm: float) -> None:
    """Refuse a diversity range that is not ``0 < lo <= hi <= MAX_DIVERSITY_NM``, finite.

    ``lo == hi`` is a fixed diversity; a uniform draw from it gives ``lo``.
    Raises ValueError, one line that does not name the field (pydantic and
    the command line name it).
    """
    ok = math.isfinite(lo_nm) and math.isfinite(hi_nm)
    if not (ok and 0.0 < lo_nm <= hi_nm <= MAX_DIVERSITY_NM):
        raise ValueError(
            f"must be (lo, hi) with 0 < lo <= hi <= {MAX_DIVERSITY_NM:g} nm RMS,"
            f" got {lo_nm}, {hi_nm}"
        )


def check_sodium_range(lo_m: float, hi_m: float) -> None:
    """Refuse a sodium range, m, outside ``SODIUM_RANGE_LIMITS_M`` or not ``lo < hi``.

    Raises ValueError, one line in km (the unit the command line takes) that
    does not name the field.
    """
    min_m, max_m = SODIUM_RANGE_LIMITS_M
    ok = math.isfinite(lo_m) and math.isfinite(hi_m)
    if not (ok and min_m <= lo_m < hi_m <= max_m):
        raise ValueError(
            f"must be (lo, hi) with {min_m / M_PER_KM:g} km <= lo < hi <= {max_m / M_PER_KM:g} km,"
            f" got {lo_m / M_PER_KM:g} km, {hi_m / M_PER_KM:g} km"  # m -> km
        )


def camera_with_drawn_diversity(
    camera: CameraConfig, range_nm: tuple[float, float], rng: np.random.Generator
) -> CameraConfig:
    """``camera`` with its diversity drawn uniformly from ``range_nm`` (nm RMS) by ``rng``.

    The one draw of a data set's batch, a ramp's step and a live bench; each
    caller builds ``rng`` from a stream of its own, so that its other draws
    stay those of a fixed diversity.
    """
    lo_nm, hi_nm = range_nm
    drawn_nm = float(rng.uniform(lo_nm, hi_nm))
    return camera.model_copy(update={"diversity_nm": drawn_nm})


class CameraConfig(BaseModel):
    """The simulated TRICK camera and the star it sees.

    Attributes
    ----------
    band
        Filter: H, K or Ks (monochromatic PSF at the band centre).
    magnitude
        Star magnitude in ``band``, ``MIN_MAGNITUDE..MAX_MAGNITUDE`` (0..30).
    photon_noise
        Poisson noise on star and background.
    read_noise_e
        Gaussian read noise, e- RMS.
    sampling_nyquist
        Pixel as a fraction of Nyquist: 1 -> lambda/(2D), 1/3 -> 3 lambda/(2D)
        at the band centre. Exactly one of this and ``pixscale_arcsec``.
    pixscale_arcsec
        Pixel scale, arcsec (TRICK: 0.05).
    frame_px
        Side of the square window, pixels; None picks the smallest odd size
        covering ``MIN_FRAME_ARCSEC`` (1.5 arcsec). Must cover 1.5 arcsec.
    exptime_s
        Exposure time, s (10 loop steps at 1 kHz).
    steps_per_exposure
        Loop steps summed on the detector per exposure.
    bias_adu
        Detector offset, ADU (keeps read-noise excursions above 0).
    background_e_per_px
        Sky + dark electrons per pixel per exposure (0: the paper's simulation
        has none).
    gain_e_per_adu
        e- per ADU (2, typical of H2RG read-outs; quantisation noise 0.6 e-).
    collecting_area_m2
        Collecting area, m^2 (Keck pupil's transmitting area).
    throughput
        Atmosphere-top to detected-electron efficiency (see photometry.py).
    diversity_nm
        Phase-diversity astigmatism, nm RMS, 0..``MAX_DIVERSITY_NM`` (1000).
    diversity_mode
        Noll index of the diversity mode (6: Z6, cos 2 theta); at least
        ``MIN_DIVERSITY_MODE`` (5), since Noll 1-4 are removed from the
        residual (and focus is the label).
    subpixel_per_nyquist
        Pixel-integration sub-pixels are at most lambda/(2D) / this.
    n_wavelengths
        Wavelengths across the band (odd; the centres of equal sub-bands, flat
        photon spectrum). 1 (default): monochromatic at the band centre; each
        extra wavelength costs one more PSF per step.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    band: Band = "H"
    # finite here, not by the model's allow_inf_nan: a NaN gets the same message as -1
    magnitude: float = Field(allow_inf_nan=True)
    photon_noise: bool
    read_noise_e: float = Field(ge=0.0)
    sampling_nyquist: float | None = Field(default=None, gt=0.0)
    pixscale_arcsec: float | None = Field(default=None, gt=0.0)
    frame_px: int | None = Field(default=None, ge=3, le=1024)
    exptime_s: float = Field(default=0.01, gt=0.0)
    steps_per_exposure: int = Field(default=10, ge=1)
    bias_adu: float = Field(default=1000.0, ge=0.0, le=60000.0)
    background_e_per_px: float = Field(default=0.0, ge=0.0)
    gain_e_per_adu: float = Field(default=2.0, gt=0.0)
    collecting_area_m2: float = Field(default=KECK_COLLECTING_AREA_M2, gt=0.0)
    throughput: float = Field(default=DEFAULT_THROUGHPUT, gt=0.0, le=1.0)
    diversity_nm: float = Field(default=200.0, ge=0.0, le=MAX_DIVERSITY_NM)
    diversity_mode: int = 6
    subpixel_per_nyquist: float = Field(default=1.0, gt=0.0, le=8.0)
    n_wavelengths: int = Field(default=1, ge=1, le=15)

    @field_validator("magnitude")
    @classmethod
    def _magnitude_in_range(cls, value: float) -> float:
        if not (math.isfinite(value) and MIN_MAGNITUDE <= value <= MAX_MAGNITUDE):
            raise ValueError(
                f"must be a finite number >= {MIN_MAGNITUDE:g} and <= {MAX_MAGNITUDE:g},"
                f" got {value}"
            )
        return value

    @field_validator("diversity_mode")
    @classmethod
    def _diversity_not_removed(cls, value: int) -> int:
        # a field's own check: its error names the field
        if value < MIN_DIVERSITY_MODE:
            raise ValueError(
                f"the diversity must be a mode that is not removed, Noll j >= {MIN_DIVERSITY_MODE}"
                f" (1-4 are piston, tip, tilt and focus), got {value}"
            )
        return value

    @model_validator(mode="after")
    def _check(self) -> CameraConfig:
        if self.n_wavelengths % 2 == 0:
            raise ValueError(f"n_wavelengths must be odd, got {self.n_wavelengths}")
        if (self.sampling_nyquist is None) == (self.pixscale_arcsec is None):
            raise ValueError("give exactly one of sampling_nyquist and pixscale_arcsec")
        if self.frame_px is not None and self.frame_px * self.pixel_arcsec < MIN_FRAME_ARCSEC:
            raise ValueError(
                f"frame_px={self.frame_px} covers {self.frame_px * self.pixel_arcsec:.3f} arcsec,"
                f" less than {MIN_FRAME_ARCSEC} arcsec"
            )
        return self

    @property
    def wavelength_m(self) -> float:
        """Band-centre wavelength, m (the PSF's monochromatic wavelength)."""
        return band_data(self.band).centre_m

    @property
    def wavelengths_m(self) -> tuple[float, ...]:
        """PSF wavelengths, m: centres of ``n_wavelengths`` equal parts of the band."""
        band = band_data(self.band)
        n = self.n_wavelengths
        return tuple(band.centre_m + band.width_m * ((i + 0.5) / n - 0.5) for i in range(n))

    @property
    def pixel_arcsec(self) -> float:
        """Resolved pixel scale, arcsec (from ``pixscale_arcsec`` or the sampling factor)."""
        if self.pixscale_arcsec is not None:
            return self.pixscale_arcsec
        assert self.sampling_nyquist is not None
        nyq = nyquist_pixscale_arcsec(self.wavelength_m, KECK_DIAMETER_M)
        return nyq / self.sampling_nyquist

    @property
    def frame_shape(self) -> tuple[int, int]:
        """``(ny, nx)`` of the window."""
        if self.frame_px is not None:
            return (self.frame_px, self.frame_px)
        n = math.ceil(MIN_FRAME_ARCSEC / self.pixel_arcsec - 1e-9)
        n += 1 - n % 2  # odd, so the optical axis sits on the central pixel
        return (n, n)

    @property
    def photons_per_exposure(self) -> float:
        """Mean detected star electrons per exposure (photometry.py)."""
        return photons_per_exposure(
            band=self.band,
            magnitude=self.magnitude,
            exptime_s=self.exptime_s,
            collecting_area_m2=self.collecting_area_m2,
            throughput=self.throughput,
        )

    @property
    def noiseless(self) -> bool:
        """True when frames carry no noise (they are then float32 ADU, unquantised)."""
        return not self.photon_noise and self.read_noise_e == 0


class ScenarioConfig(BaseModel):
    """One simulated data set: camera, batches, atmosphere and AO loop.

    Attributes
    ----------
    name
        Scenario id (S1..S8 or a custom name).
    n_exposures
        Exposures in the full data set.
    camera
        The TRICK camera and star.
    steps_per_batch
        Closed-loop steps per batch (1 kHz), including the discarded ones.
    discard_steps
        Steps discarded at the start of each batch while the loop converges.
    backgrounds_per_batch
        Star-free frames per batch (same detector model), for the master background.
    pupil_px
        Pupil grid size.
    atmosphere
        Layered atmosphere (:mod:`sim_bench.atmosphere`).
    ao
        The closed AO loop (:mod:`sim_bench.aoloop`).
    residual
        ``"aoloop"``: residuals of the closed loop; ``"none"``: a perfect loop
        (zero residual, diffraction-limited apart from focus and diversity),
        for fast tests and checks of the optics alone.
    sodium_range_m
        Sodium altitudes drawn per exposure, m: conventions.md's 88-92 km;
        within ``SODIUM_RANGE_LIMITS_M`` (70-110 km), lo < hi.
        A wider range gives training labels beyond the sodium range
        (87.28-92.90 km is -1500..+1500 nm).
    diversity_range_nm
        None: every batch has the camera's ``diversity_nm``. (lo, hi): each
        batch draws its diversity uniformly from it, nm RMS, so that a model
        learns to read frames whose diversity, in its own waves, differs
        (another band's camera: 200 nm in K is 152 nm in H waves); lo == hi
        is a fixed diversity (``DIVERSNM`` records it all the same); hi at
        most ``MAX_DIVERSITY_NM``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1)
    n_exposures: int = Field(ge=1)
    camera: CameraConfig
    steps_per_batch: int = Field(default=1030, ge=1)
    discard_steps: int = Field(default=30, ge=0)
    backgrounds_per_batch: int = Field(default=10, ge=1)
    pupil_px: int = Field(default=160, ge=16, le=512)
    atmosphere: AtmosphereConfig = Field(default_factory=AtmosphereConfig)
    ao: AOLoopConfig = Field(default_factory=AOLoopConfig)
    residual: Literal["aoloop", "none"] = "aoloop"
    sodium_range_m: tuple[float, float] = (SODIUM_MIN_M, SODIUM_MAX_M)
    diversity_range_nm: tuple[float, float] | None = None

    # field checks, not the model's: the error names the field (and the CLI its flag)
    @field_validator("sodium_range_m")
    @classmethod
    def _sodium_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        check_sodium_range(*value)
        return value

    @field_validator("diversity_range_nm")
    @classmethod
    def _diversity_range(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None:
            check_diversity_range(*value)
        return value

    @model_validator(mode="after")
    def _check(self) -> ScenarioConfig:
        kept = self.steps_per_batch - self.discard_steps
        if kept < self.camera.steps_per_exposure:
            raise ValueError(
                f"steps_per_batch - discard_steps = {kept} is less than one exposure"
                f" ({self.camera.steps_per_exposure} steps)"
            )
        if kept % self.camera.steps_per_exposure:
            raise ValueError(
                f"steps_per_batch - discard_steps = {kept} is not a multiple of"
                f" steps_per_exposure = {self.camera.steps_per_exposure}"
            )
        step_s = self.camera.exptime_s / self.camera.steps_per_exposure
        if not math.isclose(step_s * self.ao.loop_rate_hz, 1.0, rel_tol=1e-9):
            raise ValueError(
                f"camera exptime_s / steps_per_exposure = {step_s} s does not match"
                f" ao.loop_rate_hz = {self.ao.loop_rate_hz}"
            )
        if self.residual == "aoloop" and self.pupil_px % self.ao.n_lenslets:
            raise ValueError(
                f"pupil_px={self.pupil_px} must be a multiple of ao.n_lenslets={self.ao.n_lenslets}"
            )
        return self

    @property
    def exposures_per_batch(self) -> int:
        """(steps_per_batch - discard_steps) / steps_per_exposure (100 by default)."""
        kept = self.steps_per_batch - self.discard_steps
        return kept // self.camera.steps_per_exposure

    @property
    def loop_dt_s(self) -> float:
        """Duration of one loop step, s (exptime / steps per exposure: 1 ms)."""
        return self.camera.exptime_s / self.camera.steps_per_exposure


# Paper, Table 2: id -> (exposures, H mag, noisy, sampling factor).
_TABLE2: Final[dict[str, tuple[int, float, bool, float]]] = {
    "S1": (13_500, 13.0, False, 1.0),
    "S2": (13_500, 13.0, True, 1.0),
    "S3": (13_500, 13.0, False, 1.0 / 3.0),
    "S4": (13_500, 13.0, True, 1.0 / 3.0),
    "S5": (8_800, 15.0, False, 1.0),
    "S6": (8_800, 15.0, True, 1.0),
    "S7": (8_800, 15.0, False, 1.0 / 3.0),
    "S8": (8_800, 15.0, True, 1.0 / 3.0),
}
SCENARIOS: Final[tuple[str, ...]] = tuple(_TABLE2)


def scenario(name: str) -> ScenarioConfig:
    """The paper's scenario ``name`` (S1..S8); ValueError naming the known ones otherwise."""
    try:
        n_exp, mag, noisy, sampling = _TABLE2[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None
    camera = CameraConfig(
        band="H",
        magnitude=mag,
        photon_noise=noisy,
        read_noise_e=5.0 if noisy else 0.0,
        sampling_nyquist=sampling,
    )
    return ScenarioConfig(name=name, n_exposures=n_exp, camera=camera)
