"""On-bench focus ramps T1 and T2 (paper, Table 3), simulated.

The bench's calibration source sees no atmosphere, so a shot's wavefront is
the bench model: static non-common-path aberrations (NCPA, fixed Zernike
coefficients), an uncalibrated focus offset between TRICK and the bench's
own wavefront sensor, and a weak residual (independent random Zernike
coefficients on Z5..Z21 at every 1 ms step, standing in for bench seeing and
vibration), plus TRICK's 200 nm RMS Z6 diversity. The ramp commands focus
``start_nm .. stop_nm`` in ``step_nm`` steps; each step gives
``shots_per_step`` exposures, and ``n_background`` star-free frames are taken
once. The label of a step is the commanded focus (the offset is what the
paper's mean removal absorbs). With ``diversity_range_nm`` each step draws
its diversity from that range, as each batch of a data set does.
"""

from __future__ import annotations

from typing import Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from sim_bench.exposure import ExposureRenderer, detector_frames, shared_pupil
from sim_bench.scenarios import CameraConfig, camera_with_drawn_diversity, check_diversity_range
from sim_bench.units import NM_PER_M
from sim_bench.zernike import zernike_basis

TRICK_PIXSCALE_ARCSEC: Final = 0.05
# 41 px = 2.05 arcsec: the 1.5 arcsec minimum would give 31 px, smaller than the
# 32 px window of the shipped models, so the daemon would reject every frame for
# its shape. Odd keeps the axis on a pixel.
TRICK_K_FRAME_PX: Final = 41
# Bench NCPA (Noll j, nm RMS): about 38 nm RMS in all, astigmatism, coma,
# trefoil and spherical, the order of a well-aligned AO bench's NCPA.
DEFAULT_NCPA_NM: Final = (
    (5, 25.0),
    (6, -15.0),
    (7, 12.0),
    (8, -10.0),
    (9, 8.0),
    (10, -6.0),
    (11, 15.0),
)
_RESIDUAL_MODES: Final = tuple(range(5, 22))
# Most focus steps in one ramp. The paper's ramps have 61; 10,000 steps of 30
# shots of 41x41 px are already 1 GB of FITS files and hours of simulation,
# while a typing slip such as a 1e-9 nm step would ask for 6e11 steps (TiB of
# memory just for the list of focus values).
MAX_RAMP_STEPS: Final = 10_000


