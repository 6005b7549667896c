"""Simulated TRICK exposures: closed-loop residuals + sodium focus + diversity -> frames.

For each exposure of a batch: the sodium altitude h ~ U(88, 92) km gives the
focus a4 (:func:`service.sodium.sodium_focus_nm`); the residual OPD of each
of the exposure's 10 loop steps has its piston, tip, tilt and focus fitted
and removed (:class:`~sim_bench.zernike.ModeProjector`; tip and tilt are
removed from the simulation, as in the paper) and ``a4 Z4`` plus the 200 nm
RMS Z6 diversity added; the 10 PSFs are summed on the detector (so the label
is exact); the detector model adds the noise.

:func:`simulate_batch` is a pure function of ``(config, batch_index, seed)``:
every random stream derives from ``SeedSequence([seed, batch_index])``.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt

from service.fitsfiles import FileHeader
from service.sodium import sodium_focus_nm
from sim_bench.aoloop import AOLoop, AOLoopConfig, LoopCalibration, calibrate
from sim_bench.atmosphere import LayeredAtmosphere
from sim_bench.detector import read_out
from sim_bench.propagation import MFTPropagator
from sim_bench.pupil import Pupil, keck_pupil
from sim_bench.scenarios import CameraConfig, ScenarioConfig, camera_with_drawn_diversity
from sim_bench.units import M_PER_KM, NM_PER_M
from sim_bench.zernike import ModeProjector, zernike_basis

# Modes fitted and removed from every residual before the focus is substituted.
_REMOVED_MODES: Final = (1, 2, 3, 4)


class ResidualSource(Protocol):
    """A continuing closed-loop residual: the next ``n_steps`` OPD maps (m)."""

    def next_steps(self, n_steps: int) -> npt.NDArray[np.float32]: ...


class ZeroResidual:
    """Placeholder residual (a perfect AO loop): zero OPD for every step."""

    def __init__(self, *, pupil_px: int) -> None:
        self._n = pupil_px

    def next_steps(self, n_steps: int) -> npt.NDArray[np.float32]:
        """``(n_steps, n, n)`` zeros."""
        return np.zeros((n_steps, self._n, self._n), dtype=np.float32)


@functools.lru_cache(maxsize=8)
def shared_pupil(n_px: int) -> Pupil:
    """The default Keck pupil at ``n_px``, built once per process (read-only array)."""
    pupil = keck_pupil(n_px=n_px)
    # Shared between callers and threads: make accidental writes fail loudly.
    pupil.amplitude.flags.writeable = False
    return pupil


@functools.lru_cache(maxsize=8)
def shared_calibration(config: AOLoopConfig, n_px: int) -> LoopCalibration:
    """The loop calibration for the shared pupil, built once per process.

    The interaction matrix and reconstructor depend only on the AO
    configuration and the pupil (no randomness), and building them costs
    0.1-1 s, comparable to simulating a whole batch: cache them.
    """
    return calibrate(config, shared_pupil(n_px))


class LoopResidual:
    """Residuals of the closed AO loop (:class:`sim_bench.aoloop.AOLoop`) on a fresh atmosphere."""

    def __init__(self, config: ScenarioConfig, *, pupil: Pupil, rng: np.random.Generator) -> None:
        atm_rng, wfs_rng = rng.spawn(2)
        atmosphere = LayeredAtmosphere(
            config.atmosphere, pupil_px=pupil.n_px, pixel_m=pupil.pixel_m, rng=atm_rng
        )
        calibration = (
            shared_calibration(config.ao, pupil.n_px) if pupil is shared_pupil(pupil.n_px) else None
        )
        self._loop = AOLoop(
            config.ao, atmosphere=atmosphere, pupil=pupil, rng=wfs_rng, calibration=calibration
        )

    def next_steps(self, n_steps: int) -> npt.NDArray[np.float32]:
        """``(n_steps, n, n)`` residual OPD (m) of the next loop steps."""
        return self._loop.run(n_steps)


def residual_source(
    config: ScenarioConfig, *, pupil: Pupil, rng: np.random.Generator
) -> ResidualSource:
    """The residual source ``config.residual`` names: the closed loop or a perfect one."""
    if config.residual == "none":
        return ZeroResidual(pupil_px=pupil.n_px)
    return LoopResidual(config, pupil=pupil, rng=rng)


class ExposureRenderer:
    """Expected star electrons of one exposure from its loop-step residuals.

    Parameters
    ----------
    camera
        Camera, star and diversity.
    pupil
        Pupil on the simulation grid.
    """

    def __init__(self, *, camera: CameraConfig, pupil: Pupil) -> None:
        self.camera = camera
        self.pupil = pupil
        self.propagators = [
            MFTPropagator(
                pupil=pupil,
                wavelength_m=wl,
                pixscale_arcsec=camera.pixel_arcsec,
                frame_shape=camera.frame_shape,
                subpixel_per_nyquist=camera.subpixel_per_nyquist,
            )
            for wl in camera.wavelengths_m
        ]
        # The band-centre propagator (the only one when monochromatic).
        self.propagator = self.propagators[len(self.propagators) // 2]
        basis = zernike_basis(_REMOVED_MODES, n_px=pupil.n_px, diameter_m=pupil.diameter_m)
        self._projector = ModeProjector(basis=basis, weights=pupil.amplitude)
        self._z4 = basis[_REMOVED_MODES.index(4)].astype(np.float32)
        div = zernike_basis([camera.diversity_mode], n_px=pupil.n_px, diameter_m=pupil.diameter_m)
        # nm at the configuration boundary -> m inside.
        self._diversity_m = (div[0] * camera.diversity_nm / NM_PER_M).astype(np.float32)
        self._photons = camera.photons_per_exposure
        # The residual's own part of the diversity mode, fitted with the removed
        # modes (they are not orthogonal on the segmented, obscured pupil).
        label_modes = (*_REMOVED_MODES, camera.diversity_mode)
        label_basis = zernike_basis(label_modes, n_px=pupil.n_px, diameter_m=pupil.diameter_m)
        self._label_projector = ModeProjector(basis=label_basis, weights=pupil.amplitude)

    def aberrated_opd_m(
        self, residual_m: npt.NDArray[Any], focus_nm: float
    ) -> npt.NDArray[np.float32]:
        """Residuals ``(k, n, n)`` (m), Z1-Z4 replaced by ``focus_nm`` Z4, plus the diversity."""
        res = np.asarray(residual_m, dtype=np.float32)
        opd = self._projector.remove(res)
        opd += self._z4 * np.float32(focus_nm / NM_PER_M) + self._diversity_m  # nm -> m
        return opd

    def diversity_mode_nm(self, residual_m: npt.NDArray[Any]) -> float:
        """The exposure's coefficient of the diversity mode, nm RMS (the ``ASTIGNM`` label).

        The diversity plus the residual's coefficient of that mode, averaged
        over the exposure's steps ``(k, n, n)`` (m): the astigmatism the
        camera sees, which an astigmatism output would estimate.
        """
        # the fit is linear: the mean map's coefficient is the mean of the steps'
        mean_m = np.asarray(residual_m).mean(axis=0, dtype=np.float64)
        c = self._label_projector.coefficients(mean_m)
        return float(self.camera.diversity_nm + c[-1] * NM_PER_M)  # m -> nm

    def electrons(self, residual_m: npt.NDArray[Any], focus_nm: float) -> npt.NDArray[np.float32]:
        """Expected star electrons ``(ny, nx)`` of one exposure over the steps of ``residual_m``."""
        opd = self.aberrated_opd_m(residual_m, focus_nm)
        # Each step and each wavelength carries an equal share of the photons.
        scale = np.float32(self._photons / (opd.shape[0] * len(self.propagators)))
        total = self.propagators[0].psf_sum(opd)
        for prop in self.propagators[1:]:
            total += prop.psf_sum(opd)
        return total * scale

    @property
    def window_fraction(self) -> float:
        """Fraction of a diffraction-limited exposure's light that falls in the window."""
        return float(np.mean([p.window_fraction for p in self.propagators]))


