"""``sim-bench generate``: simulate a scenario's data set into a directory."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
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
            "draw each batch's diversity uniformly from LO..HI nm RMS instead of the "
            "camera's 200 nm (the batch's value is in the DIVERSNM column)"
        ),
    )
    p.add_argument("--overwrite", action="store_true", help="replace a different data set")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from service.clitools import UserError
    from sim_bench.arguments import resolve_scenario, sampling_factor
    from sim_bench.dataset import dataset_plan, generate_dataset
    from sim_bench.execution import execution_config
    from sim_bench.planning import DatasetError

    try:
        config = resolve_scenario(
            args.scenario,
            magnitude=args.magnitude,
            sampling=None if args.sampling is None else sampling_factor(args.sampling),
            sodium_range_km=tuple(args.sodium_range_km) if args.sodium_range_km else None,
            diversity_range_nm=(
                tuple(args.diversity_range_nm) if args.diversity_range_nm else None
            ),
        )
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
