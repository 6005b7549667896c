"""Simulated data the estimator needs beyond ``sim-bench generate``/``ramp``.

- The validity ramp: a focus ramp well beyond the sodium range (default
  -1500..+1500 nm in 50 nm steps, 10 shots a step) seen by a scenario's own
  camera, on which export measures the model's valid (monotonic) range. The
  scenario may carry ``sim-bench generate``'s overrides (magnitude, sampling,
  diversity), so that a retrained bench gets a ramp of its own camera.
- The K-band training set: scenario S4 with TRICK in K at its real 50 mas
  pixels (the on-bench ramps T1/T2 are in K), derived with
  ``model_validate`` of an updated S4 configuration.

Both go through the simulator's API (``sim_bench.scenarios``,
``sim_bench.ramp``, ``sim_bench.dataset``) and write the ``fits-frames.md``
layout, resumably. Run as ``python -m model_export.simdata``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from service.clitools import run_cli

if TYPE_CHECKING:
    from sim_bench.ramp import RampConfig
    from sim_bench.scenarios import ScenarioConfig

COMMANDS = ("model_export.commands.valid_ramp", "model_export.commands.kdata")

# K-band TRICK at the ramps' pixels (sim_bench.ramp.TRICK_PIXSCALE_ARCSEC) with a
# warm-bench thermal background; the magnitude sits between T1 (11.2) and T2 (12.3).
K_MAGNITUDE = 11.7
K_BACKGROUND_E_PER_PX = 5.0


def validity_ramp_config(
    scenario: str | ScenarioConfig,
    *,
    start_nm: float = -1500.0,
    stop_nm: float = 1500.0,
    step_nm: float = 50.0,
    shots: int = 10,
) -> RampConfig:
    """A ``sim_bench.ramp.RampConfig`` with ``scenario``'s camera and no bench NCPA/offset.

    Parameters
    ----------
    scenario
        One of the paper's S1..S8 or ``K4`` (:func:`k_band_scenario`) by
        name, or a scenario with ``sim-bench generate``'s overrides applied
        (``sim_bench.arguments.scenario_from_args``): the ramp takes its
        camera (band, star, pixels) and its ``diversity_range_nm``, which
        each ramp step then draws from.
    start_nm, stop_nm, step_nm
        The commanded focus ramp, nm RMS (Noll Z4), both ends included.
    shots
        Exposures per focus step.

    Raises
    ------
    ValueError
        An unknown scenario name, or a ramp its configuration refuses.
    """
    from sim_bench.ramp import RampConfig
    from sim_bench.scenarios import scenario as paper_scenario

    if isinstance(scenario, str):
        scenario = k_band_scenario() if scenario == "K4" else paper_scenario(scenario)
    return RampConfig(
        name=f"{scenario.name}-validity",
        camera=scenario.camera,
        start_nm=start_nm,
        stop_nm=stop_nm,
        step_nm=step_nm,
        shots_per_step=shots,
        ncpa_nm=(),
        focus_offset_nm=0.0,
        diversity_range_nm=scenario.diversity_range_nm,
    )


def k_band_scenario(
    *, magnitude: float = K_MAGNITUDE, n_exposures: int | None = None
) -> ScenarioConfig:
    """S4 with TRICK in K at 50 mas (a ``sim_bench.scenarios.ScenarioConfig`` named 'K4')."""
    from sim_bench.ramp import TRICK_K_FRAME_PX, TRICK_PIXSCALE_ARCSEC
    from sim_bench.scenarios import CameraConfig, ScenarioConfig, scenario

    s4 = scenario("S4")
    cam = CameraConfig.model_validate(
        {
            **s4.camera.model_dump(),
            "band": "K",
            "magnitude": magnitude,
            "sampling_nyquist": None,
            "pixscale_arcsec": TRICK_PIXSCALE_ARCSEC,
            "background_e_per_px": K_BACKGROUND_E_PER_PX,
            # the T1/T2 ramps' frames: at 50 mas the 1.5 arcsec minimum is 31 px,
            # which the models' 32 px window (and the daemon) would refuse
            "frame_px": TRICK_K_FRAME_PX,
        }
    )
    update: dict[str, Any] = {"name": "K4", "camera": cam.model_dump()}
    if n_exposures is not None:
        update["n_exposures"] = n_exposures
    return ScenarioConfig.model_validate({**s4.model_dump(), **update})


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m model_export.simdata``."""
    return run_cli("python -m model_export.simdata", __doc__ or "", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