def detector_frames(
    camera: CameraConfig, electrons: npt.NDArray[Any], rng: np.random.Generator
) -> npt.NDArray[Any]:
    """Read ``electrons`` (expected star e-, any shape) out through ``camera``'s detector."""
    return read_out(
        electrons,
        rng=rng,
        photon_noise=camera.photon_noise,
        read_noise_e=camera.read_noise_e,
        background_e_per_px=camera.background_e_per_px,
        bias_adu=camera.bias_adu,
        gain_e_per_adu=camera.gain_e_per_adu,
    )


def object_header(camera: CameraConfig, **extra: Any) -> FileHeader:
    """The FITS keywords of ``camera``'s object frames (IMAGETYP OBJECT)."""
    return FileHeader(
        imagetyp="OBJECT",
        exptime_s=camera.exptime_s,
        band=camera.band,
        pixscale_arcsec=camera.pixel_arcsec,
        mag=camera.magnitude,
        gain_e_per_adu=camera.gain_e_per_adu,
        rdnoise_e=camera.read_noise_e,
        extra=extra,
    )


@dataclass(frozen=True)
class BatchResult:
    """One simulated batch.

    Attributes
    ----------
    frames
        ``(n_exp, ny, nx)`` object frames, ADU: uint16 for noisy cameras,
        float32 (unquantised) for noiseless ones.
    backgrounds
        ``(n_bg, ny, nx)`` star-free frames of the same detector model.
    table
        Per-exposure truth: ``FOCUSNM`` (the label, sodium focus, nm RMS Z4),
        ``ASTIGNM`` (the diversity mode's coefficient: the diversity plus the
        residual's, mean over the exposure, nm RMS), ``SODIUMKM`` (km),
        ``BATCH``, ``SEED``, ``STEP`` (first loop step, counted from the
        batch start) and ``TIME`` (s since the batch start).
    header
        FITS keywords of the object frames.
    """

    frames: npt.NDArray[Any]
    backgrounds: npt.NDArray[Any]
    table: Mapping[str, npt.NDArray[Any]]
    header: FileHeader


