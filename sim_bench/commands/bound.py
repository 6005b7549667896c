"""``sim-bench bound``: the ideal observer's per-frame focus RMSE on a scenario."""

from __future__ import annotations

import argparse
from typing import Any

# ObserverGrid fields whose flags (the same dest) default to the grid's own
_GRID_FLAGS = frozenset({"coarse_step_nm", "fine_step_nm"})


def _flag_default(dest: str) -> Any:
    """The ObserverGrid default behind the flag ``dest`` (for ``--help``)."""
    from sim_bench.observer import ObserverGrid

    return ObserverGrid.model_fields[dest].default


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bound`` subcommand and its flags to ``subparsers``."""
    from service.clitools import lazy_defaults_formatter
    from sim_bench.arguments import add_scenario_overrides

    p = subparsers.add_parser(
        "bound",
        formatter_class=lazy_defaults_formatter(_flag_default, _GRID_FLAGS),
        help="the lowest per-frame focus RMSE any estimator can reach, estimated (ideal observer)",
        description=(
            "Simulate a scenario's exposures, exactly those `generate` writes for the same "
            "--scenario, --exposures, --seed and overrides (--magnitude, --sampling, "
            "--sodium-range-km, --diversity-range-nm), and estimate each one's focus with an "
            "observer told everything else the simulator drew (loop residual, star, "
            "diversity, detector). Its "
            "posterior-mean RMSE approximates, in expectation, the lowest any estimator of "
            "the focus from those frames can reach. Prints a JSON summary (nm RMS); --out "
            "also keeps every exposure's posterior. About 0.8 s per exposure and core at "
            "H = 15. Saturated frames are refused (the likelihood assumes none)."
        ),
    )
    p.add_argument("--scenario", required=True, help="scenario id, S1 to S8")
    p.add_argument(
        "--exposures", type=int, default=1000, help="exposures to observe (default 1000)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the data set (default 0)")
    add_scenario_overrides(p)
    # the grid's defaults are ObserverGrid's (None: not given), read when the help is
    # printed, so that a plain parse does not import the simulator
    p.add_argument(
        "--coarse-step-nm", type=float, default=None,
        help="coarse focus grid, nm (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--fine-step-nm", type=float, default=None,
        help="refined focus grid, nm (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--residual-unknown",
        action="store_true",
        help=(
            "tell the observer nothing of the loop residual (a perfect loop's PSF at the "
            "known star position): an estimator to compare with, no longer a bound"
        ),
    )
    p.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: all cores)"
    )
    p.add_argument("--out", default=None, help="JSON report with every exposure (optional)")
    p.add_argument(
        "--plot",
        default=None,
        help="figure of the estimates and errors against the truth, .png/.pdf/.svg (optional)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from pydantic import ValidationError

    from service.atomic import write_text_atomic
    from service.clitools import UserError, validation_message
    from service.paths import output_file_problem
    from sim_bench.arguments import scenario_from_args
    from sim_bench.bound import observe_plan
    from sim_bench.dataset import dataset_plan
    from sim_bench.execution import execution_config
    from sim_bench.observer import ObserverGrid, SaturatedFrameError, saturation_problem
    from sim_bench.planning import DatasetError

    out = None if args.out is None else Path(args.out)
    plot = None if args.plot is None else Path(args.plot)
    # checked before minutes of simulation, not after
    for flag, path in (("--out", out), ("--plot", plot)):
        problem = None if path is None else output_file_problem(path)
        if problem is not None:
            raise UserError(f"{flag}: {problem}")
    if plot is not None:
        from sim_bench.bound_figure import plot_format_problem

        problem = plot_format_problem(plot)
        if problem is not None:
            raise UserError(f"--plot: {problem}")
    try:
        steps = {"coarse_step_nm": args.coarse_step_nm, "fine_step_nm": args.fine_step_nm}
        grid = ObserverGrid(**{k: v for k, v in steps.items() if v is not None})
    except ValidationError as exc:
        flags = {"coarse_step_nm": "--coarse-step-nm", "fine_step_nm": "--fine-step-nm"}
        # the model's own check compares the two steps: name the finer one
        raise UserError(validation_message(exc, flags, default="--fine-step-nm")) from None
    try:
        config = scenario_from_args(args)
        plan = dataset_plan(config, n_exposures=args.exposures, seed=args.seed)
        execution = execution_config(workers=args.workers, scheduler=None)
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    problem = saturation_problem(config)
    if problem is not None:
        raise UserError(f"--magnitude: {problem}")
    try:
        report = observe_plan(
            plan,
            grid=grid,
            execution=execution,
            residual_known=not args.residual_unknown,
            progress=not args.quiet,
        )
    except SaturatedFrameError as exc:
        raise UserError(f"--magnitude: {exc}") from None
    if out is not None:
        write_text_atomic(out, json.dumps(report, indent=1, allow_nan=False) + "\n")
    if plot is not None:
        from sim_bench.bound_figure import plot_bound

        plot_bound(report, plot)
    brief = {k: v for k, v in report.items() if k != "exposures"}
    print(json.dumps(brief, indent=2, allow_nan=False))
    return 0
