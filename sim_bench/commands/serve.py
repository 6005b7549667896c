"""``sim-bench serve``: the live simulated bench (TRICK frames in real time)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from service.protocol import DEFAULT_FRAME_ENDPOINT, DEFAULT_PUB_ENDPOINT
from sim_bench.bench_endpoint import DEFAULT_BENCH_CONTROL_ENDPOINT

if TYPE_CHECKING:
    from sim_bench.drift import DriftConfig
    from sim_bench.live import LiveConfig
    from sim_bench.truthlog import TruthLog

# model field -> argparse dest of the flags whose defaults are the models'
_LIVE_FLAGS = {
    "rate_hz": "rate",
    "time_compression": "time_compression",
    "background_frames": "background_frames",
    "startup_delay_s": "startup_delay_s",
}
_DRIFT_FLAGS = {
    "kind": "drift",
    "start_km": "drift_start_km",
    "rate_km_per_hour": "drift_rate_km_per_hour",
    "sigma_km_per_sqrt_hour": "drift_sigma_km_per_sqrt_hour",
}
ENDPOINT_FLAGS = {
    "frames_endpoint": "--frames-endpoint",
    "offsets_endpoint": "--offsets-endpoint",
    "control_endpoint": "--control-endpoint",
}


def _flag_default(dest: str) -> Any:
    """The LiveConfig or DriftConfig default behind the flag ``dest`` (for ``--help``)."""
    from sim_bench.drift import DriftConfig
    from sim_bench.live import LiveConfig

    for model, flags in ((LiveConfig, _LIVE_FLAGS), (DriftConfig, _DRIFT_FLAGS)):
        for field, flag_dest in flags.items():
            if flag_dest == dest:
                return model.model_fields[field].default
    raise KeyError(dest)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``serve`` subcommand and its flags to ``subparsers``."""
    from service.clitools import lazy_defaults_formatter
    from sim_bench.arguments import add_scenario_overrides

    model_dests = frozenset({*_LIVE_FLAGS.values(), *_DRIFT_FLAGS.values()})
    p = subparsers.add_parser(
        "serve",
        formatter_class=lazy_defaults_formatter(_flag_default, model_dests),
        help="run the live simulated bench: publish frames, apply the daemon's offsets",
        description=(
            "Publish simulated TRICK frames in real time while the sodium layer drifts, apply "
            "the focus offsets the daemon publishes, and log the true residual focus. The "
            "camera is the scenario's, with generate's overrides (--magnitude, --sampling, "
            "--diversity-range-nm), so that a model retrained on such data can be run live."
        ),
    )
    p.add_argument("--scenario", default="S4", help="scenario S1-S8 (default S4)")
    add_scenario_overrides(p, sodium=False)
    # The defaults of --rate, the drift flags, --time-compression, --background-frames and
    # --startup-delay-s are LiveConfig's and DriftConfig's: None here, so that only the flags
    # given override them; the help reads them from the models only when it is printed, so
    # that a plain parse imports neither zmq nor the simulator.
    p.add_argument(
        "--rate", type=float, default=None, help="frames per second (default %(default)s)"
    )
    p.add_argument(
        "--frames-endpoint", default=DEFAULT_FRAME_ENDPOINT, help="PUB bind (default %(default)s)"
    )
    p.add_argument(
        "--offsets-endpoint",
        default=DEFAULT_PUB_ENDPOINT,
        help="daemon PUB endpoint to take focus.offset from ('none': no feedback; "
        "default %(default)s)",
    )
    p.add_argument(
        "--control-endpoint",
        default=DEFAULT_BENCH_CONTROL_ENDPOINT,
        help="bench control REP bind ('none': no control socket; default %(default)s)",
    )
    p.add_argument(
        "--drift",
        choices=("constant", "ramp", "random-walk", "profile"),
        default=None,
        help="sodium drift model (default %(default)s)",
    )
    p.add_argument(
        "--drift-start-km",
        type=float,
        default=None,
        help="altitude at start, km (default %(default)s)",
    )
    p.add_argument(
        "--drift-rate-km-per-hour",
        type=float,
        default=None,
        help="ramp rate, km/h (default %(default)s)",
    )
    p.add_argument(
        "--drift-sigma-km-per-sqrt-hour",
        type=float,
        default=None,
        help="random-walk diffusion, km/sqrt(h) (default %(default)s)",
    )
    p.add_argument(
        "--drift-restore-hours",
        type=float,
        default=None,
        help="random walk: restoring time constant, h (default: free walk)",
    )
    p.add_argument("--profile", default=None, help="CSV time_s,altitude_km or time_s,focus_nm")
    p.add_argument(
        "--time-compression",
        type=float,
        default=None,
        help="drift clock / wall clock, e.g. 60 shows an hour of drift in a minute "
        "(default %(default)s)",
    )
    p.add_argument(
        "--background-every-s",
        type=float,
        default=None,
        help="publish a burst of background frames this often, s (default: only on request)",
    )
    p.add_argument(
        "--background-frames",
        type=int,
        default=None,
        help="frames per background burst (default %(default)s)",
    )
    p.add_argument(
        "--truth-log",
        default=None,
        help="CSV of the true residual focus (replaced only once the sockets are bound)",
    )
    p.add_argument("--seed", type=int, default=None, help="random seed >= 0 (default: fresh)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many s")
    p.add_argument(
        "--startup-delay-s",
        type=float,
        default=None,
        help="wait after binding before the first frame, for subscribers to join "
        "(default %(default)s)",
    )
    p.set_defaults(func=_run)


def _none(endpoint: str) -> str | None:
    return None if endpoint.lower() == "none" else endpoint


