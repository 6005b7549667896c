"""``sim-bench ramp``: simulate an on-bench focus ramp (T1, T2) into a directory."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``ramp`` subcommand and its flags to ``subparsers``."""
    p = subparsers.add_parser(
        "ramp",
        help="simulate an on-bench focus ramp (T1, T2) into FITS files",
        description=(
            "Simulate the on-bench focus ramp of a preset (conventions.md, T1 or T2): "
            "00_background.fits, then one OBJECT cube per focus step (step_000_m300nm.fits, "
            "...) whose sorted-name order is the ramp order, and a ramp.json manifest. "
            "Resumes a killed run; different arguments are refused unless --overwrite."
        ),
    )
    p.add_argument("--preset", required=True, help="ramp preset, T1 or T2")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="seed of the ramp (default 0)")
    p.add_argument(
        "--step-nm",
        type=float,
        default=None,
        # the cap is sim_bench.ramp.MAX_RAMP_STEPS (not imported: --help stays instant)
        help="focus step, nm RMS (default: the preset's); the ramp may have at most 10000 steps",
    )
    p.add_argument(
        "--magnitude", type=float, default=None, help="override the star's magnitude (K band)"
    )
    p.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: all cores)"
    )
    p.add_argument("--scheduler", default=None, metavar="ADDR", help="Dask scheduler address")
    p.add_argument("--overwrite", action="store_true", help="replace a different ramp")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from service.clitools import UserError
    from sim_bench.arguments import resolve_ramp
    from sim_bench.execution import execution_config
    from sim_bench.planning import DatasetError
    from sim_bench.ramp_writer import generate_ramp, ramp_plan

    try:
        config = resolve_ramp(args.preset, step_nm=args.step_nm, magnitude=args.magnitude)
        plan = ramp_plan(config, seed=args.seed)
        execution = execution_config(workers=args.workers, scheduler=args.scheduler)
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
