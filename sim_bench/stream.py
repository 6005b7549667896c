"""A live exposure source: the simulated TRICK of a bench that keeps running.

:class:`ExposureStream` holds one continuing closed loop (engineer B's
atmosphere screens extend without limit) and renders each exposure from the
next ``steps_per_exposure`` loop steps with the focus it is given, for the
real-time simulated bench (``sim_bench.live``) at up to 100 Hz.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from sim_bench.exposure import ExposureRenderer, detector_frames, residual_source, shared_pupil
from sim_bench.scenarios import ScenarioConfig, camera_with_drawn_diversity


class ExposureStream:
    """Stateful exposure source for a live simulated TRICK.

    Parameters
    ----------
    config
        Scenario: camera, atmosphere, AO loop; ``discard_steps`` are run at
        construction so the loop has converged before the first exposure.
        With ``diversity_range_nm`` the bench draws its diversity from it
        once, at construction (a live bench is one continuing loop, as a
        data set's batch is): :attr:`diversity_nm`.
    rng
        Random generator for the loop, the residuals and the detector.
    seed
        Alternative to ``rng``: a seed for a fresh generator.

    Notes
    -----
    Not thread-safe (one caller at a time).
    """

    def __init__(
        self,
        *,
        config: ScenarioConfig,
        rng: np.random.Generator | None = None,
        seed: int | None = None,
    ) -> None:
        if (rng is None) == (seed is None):
            raise ValueError("give exactly one of rng and seed")
        gen = rng if rng is not None else np.random.default_rng(seed)
        self._config = config
        pupil = shared_pupil(config.pupil_px)
        loop_rng, self._det_rng = gen.spawn(2)
        camera = config.camera
        if config.diversity_range_nm is not None:
            # spawned after the loop's and the detector's: their streams stay those of
            # a fixed diversity
            (div_rng,) = gen.spawn(1)
            camera = camera_with_drawn_diversity(camera, config.diversity_range_nm, div_rng)
        self._camera = camera
        self._source = residual_source(config, pupil=pupil, rng=loop_rng)
        self._renderer = ExposureRenderer(camera=camera, pupil=pupil)
        self._step = 0
        self._advance(config.discard_steps)

    def _advance(self, n_steps: int) -> npt.NDArray[np.float32]:
        out = self._source.next_steps(n_steps)
        self._step += n_steps
        return out

    @property
    def band(self) -> str:
        """Filter of the frames (H, K or Ks)."""
        return self._camera.band

    @property
    def pixscale_arcsec(self) -> float:
        """Pixel scale, arcsec."""
        return self._camera.pixel_arcsec

    @property
    def exptime_s(self) -> float:
        """Exposure time of one frame, s."""
        return self._camera.exptime_s

    @property
    def diversity_nm(self) -> float:
        """The bench's diversity, nm RMS (the camera's, or the draw from the scenario's range)."""
        return self._camera.diversity_nm

    @property
    def frame_shape(self) -> tuple[int, int]:
        """``(ny, nx)`` of a frame."""
        return self._camera.frame_shape

    def next_exposure(self, focus_nm: float) -> tuple[npt.NDArray[Any], dict[str, float]]:
        """The next exposure with residual focus ``focus_nm`` (nm RMS, Noll Z4) substituted.

        Returns
        -------
        frame
            ``(ny, nx)`` ADU (uint16; float32 for a noiseless camera).
        truth
            ``focus_nm``, ``astig_nm`` (the diversity mode's coefficient, as the
            data sets' ``ASTIGNM``), ``time_s`` (start of the
            exposure since the loop started) and ``step`` (its first loop step).
        """
        if not np.isfinite(focus_nm):
            raise ValueError(f"focus_nm must be finite, got {focus_nm}")
        start = self._step
        residual = self._advance(self._camera.steps_per_exposure)
        electrons = self._renderer.electrons(residual, float(focus_nm))
        frame = detector_frames(self._camera, electrons, self._det_rng)
        truth = {
            "focus_nm": float(focus_nm),
            "astig_nm": self._renderer.diversity_mode_nm(residual),
            "time_s": start * self._config.loop_dt_s,
            "step": float(start),
        }
        return frame, truth

    def background(self) -> npt.NDArray[Any]:
        """One star-free ``(ny, nx)`` frame of the same detector (no loop time passes)."""
        zeros = np.zeros(self.frame_shape, dtype=np.float32)
        return detector_frames(self._camera, zeros, self._det_rng)
