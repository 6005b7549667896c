"""``sim-bench generate``: simulate a scenario's data set into a directory."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``generate`` subcommand and its flags to ``subparsers``."""
    from sim_bench.arguments import add_scenario_overrides

    p = subparsers.add_parser(
        "generate",
        help="simulate a scenario (S1-S8) into a FITS data set",
        description=(
            "Simulate the exposures of a scenario (conventions.md, S1-S8) and write them in "
            "the layout of docs/fits-layout.md: one OBJECT cube per batch with its per-frame truth "
            "in the FRAMES table, background.fits and a dataset.json manifest. A killed run "
            "restarted with the same arguments resumes; different arguments are refused "
            "unless --overwrite. The same --seed gives bit-identical files whatever --workers."
        ),
    )
    p.add_argument("--scenario", required=True, help="scenario id, S1 to S8")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument(
        "--exposures", type=int, default=None, help="exposures to write (default: the scenario's)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the data set (default 0)")
    p.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: all cores)"
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDR",
        help="Dask scheduler, e.g. tcp://127.0.0.1:8786 (needs the 'cluster' extra)",
    )
    add_scenario_overrides(p)
    p.add_argument("--overwrite", action="store_true", help="replace a different data set")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from service.clitools import UserError
    from sim_bench.arguments import scenario_from_args
    from sim_bench.dataset import dataset_plan, generate_dataset
    from sim_bench.execution import execution_config
    from sim_bench.planning import DatasetError

    try:
        config = scenario_from_args(args)
        plan = dataset_plan(config, n_exposures=args.exposures, seed=args.seed)
        execution = execution_config(workers=args.workers, scheduler=args.scheduler)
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
