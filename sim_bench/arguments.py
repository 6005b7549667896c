"""Command-line overrides of a scenario or ramp preset, validated.

A bad value raises :class:`~sim_bench.planning.DatasetError` whose one-line
message names the command-line flag, not the pydantic field.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from pydantic import ValidationError

from service.clitools import validation_message
from sim_bench.planning import DatasetError
from sim_bench.units import M_PER_KM

if TYPE_CHECKING:
    import argparse

    from sim_bench.ramp import RampConfig
    from sim_bench.scenarios import CameraConfig, ScenarioConfig

# Largest simulated window side, px: beyond it a frame no longer fits the
# Fourier grid of any pupil sampling we run (and its FFT takes minutes).
MAX_FRAME_PX: Final = 1024
# Smallest: the star's core and a ring of pixels around it for the background.
MIN_FRAME_PX: Final = 5


def sampling_factor(text: str) -> float:
    """Parse ``--sampling``: a number or an exact fraction such as ``1/3``.

    The paper's undersampled camera is 1/3 Nyquist; 0.333 is a different,
    slightly coarser camera (another pixel scale and sub-pixel count), so the
    fraction is the way to ask for it exactly. Raises DatasetError.
    """
    from fractions import Fraction

    try:
        return float(Fraction(text.strip())) if "/" in text else float(text)
    except (ValueError, ZeroDivisionError):
        raise DatasetError(f"--sampling {text!r} is not a number or a fraction like 1/3") from None


def resolve_camera(
    camera: CameraConfig, *, magnitude: float | None, sampling: float | None
) -> CameraConfig:
    """``camera`` with the command line's overrides, validated (DatasetError names the flag).

    The ranges are :class:`~sim_bench.scenarios.CameraConfig`'s; this maps its
    fields to the flags.
    """
    from sim_bench.scenarios import MIN_FRAME_ARCSEC

    update: dict[str, Any] = {}
    if magnitude is not None:
        update["magnitude"] = magnitude
    if sampling is not None:
        update.update(sampling_nyquist=sampling, pixscale_arcsec=None)
    # the pixel scale follows from --sampling, so its errors are that flag's
    flags = {
        "magnitude": "--magnitude",
        "sampling_nyquist": "--sampling",
        "pixscale_arcsec": "--sampling",
    }
    try:
        out = type(camera).model_validate({**camera.model_dump(), **update})
    except ValidationError as exc:
        raise DatasetError(validation_message(exc, flags)) from None
    ny, nx = out.frame_shape
    if max(ny, nx) > MAX_FRAME_PX:
        raise DatasetError(
            f"--sampling {sampling}: the {MIN_FRAME_ARCSEC:g} arcsec window would be {nx} px wide "
            f"(at most {MAX_FRAME_PX})"
        )
    if min(ny, nx) < MIN_FRAME_PX:
        raise DatasetError(
            f"--sampling {sampling}: {out.pixel_arcsec:.3g} arcsec pixels leave a "
            f"{nx} px window (at least {MIN_FRAME_PX})"
        )
    return out


def resolve_scenario(
    name: str,
    *,
    magnitude: float | None = None,
    sampling: float | None = None,
    sodium_range_km: tuple[float, float] | None = None,
    diversity_range_nm: tuple[float, float] | None = None,
    extra: Mapping[str, ScenarioConfig] | None = None,
) -> ScenarioConfig:
    """The scenario ``name`` with the command line's overrides (DatasetError names the flag).

    Parameters
    ----------
    name
        The paper's S1..S8, or a key of ``extra``.
    magnitude
        The star's magnitude in the camera's band.
    sampling
        Pixel as a fraction of Nyquist (the pixel scale follows).
    sodium_range_km
        Sodium altitudes drawn per exposure, km (70 <= LO < HI <= 110,
        ``scenarios.SODIUM_RANGE_LIMITS_M``).
    diversity_range_nm
        Diversity drawn per batch, nm RMS (0 < LO <= HI <= 1000,
        ``scenarios.MAX_DIVERSITY_NM``; LO == HI is a fixed diversity).

    The ranges are :class:`~sim_bench.scenarios.ScenarioConfig`'s and
    :class:`~sim_bench.scenarios.CameraConfig`'s; this maps their fields to
    the flags.
    extra
        Scenarios a command knows besides the paper's (``valid-ramp``'s K4),
        listed with them when ``name`` is unknown.
    """
    from sim_bench.scenarios import SCENARIOS, scenario

    others = dict(extra or {})
    if name not in SCENARIOS and name not in others:
        known = ", ".join([*SCENARIOS, *others])
        raise DatasetError(f"--scenario {name!r} is unknown; known: {known}")
    config = others[name] if name in others else scenario(name)
    camera = resolve_camera(config.camera, magnitude=magnitude, sampling=sampling)
    update: dict[str, Any] = {"camera": camera.model_dump()}
    if sodium_range_km is not None:
        lo_km, hi_km = sodium_range_km
        update["sodium_range_m"] = (lo_km * M_PER_KM, hi_km * M_PER_KM)  # km -> m at the boundary
    if diversity_range_nm is not None:
        lo_nm, hi_nm = diversity_range_nm
        update["diversity_range_nm"] = (float(lo_nm), float(hi_nm))
    flags = {"sodium_range_m": "--sodium-range-km", "diversity_range_nm": "--diversity-range-nm"}
    try:
        return type(config).model_validate({**config.model_dump(), **update})
    except ValidationError as exc:
        raise DatasetError(validation_message(exc, flags)) from None


def resolve_ramp(
    name: str, *, step_nm: float | None = None, magnitude: float | None = None
) -> RampConfig:
    """The ramp preset ``name`` with the command line's overrides (DatasetError names the flag)."""
    from sim_bench.ramp import check_ramp_size, ramp_preset

    try:
        config = ramp_preset(name)
    except ValueError as exc:
        raise DatasetError(f"--preset: {exc}") from None
    camera = resolve_camera(config.camera, magnitude=magnitude, sampling=None)
    update: dict[str, Any] = {"camera": camera.model_dump()}
    if step_nm is not None:
        if not (np.isfinite(step_nm) and step_nm > 0):
            raise DatasetError(f"--step-nm must be a finite number > 0, got {step_nm}")
        try:
            # counted before the ramp is built: a tiny step would allocate TiB
            check_ramp_size(config.start_nm, config.stop_nm, step_nm)
        except ValueError as exc:
            raise DatasetError(f"--step-nm {step_nm:g}: {exc}") from None
        update["step_nm"] = step_nm
    try:
        return type(config).model_validate({**config.model_dump(), **update})
    except ValidationError as exc:
        raise DatasetError(validation_message(exc, {"step_nm": "--step-nm"})) from None


