"""The closed LGS AO loop: atmosphere -> DM -> SH-WFS -> reconstructor -> integrator.

Timing (one loop step = 1 / loop_rate_hz): at step k the atmosphere is taken
at t_k = k / loop_rate_hz, the DM holds the commands c_k, the residual is
r_k = atm_k - DM(c_k), and the WFS measures s_k on r_k. The integrator
update g R s_k is applied from step k + 1 + lag_steps: with lag_steps = 1
the measurement of frame k is read out and computed during frame k + 1 and
shapes the DM from frame k + 2 (two frames of total delay, the usual
"1 frame of integration + 1 frame of lag").

The loop never corrects piston, tip, tilt or focus (see
:mod:`sim_bench.reconstructor`): the atmospheric focus stays in the residual
(:mod:`sim_bench.exposure` replaces it by the sodium focus). Piston, tip and
tilt are removed from the returned residual (tip/tilt are removed from the
simulation, conventions.md).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim_bench.atmosphere import AtmosphereConfig, LayeredAtmosphere
from sim_bench.dm import DeformableMirror
from sim_bench.pupil import Pupil, grid_coordinates_m, keck_pupil
from sim_bench.reconstructor import filtered_reconstructor, interaction_matrix
from sim_bench.units import RAD_PER_ARCSEC
from sim_bench.wfs import ShackHartmann, photons_per_subaperture
from sim_bench.zernike import zernike_basis


class AOLoopConfig(BaseModel):
    """The K1AO high-order loop (paper, Table 1) and its LGS WFS photon budget.

    Attributes
    ----------
    loop_rate_hz
        Loop frequency, Hz.
    gain
        Integrator gain.
    lag_steps
        Extra loop steps between a measurement and its first use (see module).
    n_lenslets
        Shack-Hartmann subapertures per side.
    n_actuators
        DM actuators per side; Fried geometry needs n_lenslets + 1.
    coupling
        DM influence at the neighbouring actuator.
    lgs_magnitude
        LGS magnitude (V-like, at the sodium line).
    wfs_wavelength_m
        WFS wavelength, m (sets the diffraction part of the spot).
    lgs_zero_point_ph_s_m2
        Photons / s / m^2 of a magnitude-0 source in the WFS band. Johnson V
        (3640 Jy over d lambda / lambda = 0.16) gives 3640e-26 x 0.16 / h =
        8.79e9; the default 9.0e9 is 2.4 % above that (so 851 rather than 831
        photons in a full subaperture and a slope noise 1.2 % low), kept so
        that the shipped data sets reproduce.
    wfs_throughput
        Telescope + bench + WFS optics and detector QE, fraction.
    lgs_spot_fwhm_arcsec
        FWHM of the LGS spot from seeing and the sodium spot size, arcsec;
        the diffraction width lambda/d is added in quadrature.
    valid_threshold
        Minimum mean transmission of a valid subaperture.
    svd_rcond
        Relative singular-value threshold of the reconstructor.
    wfs_noise
        Add photon noise to the slopes.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    loop_rate_hz: float = Field(default=1000.0, gt=0)
    gain: float = Field(default=0.25, gt=0, lt=2)
    lag_steps: int = Field(default=1, ge=0, le=10)
    n_lenslets: int = Field(default=20, ge=2)
    n_actuators: int = Field(default=21, ge=3)
    coupling: float = Field(default=0.15, gt=0, lt=1)
    lgs_magnitude: float = Field(default=8.0, ge=-5, le=25)
    wfs_wavelength_m: float = Field(default=589e-9, gt=0)
    lgs_zero_point_ph_s_m2: float = Field(default=9.0e9, gt=0)
    wfs_throughput: float = Field(default=0.5, gt=0, le=1)
    lgs_spot_fwhm_arcsec: float = Field(default=1.0, ge=0)
    valid_threshold: float = Field(default=0.5, ge=0, lt=1)
    svd_rcond: float = Field(default=0.04, gt=0, lt=1)
    wfs_noise: bool = True

    @model_validator(mode="after")
    def _fried(self) -> AOLoopConfig:
        if self.n_actuators != self.n_lenslets + 1:
            raise ValueError(
                f"n_actuators ({self.n_actuators}) must be n_lenslets + 1 for Fried geometry"
            )
        return self


def slope_noise_rad(config: AOLoopConfig, wfs: ShackHartmann) -> npt.NDArray[np.float64]:
    """Per-valid-subaperture slope noise RMS (rad, per axis), sigma_spot / sqrt(N_ph)."""
    n_ph = photons_per_subaperture(
        magnitude=config.lgs_magnitude,
        zero_point_ph_s_m2=config.lgs_zero_point_ph_s_m2,
        area_m2=wfs.subaperture_area_m2,
        throughput=config.wfs_throughput,
        frame_s=1.0 / config.loop_rate_hz,
    )
    d_m = math.sqrt(wfs.subaperture_area_m2.max())  # full subaperture side
    diffraction_rad = config.wfs_wavelength_m / d_m
    # arcsec -> rad
    fwhm_rad = math.hypot(config.lgs_spot_fwhm_arcsec * RAD_PER_ARCSEC, diffraction_rad)
    sigma_spot_rad = fwhm_rad / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    return sigma_spot_rad / np.sqrt(n_ph)