def _check_truth_log(text: str) -> Path:
    """The ``--truth-log`` path, checked to be writable without touching an existing file.

    Raises ``UserError`` naming the flag. The file itself is opened (and an
    old one truncated) only once the bench's sockets are bound, so that a
    start that fails leaves an old log as it was.
    """
    import os

    from service.clitools import UserError
    from service.paths import output_file_problem

    path = Path(text)
    problem = output_file_problem(path)
    if problem is not None:
        raise UserError(f"--truth-log {path}: {problem}")
    if path.exists():
        try:
            # the log is opened in place ("w"), not renamed: the file itself must take
            # writes; opened without O_TRUNC, this proves it and changes nothing
            os.close(os.open(path, os.O_WRONLY))
        except OSError as exc:
            raise UserError(f"--truth-log {path}: cannot write ({exc.strerror})") from None
    return path


def _check_seed(seed: int | None) -> None:
    from service.clitools import UserError

    # numpy's SeedSequence takes only non-negative entropy
    if seed is not None and seed < 0:
        raise UserError(f"--seed: must be >= 0, got {seed}")


def _given(args: argparse.Namespace, dests: dict[str, str]) -> dict[str, object]:
    """``{field: args.<dest>}`` of the flags given (not None): the model keeps its defaults."""
    return {
        field: getattr(args, dest)
        for field, dest in dests.items()
        if getattr(args, dest) is not None
    }


def _configs(args: argparse.Namespace) -> tuple[LiveConfig, DriftConfig]:
    """The bench's and the drift's configurations; ``UserError`` naming the flag."""
    from pydantic import ValidationError

    from service.clitools import UserError, validation_message
    from sim_bench.drift import DriftConfig
    from sim_bench.live import LiveConfig

    flags = {
        "rate_hz": "--rate",
        "time_compression": "--time-compression",
        "background_every_s": "--background-every-s",
        "background_frames": "--background-frames",
        "duration_s": "--duration-s",
        "startup_delay_s": "--startup-delay-s",
        "start_km": "--drift-start-km",
        "rate_km_per_hour": "--drift-rate-km-per-hour",
        "sigma_km_per_sqrt_hour": "--drift-sigma-km-per-sqrt-hour",
        "restore_hours": "--drift-restore-hours",
        "profile": "--profile",
        **ENDPOINT_FLAGS,
    }
    try:
        config = LiveConfig.model_validate(
            {
                "frames_endpoint": args.frames_endpoint,
                "offsets_endpoint": _none(args.offsets_endpoint),
                "control_endpoint": _none(args.control_endpoint),
                "background_every_s": args.background_every_s,
                "duration_s": args.duration_s,
                **_given(args, _LIVE_FLAGS),
            }
        )
        drift_config = DriftConfig.model_validate(
            {
                "restore_hours": args.drift_restore_hours,
                "profile": None if args.profile is None else Path(args.profile),
                **_given(args, _DRIFT_FLAGS),
            }
        )
    except ValidationError as exc:
        raise UserError(validation_message(exc, flags, default="--drift")) from None
    return config, drift_config


def _open_truth_log(path: Path) -> tuple[IO[str], TruthLog]:
    """Open (truncate) the truth log and write its header; ``UserError`` if it cannot."""
    from service.clitools import UserError
    from sim_bench.truthlog import TruthLog

    f = None
    try:
        f = path.open("w", newline="")
        return f, TruthLog(f)
    except OSError as exc:
        if f is not None:
            f.close()
        raise UserError(f"--truth-log {path}: cannot write ({exc.strerror})") from None


def _run(args: argparse.Namespace) -> int:
    import logging

    import numpy as np
    import zmq

    from service.clitools import UserError, stop_on_signals
    from sim_bench.drift import make_drift
    from sim_bench.live import LiveBench
    from sim_bench.live_sockets import EndpointError, open_sockets

    config, drift_config = _configs(args)
    _check_seed(args.seed)
    truth_path = None if args.truth_log is None else _check_truth_log(args.truth_log)

    seeds = np.random.SeedSequence(args.seed)
    drift_seed, stream_seed = seeds.spawn(2)
    try:
        drift = make_drift(drift_config, rng=np.random.default_rng(drift_seed))
    except ValueError as exc:
        raise UserError(f"--profile: {exc}") from None

    from sim_bench.arguments import scenario_from_args
    from sim_bench.planning import DatasetError
    from sim_bench.stream import ExposureStream

    try:
        scen = scenario_from_args(args)
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    stream = ExposureStream(config=scen, rng=np.random.default_rng(stream_seed))

    ctx = zmq.Context()
    try:
        sockets = open_sockets(ctx, config)
    except EndpointError as exc:
        ctx.term()
        raise UserError(f"{ENDPOINT_FLAGS[exc.field]} {exc}") from None

    # Only now, with every socket bound, may an old truth log be replaced.
    truth_file, truth = None, None
    try:
        if truth_path is not None:
            truth_file, truth = _open_truth_log(truth_path)
        # after the checks above, so that bad input gets its one line and nothing else
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        cam = scen.camera
        logging.getLogger("sim_bench.live").info(
            "camera of %s: %s = %.2f, %.4f arcsec/px, %d px frames, diversity %.1f nm RMS%s",
            scen.name,
            cam.band,
            cam.magnitude,
            cam.pixel_arcsec,
            cam.frame_shape[1],
            stream.diversity_nm,
            "" if scen.diversity_range_nm is None else " (drawn from --diversity-range-nm)",
        )
        bench = LiveBench(config=config, stream=stream, drift=drift, sockets=sockets, truth=truth)
        bench.run(stop_on_signals())
    finally:
        sockets.close()
        ctx.term()
        if truth_file is not None:
            truth_file.close()
    return 0
