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
(engineer A's exposure code replaces it by the sodium focus). Piston, tip and
tilt are removed from the returned residual (tip/tilt are removed from the
simulation, conventions.md).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim_bench.atmosphere import AtmosphereConfig, LayeredAtmosphere
from sim_bench.dm import DeformableMirror
from sim_bench.pupil import Pupil, keck_pupil
from sim_bench.reconstructor import filtered_reconstructor, interaction_matrix
from sim_bench.wfs import ARCSEC_RAD, ShackHartmann, photons_per_subaperture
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
        Photons / s / m^2 of a magnitude-0 source in the WFS band; 9.0e9 is
        Johnson V (3640 Jy over d lambda / lambda = 0.16).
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

    model_config = ConfigDict(frozen=True, extra="forbid")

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
    fwhm_rad = math.hypot(config.lgs_spot_fwhm_arcsec * ARCSEC_RAD, diffraction_rad)
    sigma_spot_rad = fwhm_rad / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    return sigma_spot_rad / np.sqrt(n_ph)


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
    """

    def __init__(
        self,
        config: AOLoopConfig,
        *,
        atmosphere: LayeredAtmosphere,
        pupil: Pupil,
        rng: np.random.Generator,
    ) -> None:
        n = pupil.n_px
        if atmosphere.n_px != n or not math.isclose(atmosphere.pixel_m, pupil.pixel_m):
            raise ValueError("atmosphere and pupil grids differ")
        if n % config.n_lenslets:
            raise ValueError(f"pupil n_px={n} must be a multiple of n_lenslets")
        self.config = config
        self.atmosphere = atmosphere
        self.pupil = pupil
        self.rng = rng
        d_m = pupil.diameter_m / config.n_lenslets
        self.wfs = ShackHartmann(
            amplitude=pupil.amplitude,
            pixel_m=pupil.pixel_m,
            n_lenslets=config.n_lenslets,
            valid_threshold=config.valid_threshold,
        )
        self.dm = DeformableMirror(
            n_px=n,
            pixel_m=pupil.pixel_m,
            n_actuators=config.n_actuators,
            pitch_m=d_m,
            coupling=config.coupling,
        )
        w = pupil.amplitude.astype(np.float64)
        modes = zernike_basis([1, 2, 3, 4], n_px=n, diameter_m=pupil.diameter_m)
        self.interaction = interaction_matrix(self.wfs, self.dm)
        recon, self.n_modes_kept = filtered_reconstructor(
            self.interaction,
            slope_modes=self.wfs.slopes_stack(modes[1:]).T,
            command_modes=self.dm.mode_overlaps(modes * w),
            rcond=config.svd_rcond,
        )
        # Entries below 1e-9 of the largest (actuators outside the pupil)
        # would be float32 denormals, which make the product ~10x slower.
        recon[np.abs(recon) < 1e-9 * np.abs(recon).max()] = 0.0
        self._gain_recon = (config.gain * recon).astype(np.float32)
        self.noise_rad = slope_noise_rad(config, self.wfs)
        self._noise32 = np.tile(self.noise_rad, 2).astype(np.float32)
        # Piston, tip and tilt from the joint weighted least-squares fit of
        # Z1..Z4 (as sim_bench.zernike.ModeProjector does), as one dense
        # (3, n^2) matrix: fitting PTT alone would take part of the focus with
        # it (piston and focus overlap on the obscured pupil).
        flat = modes.reshape(4, -1)
        gram = (flat * w.ravel()) @ flat.T
        self._ptt_fit = np.linalg.solve(gram, flat * w.ravel())[:3].astype(np.float32)
        # Z1 = 1, Z2 = 2x/R, Z3 = 2y/R; removed as planes over the whole grid
        # (identical to the modes wherever the pupil transmits).
        coord = (np.arange(n) - (n - 1) / 2.0) * pupil.pixel_m / (pupil.diameter_m / 2.0)
        self._two_rho = (2.0 * coord).astype(np.float32)
        self._commands = np.zeros(self.dm.n_commands, dtype=np.float32)
        self._pending: deque[npt.NDArray[np.float32]] = deque()
        self._atm = np.empty((n, n), dtype=np.float32)
        self._res = np.empty((n, n), dtype=np.float32)
        self.step_index = 0

    @property
    def dt_s(self) -> float:
        """Loop period, s."""
        return 1.0 / self.config.loop_rate_hz

    @property
    def commands_m(self) -> npt.NDArray[np.float32]:
        """Current DM commands (m), ordered [y, x] (a copy)."""
        return self._commands.copy()

    def _advance(self, out: npt.NDArray[np.float32]) -> None:
        """One loop step; the PTT-removed residual (m) goes into ``out`` (n, n) float32."""
        self.atmosphere.accumulate(self.step_index * self.dt_s, self._atm)
        np.subtract(self._atm, self.dm.surface_m(self._commands), out=self._res)
        slopes = self.wfs.slopes(self._res)
        if self.config.wfs_noise:
            noise = self.rng.standard_normal(slopes.size, dtype=np.float32)
            slopes += noise * self._noise32
        self._pending.append(self._gain_recon @ slopes)
        if len(self._pending) > self.config.lag_steps:
            self._commands += self._pending.popleft()
        piston, tip, tilt = self._ptt_fit @ self._res.reshape(-1)
        np.subtract(self._res, (piston + tip * self._two_rho)[None, :], out=out)
        out -= (tilt * self._two_rho)[:, None]
        self.step_index += 1

    def step(self) -> npt.NDArray[np.float64]:
        """Advance one step; the residual OPD (m), (n, n) float64, PTT removed."""
        out = np.empty_like(self._res)
        self._advance(out)
        return out.astype(np.float64)

    def run(self, n_steps: int) -> npt.NDArray[np.float32]:
        """Advance ``n_steps``; residuals (m), (n_steps, n, n) float32, PTT removed."""
        if n_steps < 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps}")
        out = np.empty((n_steps, *self._res.shape), dtype=np.float32)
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