# The AOLoopConfig fields a LoopCalibration depends on (gain, lag, noise and
# rate do not enter it).
CALIBRATION_FIELDS: Final = (
    "n_lenslets",
    "n_actuators",
    "coupling",
    "valid_threshold",
    "svd_rcond",
)


@dataclass(frozen=True)
class LoopCalibration:
    """What the loop derives from its configuration and pupil alone.

    Build it once with :func:`calibrate` and pass it to every :class:`AOLoop`
    of the same configuration and pupil (e.g. one per simulated batch) to skip
    the interaction matrix and its inversion (0.1-1 s, depending on how many
    BLAS threads fight for the cores). All arrays are read-only by convention.
    """

    config: AOLoopConfig
    amplitude: npt.NDArray[np.float32]
    pixel_m: float
    wfs: ShackHartmann
    dm: DeformableMirror
    interaction: npt.NDArray[np.float64]
    reconstructor: npt.NDArray[np.float64]
    n_modes_kept: int
    ptt_fit: npt.NDArray[np.float32]
    basis_1d_ptt: npt.NDArray[np.float32]


def calibrate(config: AOLoopConfig, pupil: Pupil) -> LoopCalibration:
    """Sensor, mirror, interaction matrix and reconstructor for ``config`` on ``pupil``."""
    n = pupil.n_px
    if n % config.n_lenslets:
        raise ValueError(f"pupil n_px={n} must be a multiple of n_lenslets={config.n_lenslets}")
    d_m = pupil.diameter_m / config.n_lenslets
    wfs = ShackHartmann(
        amplitude=pupil.amplitude,
        pixel_m=pupil.pixel_m,
        n_lenslets=config.n_lenslets,
        valid_threshold=config.valid_threshold,
    )
    dm = DeformableMirror(
        n_px=n,
        pixel_m=pupil.pixel_m,
        n_actuators=config.n_actuators,
        pitch_m=d_m,
        coupling=config.coupling,
    )
    w = pupil.amplitude.astype(np.float64)
    modes = zernike_basis([1, 2, 3, 4], n_px=n, diameter_m=pupil.diameter_m)
    interaction = interaction_matrix(wfs, dm)
    recon, n_kept = filtered_reconstructor(
        interaction,
        slope_modes=wfs.slopes_stack(modes[1:]).T,
        command_modes=dm.mode_overlaps(modes * w),
        rcond=config.svd_rcond,
    )
    # Entries below 1e-9 of the largest (actuators outside the pupil) would
    # be float32 denormals, which slow products down (~40x measured for the
    # DM influence functions, see sim_bench.dm).
    recon[np.abs(recon) < 1e-9 * np.abs(recon).max()] = 0.0
    # Piston, tip and tilt from the joint weighted least-squares fit of
    # Z1..Z4 (as sim_bench.zernike.ModeProjector does), as one dense (3, n^2)
    # matrix: fitting PTT alone would take part of the focus with it (piston
    # and focus overlap on the obscured pupil).
    flat = modes.reshape(4, -1)
    gram = (flat * w.ravel()) @ flat.T
    ptt_fit = np.linalg.solve(gram, flat * w.ravel())[:3].astype(np.float32)
    # Z1 = 1, Z2 = 2x/R, Z3 = 2y/R are planes wherever the pupil transmits.
    # The DM is orthogonal to them, so the residual's PTT is the atmosphere's:
    # the loop fits it on the atmosphere and subtracts it with the DM surface,
    # in the same small matrix product, through two extra columns (1, 2x/R)
    # of the separable 1-D influence basis.
    coord = grid_coordinates_m(n, pupil.pixel_m) / (pupil.diameter_m / 2.0)  # m -> x/R
    basis = np.concatenate([dm.basis_1d, np.ones((n, 1)), 2.0 * coord[:, None]], axis=1)
    return LoopCalibration(
        config=config,
        amplitude=pupil.amplitude.copy(),
        pixel_m=pupil.pixel_m,
        wfs=wfs,
        dm=dm,
        interaction=interaction,
        reconstructor=recon,
        n_modes_kept=n_kept,
        ptt_fit=ptt_fit,
        basis_1d_ptt=basis.astype(np.float32),
    )