class RampConfig(BaseModel):
    """One focus ramp on the bench.

    Attributes
    ----------
    name
        Ramp id (T1, T2 or custom).
    camera
        TRICK in K at its real 0.05 arcsec pixels.
    start_nm, stop_nm, step_nm
        Commanded focus ramp, nm RMS (Noll Z4), both ends included.
    shots_per_step
        Exposures per focus step.
    n_background
        Star-free frames taken once for the ramp.
    ncpa_nm
        Static bench aberrations as (Noll j, nm RMS) pairs (j >= 5).
    focus_offset_nm
        Focus seen by TRICK when the bench commands 0, nm RMS.
    residual_rms_nm
        RMS of the weak per-step residual, nm, spread equally over Z5..Z21.
    pupil_px
        Pupil grid size.
    diversity_range_nm
        None: every step has the camera's ``diversity_nm``. (lo, hi): each
        step draws its diversity uniformly from it, nm RMS (recorded in the
        step's ``DIVERSNM`` column), like a data set made with the same
        range; lo == hi is a fixed diversity.
    """

    # NaN and infinity are never a focus: refused here rather than met in the maths
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1)
    camera: CameraConfig
    start_nm: float = -300.0
    stop_nm: float = 300.0
    step_nm: float = Field(default=10.0, gt=0.0)
    shots_per_step: int = Field(default=30, ge=1)
    n_background: int = Field(default=30, ge=1)
    ncpa_nm: tuple[tuple[int, float], ...] = DEFAULT_NCPA_NM
    focus_offset_nm: float = 20.0
    residual_rms_nm: float = Field(default=10.0, ge=0.0)
    pupil_px: int = Field(default=160, ge=16, le=512)
    diversity_range_nm: tuple[float, float] | None = None

    # a field's check, not the model's: the error names the field
    @field_validator("diversity_range_nm")
    @classmethod
    def _diversity_range(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None:
            check_diversity_range(*value)
        return value

    @model_validator(mode="after")
    def _check(self) -> RampConfig:
        if self.stop_nm < self.start_nm:
            raise ValueError(f"stop_nm ({self.stop_nm}) must be >= start_nm ({self.start_nm})")
        check_ramp_size(self.start_nm, self.stop_nm, self.step_nm)
        if any(j < 5 for j, _ in self.ncpa_nm):
            raise ValueError("ncpa_nm modes must be Noll j >= 5 (focus and below are set apart)")
        return self

    @property
    def n_steps(self) -> int:
        """Number of focus steps (61 for -300..300 by 10)."""
        return len(ramp_focus_values_nm(self))


def ramp_step_count(start_nm: float, stop_nm: float, step_nm: float) -> float:
    """Number of focus steps of ``start_nm..stop_nm`` by ``step_nm``, computed without allocating.

    A float, so that an absurd request (a huge count, inf for a zero step)
    can be refused before anything is built; both ends are included.
    """
    return float(np.floor((stop_nm - start_nm) / step_nm + 1e-9)) + 1.0


def check_ramp_size(start_nm: float, stop_nm: float, step_nm: float) -> None:
    """Refuse a ramp of more than :data:`MAX_RAMP_STEPS` steps (ValueError, one line)."""
    n = ramp_step_count(start_nm, stop_nm, step_nm)
    if n > MAX_RAMP_STEPS:
        count = f"{n:.0f}" if n < 1e12 else f"{n:.3g}"  # exact while it is readable
        raise ValueError(
            f"the {start_nm:g}..{stop_nm:g} nm ramp in {step_nm:g} nm steps would have "
            f"{count} steps (at most {MAX_RAMP_STEPS})"
        )


def ramp_focus_values_nm(config: RampConfig) -> npt.NDArray[np.float64]:
    """Commanded focus of each step, nm RMS: start, start + step, ... <= stop."""
    n = int(ramp_step_count(config.start_nm, config.stop_nm, config.step_nm))
    return config.start_nm + config.step_nm * np.arange(n, dtype=np.float64)


def _trick_k(magnitude: float) -> CameraConfig:
    return CameraConfig(
        band="K",
        magnitude=magnitude,
        photon_noise=True,
        read_noise_e=5.0,
        pixscale_arcsec=TRICK_PIXSCALE_ARCSEC,
        frame_px=TRICK_K_FRAME_PX,
        # Thermal background of the warm bench optics in K over 10 ms, per 50 mas pixel.
        background_e_per_px=5.0,
    )


_PRESETS: Final = {"T1": 11.2, "T2": 12.3}


def ramp_preset(name: str) -> RampConfig:
    """The paper's ramp ``name`` (T1: K = 11.2, T2: K = 12.3); ValueError otherwise."""
    try:
        mag = _PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown ramp {name!r}; known: {', '.join(_PRESETS)}") from None
    return RampConfig(name=name, camera=_trick_k(mag))


def _bench_static_m(config: RampConfig) -> npt.NDArray[np.float32]:
    js = [j for j, _ in config.ncpa_nm]
    if not js:
        return np.zeros((config.pupil_px, config.pupil_px), dtype=np.float32)
    basis = zernike_basis(js, n_px=config.pupil_px)
    coeff_m = np.array([a for _, a in config.ncpa_nm]) / NM_PER_M  # nm -> m
    return np.tensordot(coeff_m, basis, axes=1).astype(np.float32)


def ramp_step_camera(config: RampConfig, *, step_index: int, seed: int) -> CameraConfig:
    """The camera of step ``step_index``: ``config.camera``, or with the step's diversity draw.

    With ``config.diversity_range_nm`` the draw comes from a stream of its
    own, ``SeedSequence([seed, 1, step_index, 1])``, so that the step's other
    draws are those of a fixed diversity.
    """
    if config.diversity_range_nm is None:
        return config.camera
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1, step_index, 1]))
    return camera_with_drawn_diversity(config.camera, config.diversity_range_nm, rng)