def add_scenario_overrides(p: argparse.ArgumentParser, *, sodium: bool = True) -> None:
    """The flags that change a scenario, one definition for every command that takes them.

    ``generate`` and ``bound`` take them all, so that ``bound`` can observe
    the very exposures of any data set ``generate`` writes
    (:func:`scenario_from_args` reads them back). ``valid-ramp`` and
    ``serve`` take them too, less ``--sodium-range-km`` (``sodium=False``:
    a ramp commands its focus, a live bench drifts it), so that a bench
    retrained with other overrides gets a validity ramp and a live camera of
    its own.
    """
    p.add_argument(
        "--magnitude", type=float, default=None, help="override the star's magnitude in its band"
    )
    p.add_argument(
        "--sampling",
        metavar="S",
        default=None,
        help=(
            "override the sampling factor: 1 = pixel of lambda/(2D), 1/3 = 3 lambda/(2D) "
            "(a fraction is exact; 0.333 is a slightly coarser camera)"
        ),
    )
    if sodium:
        p.add_argument(
            "--sodium-range-km",
            type=float,
            nargs=2,
            metavar=("LO", "HI"),
            default=None,
            help=(
                "sodium altitudes drawn per exposure, km (default 88 92); 87.28 92.90 gives "
                "focus labels over -1500..+1500 nm, beyond the sodium range"
            ),
        )
    p.add_argument(
        "--diversity-range-nm",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        default=None,
        help=(
            "draw the diversity uniformly from LO..HI nm RMS instead of the camera's 200 nm, "
            "once per data set batch, ramp step or live bench (the files' DIVERSNM column "
            "records it); LO == HI is a fixed diversity"
        ),
    )


def scenario_from_args(
    args: argparse.Namespace, *, extra: Mapping[str, ScenarioConfig] | None = None
) -> ScenarioConfig:
    """``args.scenario`` with the flags of :func:`add_scenario_overrides` (DatasetError).

    ``extra``: scenarios the command knows besides S1..S8 (:func:`resolve_scenario`).
    A parser without ``--sodium-range-km`` (``sodium=False``) keeps the scenario's.
    """
    sodium_range_km = getattr(args, "sodium_range_km", None)
    return resolve_scenario(
        args.scenario,
        magnitude=args.magnitude,
        sampling=None if args.sampling is None else sampling_factor(args.sampling),
        sodium_range_km=tuple(sodium_range_km) if sodium_range_km else None,
        diversity_range_nm=tuple(args.diversity_range_nm) if args.diversity_range_nm else None,
        extra=extra,
    )
