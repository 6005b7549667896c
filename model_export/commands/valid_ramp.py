"""``valid-ramp``: simulate the wide focus ramp that measures a model's valid range."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``valid-ramp`` subcommand (of ``python -m model_export.simdata``)."""
    p = subparsers.add_parser(
        "valid-ramp",
        help="simulate a ramp beyond the sodium range with a scenario's camera",
        description="Write a focus ramp (default -1500..1500 nm by 50 nm, 10 shots/step).",
    )
    p.add_argument("--scenario", default="S4", help="camera of this scenario: S1..S8 or K4")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--start-nm", type=float, default=-1500.0)
    p.add_argument("--stop-nm", type=float, default=1500.0)
    p.add_argument("--step-nm", type=float, default=50.0)
    p.add_argument("--shots", type=int, default=10, help="exposures per step")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate the ramp (resumable)."""
    from pathlib import Path

    from pydantic import ValidationError

    from model_export.simdata import validity_ramp_config
    from service.clitools import UserError
    from sim_bench.execution import execution_config
    from sim_bench.planning import DatasetError
    from sim_bench.ramp_writer import generate_ramp, ramp_plan

    if args.shots < 1:
        raise UserError(f"--shots must be >= 1, got {args.shots}")
    if not args.start_nm <= 0.0 <= args.stop_nm:
        raise UserError("--start-nm .. --stop-nm must contain 0")
    try:
        config = validity_ramp_config(
            args.scenario,
            start_nm=args.start_nm,
            stop_nm=args.stop_nm,
            step_nm=args.step_nm,
            shots=args.shots,
        )
        plan = ramp_plan(config, seed=args.seed)
        manifest = generate_ramp(
            plan,
            Path(args.out),
            execution=execution_config(workers=args.workers, scheduler=None),
        )
    except ValueError as exc:  # unknown scenario, bad step
        msg = exc.errors()[0]["msg"] if isinstance(exc, ValidationError) else str(exc)
        raise UserError(msg) from None
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    print(manifest)
    return 0
