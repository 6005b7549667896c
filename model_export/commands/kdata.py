"""``k-data``: simulate the K-band (50 mas) training set derived from S4."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``k-data`` subcommand (to ``model-export`` and ``model_export.simdata``)."""
    from sim_bench.arguments import add_scenario_overrides

    p = subparsers.add_parser(
        "k-data",
        help="simulate S4 with TRICK in K at 50 mas (for a model scored on T1/T2)",
        description=(
            "Write a data set like sim-bench generate, for the K-band scenario 'K4': S4's "
            "bench with TRICK in K at 50 mas, a K = 11.7 star and 41 px frames, which "
            "generate's overrides below change. A killed "
            "run restarted with the same arguments resumes; different arguments are refused "
            "unless --overwrite."
        ),
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument(
        "--exposures", type=int, default=13_500, help="exposures to write (default 13500)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the data set (default 0)")
    # generate's overrides, so that a K bench of another star, camera or diversity can be
    # simulated too (--magnitude: the K magnitude, 11.7 unless given)
    add_scenario_overrides(p)
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace a different data set")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate the data set (resumable; SIGTERM stops it as Ctrl-C does)."""
    from pathlib import Path

    from pydantic import ValidationError

    from model_export.simdata import k_band_scenario
    from service.clitools import UserError, validation_message
    from sim_bench.arguments import scenario_from_args
    from sim_bench.dataset import DatasetPlan, generate_dataset
    from sim_bench.execution import execution_config
    from sim_bench.interrupts import sigterm_as_interrupt
    from sim_bench.planning import DatasetError

    if args.exposures < 1:
        raise UserError(f"--exposures must be >= 1, got {args.exposures}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    try:
        # sim-bench generate's rules for its overrides, on the K scenario
        k4 = k_band_scenario(n_exposures=args.exposures)
        config = scenario_from_args(
            argparse.Namespace(**{**vars(args), "scenario": k4.name}), extra={k4.name: k4}
        )
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    except ValidationError as exc:
        raise UserError(validation_message(exc, {"n_exposures": "--exposures"})) from None
    plan = DatasetPlan(
        scenario=config,
        seed=args.seed,
        n_exposures=args.exposures,
        exposures_per_batch=config.exposures_per_batch,
    )
    try:
        execution = execution_config(workers=args.workers, scheduler=None)
        with sigterm_as_interrupt():
            manifest = generate_dataset(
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