def ramp_step_diversity_nm(config: RampConfig, *, step_index: int, seed: int) -> float:
    """The diversity of step ``step_index``, nm RMS: the camera's, or the step's draw."""
    return ramp_step_camera(config, step_index=step_index, seed=seed).diversity_nm


class RampStep(NamedTuple):
    """What one ramp step gives: its shots, commanded focus and drawn diversity.

    Attributes
    ----------
    shots
        ``(shots_per_step, ny, nx)`` ADU (uint16; float32 for a noiseless camera).
    focus_nm
        Commanded focus, nm RMS (Noll Z4).
    diversity_nm
        The diversity the shots were rendered with, nm RMS, when the ramp
        draws it (``diversity_range_nm``; the ``DIVERSNM`` column); None for
        the camera's fixed diversity.
    """

    shots: npt.NDArray[Any]
    focus_nm: float
    diversity_nm: float | None


def ramp_step(config: RampConfig, *, step_index: int, seed: int) -> RampStep:
    """Simulate step ``step_index``: shots, commanded focus and the diversity used.

    Deterministic in ``(config, step_index, seed)``; streams from
    ``SeedSequence([seed, 1, step_index])`` (and the diversity's,
    :func:`ramp_step_camera`).
    """
    focus = ramp_focus_values_nm(config)
    if not 0 <= step_index < len(focus):
        raise ValueError(f"step_index must be in 0..{len(focus) - 1}, got {step_index}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    cam = ramp_step_camera(config, step_index=step_index, seed=seed)
    ss_res, ss_det = np.random.SeedSequence([seed, 1, step_index]).spawn(2)
    renderer = ExposureRenderer(camera=cam, pupil=shared_pupil(config.pupil_px))
    static = _bench_static_m(config)
    k = cam.steps_per_exposure
    res_basis = zernike_basis(_RESIDUAL_MODES, n_px=config.pupil_px).astype(np.float32)
    rng = np.random.default_rng(ss_res)
    sigma_m = config.residual_rms_nm / NM_PER_M / np.sqrt(len(_RESIDUAL_MODES))  # nm -> m
    true_focus_nm = float(focus[step_index]) + config.focus_offset_nm
    electrons = np.empty((config.shots_per_step, *cam.frame_shape), dtype=np.float32)
    for i in range(config.shots_per_step):
        coeff = rng.normal(0.0, sigma_m, size=(k, len(_RESIDUAL_MODES))).astype(np.float32)
        opd = np.tensordot(coeff, res_basis, axes=1) + static
        electrons[i] = renderer.electrons(opd, true_focus_nm)
    shots = detector_frames(cam, electrons, np.random.default_rng(ss_det))
    drawn_nm = None if config.diversity_range_nm is None else cam.diversity_nm
    return RampStep(shots, float(focus[step_index]), drawn_nm)


def simulate_ramp_step(
    config: RampConfig, *, step_index: int, seed: int
) -> tuple[npt.NDArray[np.uint16] | npt.NDArray[np.float32], float]:
    """Shots ``(shots_per_step, ny, nx)`` ADU of step ``step_index`` and its commanded focus (nm).

    :func:`ramp_step` without the diversity (what the writer records).
    """
    step = ramp_step(config, step_index=step_index, seed=seed)
    return step.shots, step.focus_nm


def simulate_ramp_background(
    config: RampConfig, *, seed: int
) -> npt.NDArray[np.uint16] | npt.NDArray[np.float32]:
    """``(n_background, ny, nx)`` star-free frames, ADU; stream ``SeedSequence([seed, 0])``."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    cam = config.camera
    zeros = np.zeros((config.n_background, *cam.frame_shape), dtype=np.float32)
    return detector_frames(cam, zeros, np.random.default_rng(np.random.SeedSequence([seed, 0])))