class AOLoop:
    """The closed loop, stepped one frame at a time.

    Parameters
    ----------
    config
        Loop parameters.
    atmosphere
        The turbulence (its grid must match the pupil's).
    pupil
        Pupil transmission and grid.
    rng
        Random generator for the WFS noise.
    calibration
        From :func:`calibrate` for the same pupil and the same
        ``CALIBRATION_FIELDS`` of the config; built here when None.
    """

    def __init__(
        self,
        config: AOLoopConfig,
        *,
        atmosphere: LayeredAtmosphere,
        pupil: Pupil,
        rng: np.random.Generator,
        calibration: LoopCalibration | None = None,
    ) -> None:
        n = pupil.n_px
        if atmosphere.n_px != n or not math.isclose(atmosphere.pixel_m, pupil.pixel_m):
            raise ValueError("atmosphere and pupil grids differ")
        if calibration is None:
            calibration = calibrate(config, pupil)
        elif any(getattr(calibration.config, f) != getattr(config, f) for f in CALIBRATION_FIELDS):
            raise ValueError(f"calibration was built for other {', '.join(CALIBRATION_FIELDS)}")
        elif calibration.amplitude.shape != pupil.amplitude.shape or not np.array_equal(
            calibration.amplitude, pupil.amplitude
        ):
            raise ValueError("calibration was built for another pupil")
        self.config = config
        self.atmosphere = atmosphere
        self.pupil = pupil
        self.rng = rng
        self.calibration = calibration
        self.wfs = calibration.wfs
        self.dm = calibration.dm
        self.interaction = calibration.interaction
        self.n_modes_kept = calibration.n_modes_kept
        self.noise_rad = slope_noise_rad(config, self.wfs)
        self._gain_recon = (config.gain * calibration.reconstructor).astype(np.float32)
        self._noise32 = np.tile(self.noise_rad, 2).astype(np.float32)
        self._ptt_fit = calibration.ptt_fit
        self._basis_y = calibration.basis_1d_ptt
        self._basis_x_t = np.ascontiguousarray(self._basis_y.T)
        n_a = config.n_actuators
        # [:n_a, :n_a] = commands; [n_a, n_a] piston; [n_a, n_a+1] tip; [n_a+1, n_a] tilt.
        self._coef = np.zeros((n_a + 2, n_a + 2), dtype=np.float32)
        self._commands = self._coef[:n_a, :n_a]  # a view: updated in place
        self._pending: deque[npt.NDArray[np.float32]] = deque()
        self._atm = np.empty((n, n), dtype=np.float32)
        self.step_index = 0

    @property
    def dt_s(self) -> float:
        """Loop period, s."""
        return 1.0 / self.config.loop_rate_hz

    @property
    def commands_m(self) -> npt.NDArray[np.float32]:
        """Current DM commands (m), ``(n_actuators^2,)`` ordered [y, x] (a copy)."""
        return self._commands.ravel().copy()

    def _advance(self, out: npt.NDArray[np.float32]) -> None:
        """One loop step; the PTT-removed residual (m) goes into ``out`` (n, n) float32."""
        self.atmosphere.accumulate(self.step_index * self.dt_s, self._atm)
        n_a = self.config.n_actuators
        piston, tip, tilt = self._ptt_fit @ self._atm.reshape(-1)
        self._coef[n_a, n_a] = piston
        self._coef[n_a, n_a + 1] = tip
        self._coef[n_a + 1, n_a] = tilt
        # Residual = atmosphere - DM - (piston, tip, tilt), straight into out.
        np.subtract(self._atm, self._basis_y @ self._coef @ self._basis_x_t, out=out)
        # The WFS sees no difference: tip/tilt slopes are filtered out of R.
        slopes = self.wfs.slopes(out)
        if self.config.wfs_noise:
            noise = self.rng.standard_normal(slopes.size, dtype=np.float32)
            slopes += noise * self._noise32
        self._pending.append((self._gain_recon @ slopes).reshape(n_a, n_a))
        if len(self._pending) > self.config.lag_steps:
            self._commands += self._pending.popleft()
        self.step_index += 1

    def step(self) -> npt.NDArray[np.float64]:
        """Advance one step; the residual OPD (m), (n, n) float64, PTT removed."""
        out = np.empty_like(self._atm)
        self._advance(out)
        return out.astype(np.float64)

    def run(self, n_steps: int) -> npt.NDArray[np.float32]:
        """Advance ``n_steps``; residuals (m), (n_steps, n, n) float32, PTT removed."""
        if n_steps < 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps}")
        out = np.empty((n_steps, *self._atm.shape), dtype=np.float32)
        for k in range(n_steps):
            self._advance(out[k])
        return out


def time_loop(
    n_px: int, n_steps: int, *, seed: int = 0, clock: Callable[[], float] = time.perf_counter
) -> float:
    """Measured time (s) per closed-loop step at pupil sampling ``n_px``.

    Builds the default atmosphere and loop on the Keck pupil (set-up not
    timed), runs 20 warm-up steps, then times ``n_steps`` steps of
    :meth:`AOLoop.run` with ``clock`` (wall time by default; pass
    ``time.process_time`` for CPU time on a shared machine). ``n_px`` must be
    a multiple of 20 (80, 160, 320). Single-threaded BLAS is the caller's
    business (``OPENBLAS_NUM_THREADS=1`` before Python starts).
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    rng = np.random.default_rng(seed)
    pupil = keck_pupil(n_px=n_px)
    atm = LayeredAtmosphere(AtmosphereConfig(), pupil_px=n_px, pixel_m=pupil.pixel_m, rng=rng)
    loop = AOLoop(AOLoopConfig(), atmosphere=atm, pupil=pupil, rng=rng)
    loop.run(20)
    start = clock()
    loop.run(n_steps)
    return (clock() - start) / n_steps