@dataclass(frozen=True)
class BatchStart:
    """A batch's random draws and machinery, before its first exposure.

    Attributes
    ----------
    camera
        The camera, with the batch's diversity when the scenario draws it.
    renderer
        Renders the expected electrons of an exposure.
    source
        The closed-loop residual, its discarded start already run.
    altitude_m
        Sodium altitude of each exposure, m.
    focus_nm
        The labels: sodium focus of each exposure, nm RMS Z4.
    detector_seed, background_seed
        The streams of the object frames' and the background frames' noise.
    """

    camera: CameraConfig
    renderer: ExposureRenderer
    source: ResidualSource
    altitude_m: npt.NDArray[np.float64]
    focus_nm: npt.NDArray[np.float64]
    detector_seed: np.random.SeedSequence
    background_seed: np.random.SeedSequence

    def exposures(self) -> Iterator[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]]:
        """Each exposure's loop-step residuals ``(k, n, n)`` (m) and expected star electrons.

        Advances :attr:`source`: iterate once, in order, for the batch's exposures.
        """
        k = self.camera.steps_per_exposure
        for focus_nm in self.focus_nm:
            steps = self.source.next_steps(k)
            yield steps, self.renderer.electrons(steps, float(focus_nm))

    def object_frames(self, electrons: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """The batch's object frames (ADU) from all its expected electrons ``(n_exp, ny, nx)``.

        The noise of the whole batch is one draw from :attr:`detector_seed`, so
        the frames depend on every exposure being read out together.
        """
        return detector_frames(self.camera, electrons, np.random.default_rng(self.detector_seed))


def start_batch(config: ScenarioConfig, *, batch_index: int, seed: int) -> BatchStart:
    """Draw batch ``batch_index`` of run ``seed`` up to its first exposure.

    Shared by :func:`simulate_batch` and the ideal observer
    (:mod:`sim_bench.observer`), so that both see the same exposures.
    """
    if batch_index < 0 or seed < 0:
        raise ValueError(f"batch_index and seed must be >= 0, got {batch_index}, {seed}")
    cam = config.camera
    ss_loop, ss_sodium, ss_obj, ss_bg = np.random.SeedSequence([seed, batch_index]).spawn(4)
    if config.diversity_range_nm is not None:
        # a stream of its own, so that the other draws stay those of a fixed diversity
        div_rng = np.random.default_rng(np.random.SeedSequence([seed, batch_index, 1]))
        cam = camera_with_drawn_diversity(cam, config.diversity_range_nm, div_rng)
    pupil = shared_pupil(config.pupil_px)
    renderer = ExposureRenderer(camera=cam, pupil=pupil)
    source = residual_source(config, pupil=pupil, rng=np.random.default_rng(ss_loop))
    # uniform in altitude, as conventions.md draws it (so the focus labels are not quite flat)
    lo_m, hi_m = config.sodium_range_m
    n_exp = config.exposures_per_batch
    altitude_m = np.random.default_rng(ss_sodium).uniform(lo_m, hi_m, size=n_exp)
    source.next_steps(config.discard_steps)
    return BatchStart(
        camera=cam,
        renderer=renderer,
        source=source,
        altitude_m=altitude_m,
        focus_nm=sodium_focus_nm(altitude_m),
        detector_seed=ss_obj,
        background_seed=ss_bg,
    )


def simulate_batch(config: ScenarioConfig, *, batch_index: int, seed: int) -> BatchResult:
    """Simulate one batch of ``config.exposures_per_batch`` exposures.

    Parameters
    ----------
    config
        The scenario.
    batch_index
        Index of the batch (>= 0); part of the random streams' key.
    seed
        Run seed (>= 0).

    Returns
    -------
    BatchResult
        Frames, backgrounds, per-exposure truth and header.
    """
    start = start_batch(config, batch_index=batch_index, seed=seed)
    cam, renderer, focus_nm = start.camera, start.renderer, start.focus_nm
    n_exp, k = config.exposures_per_batch, cam.steps_per_exposure
    electrons = np.empty((n_exp, *cam.frame_shape), dtype=np.float32)
    astig_nm = np.empty(n_exp, dtype=np.float64)
    for i, (steps, expected_e) in enumerate(start.exposures()):
        electrons[i] = expected_e
        astig_nm[i] = renderer.diversity_mode_nm(steps)
    frames = start.object_frames(electrons)
    bg_e = np.zeros((config.backgrounds_per_batch, *cam.frame_shape), dtype=np.float32)
    backgrounds = detector_frames(cam, bg_e, np.random.default_rng(start.background_seed))
    altitude_m = start.altitude_m
    step = config.discard_steps + k * np.arange(n_exp)
    table = {
        "FOCUSNM": focus_nm.astype(np.float64),
        "ASTIGNM": astig_nm,
        "SODIUMKM": altitude_m / M_PER_KM,  # m -> km at the table boundary
        "BATCH": np.full(n_exp, batch_index, dtype=np.int64),
        "SEED": np.full(n_exp, seed, dtype=np.int64),
        "STEP": step.astype(np.int64),
        "TIME": step * config.loop_dt_s,
    }
    if config.diversity_range_nm is not None:
        table["DIVERSNM"] = np.full(n_exp, cam.diversity_nm)  # this batch's draw, nm RMS
    header = object_header(cam, SCENARIO=config.name)
    return BatchResult(frames=frames, backgrounds=backgrounds, table=table, header=header)
