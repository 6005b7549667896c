"""``sim-bench bench``: time the simulator and print the figures as JSON."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim_bench.scenarios import ScenarioConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand and its flags to ``subparsers``."""
    p = subparsers.add_parser(
        "bench",
        help="time the simulator (steps/s, exposures/s, pupil scaling); JSON on stdout",
        description=(
            "Time the real batch path of the S4 scenario (closed loop + PSF + detector, no "
            "file I/O) in worker processes with one BLAS thread each: closed-loop steps per "
            "second and exposures per second on one core, exposures per second with one "
            "batch per core, and the cost of a loop step at pupil samplings 80, 160 and 320 "
            "px. Medians of --repeats runs. Progress goes to stderr, JSON to stdout."
        ),
    )
    # the defaults are BenchConfig's and QUICK's, written out so that --help does not
    # import the simulator (a test checks they agree)
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="kept loop steps of a timed batch (default 1000; --quick: 20)",
    )
    p.add_argument(
        "--repeats", type=int, default=None, help="runs per figure, median (default 3; --quick: 1)"
    )
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--quick", action="store_true", help="short batches, one run: seconds")
    p.set_defaults(func=_run)


def override(config: ScenarioConfig, n_steps: int, pupil_px: int) -> ScenarioConfig:
    """``config`` keeping ``n_steps`` loop steps per batch on a ``pupil_px`` grid."""
    update = {"steps_per_batch": config.discard_steps + n_steps, "pupil_px": pupil_px}
    return type(config).model_validate({**config.model_dump(), **update})


def _run(args: argparse.Namespace) -> int:
    import importlib
    import json
    import sys

    from pydantic import ValidationError

    from service.clitools import UserError, validation_message
    from sim_bench.benchmark import QUICK, BenchConfig, TimeLoop, run_benchmark
    from sim_bench.exposure import simulate_batch
    from sim_bench.scenarios import scenario

    fields: dict[str, Any] = dict(QUICK) if args.quick else {}
    for name in ("steps", "repeats", "workers"):
        value = getattr(args, name)
        if value is not None:
            fields[name] = value
    try:
        bench = BenchConfig(**fields)
    except ValidationError as exc:
        raise UserError(validation_message(exc, {})) from None
    time_loop: TimeLoop | None
    try:
        time_loop = importlib.import_module("sim_bench.aoloop").time_loop
    except (ImportError, AttributeError):  # the AO loop alone is an extra figure
        time_loop = None

    def say(msg: str) -> None:
        print(f"sim-bench bench: {msg}", file=sys.stderr, flush=True)

    result = run_benchmark(
        bench,
        scenario_config=scenario(bench.scenario),
        override=override,
        batch_fn=simulate_batch,
        time_loop=time_loop,
        progress=say,
        quick=bool(args.quick),
    )
    print(json.dumps(result, indent=2))
    return 0
