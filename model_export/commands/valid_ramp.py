"""``valid-ramp``: simulate the wide focus ramp that measures a model's valid range."""

from __future__ import annotations

import argparse
import math
from typing import Final

# RampConfig field -> flag, for pydantic's messages.
RAMP_FLAGS: Final = {
    "start_nm": "--start-nm",
    "stop_nm": "--stop-nm",
    "step_nm": "--step-nm",
    "shots_per_step": "--shots",
    "diversity_range_nm": "--diversity-range-nm",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``valid-ramp`` subcommand (to ``model-export`` and ``model_export.simdata``)."""
    from sim_bench.arguments import add_scenario_overrides

    p = subparsers.add_parser(
        "valid-ramp",
        help="simulate a ramp beyond the sodium range with a scenario's camera",
        description=(
            "Write a focus ramp (default -1500..1500 nm by 50 nm, 10 shots/step) seen by a "
            "scenario's camera, for export --ramp. Give it the overrides the training data "
            "was generated with (--magnitude, --sampling, --diversity-range-nm), so that the "
            "ramp is of the model's own camera. A killed run restarted with the same "
            "arguments resumes; different arguments are refused unless --overwrite."
        ),
    )
    p.add_argument(
        "--scenario", default="S4", help="camera of this scenario: S1..S8 or K4 (default S4)"
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument(
        "--start-nm", type=float, default=-1500.0, help="first focus, nm (<= 0; default -1500)"
    )
    p.add_argument(
        "--stop-nm", type=float, default=1500.0, help="last focus, nm (>= 0; default 1500)"
    )
    p.add_argument(
        "--step-nm", type=float, default=50.0,
        # the cap is sim_bench.ramp.MAX_RAMP_STEPS (not imported: --help stays instant)
        help="focus step, nm (> 0; at most 10,000 steps from start to stop; default 50)",
    )  # fmt: skip
    p.add_argument("--shots", type=int, default=10, help="exposures per step (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the ramp (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    add_scenario_overrides(p, sodium=False)
    p.add_argument("--overwrite", action="store_true", help="replace a different ramp")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _check_ramp(start_nm: float, stop_nm: float, step_nm: float) -> None:
    """Finite bounds around 0 and a positive step giving at most ``MAX_RAMP_STEPS`` steps."""
    from service.clitools import UserError
    from sim_bench.ramp import MAX_RAMP_STEPS, ramp_step_count

    for flag, value in (("--start-nm", start_nm), ("--stop-nm", stop_nm), ("--step-nm", step_nm)):
        if not math.isfinite(value):
            raise UserError(f"{flag} must be a finite number, got {value}")
    if not start_nm <= 0.0 <= stop_nm:
        raise UserError(f"--start-nm {start_nm} .. --stop-nm {stop_nm} must contain 0")
    if not step_nm > 0:
        raise UserError(f"--step-nm must be > 0, got {step_nm}")
    # counted as the ramp will be, before anything is built (a tiny step gives inf)
    n_steps = ramp_step_count(start_nm, stop_nm, step_nm)
    if n_steps > MAX_RAMP_STEPS:
        raise UserError(
            f"--step-nm {step_nm}: {start_nm} .. {stop_nm} nm would be {n_steps:.4g} steps "
            f"(at most {MAX_RAMP_STEPS:,})"
        )


def run(args: argparse.Namespace) -> int:
    """Generate the ramp (resumable; SIGTERM stops it as Ctrl-C does)."""
    from pathlib import Path

    from pydantic import ValidationError

    from model_export.simdata import k_band_scenario, validity_ramp_config
    from service.clitools import UserError, validation_message
    from sim_bench.arguments import scenario_from_args
    from sim_bench.execution import execution_config
    from sim_bench.interrupts import sigterm_as_interrupt
    from sim_bench.planning import DatasetError
    from sim_bench.ramp_writer import generate_ramp, ramp_plan

    if args.shots < 1:
        raise UserError(f"--shots must be >= 1, got {args.shots}")
    _check_ramp(args.start_nm, args.stop_nm, args.step_nm)
    try:
        # generate's overrides, from their one definition (DatasetError names the flag)
        scenario = scenario_from_args(args, extra={"K4": k_band_scenario()})
        config = validity_ramp_config(
            scenario,
            start_nm=args.start_nm,
            stop_nm=args.stop_nm,
            step_nm=args.step_nm,
            shots=args.shots,
        )
        execution = execution_config(workers=args.workers, scheduler=None)
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    except ValidationError as exc:
        raise UserError(validation_message(exc, RAMP_FLAGS, "--scenario")) from None
    try:
        plan = ramp_plan(config, seed=args.seed)
        with sigterm_as_interrupt():
            manifest = generate_ramp(
                plan,
                Path(args.out),
                execution=execution,
                overwrite=args.overwrite,
                progress=not args.quiet,
            )
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    print(manifest)
    return 0
