"""``sim-bench serve``: the live simulated bench (TRICK frames in real time)."""

from __future__ import annotations

import argparse

from service.protocol import DEFAULT_FRAME_ENDPOINT, DEFAULT_PUB_ENDPOINT

DEFAULT_CONTROL = "tcp://127.0.0.1:5558"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the live simulated bench: publish frames, apply the daemon's offsets",
        description=(
            "Publish simulated TRICK frames in real time while the sodium layer drifts, apply "
            "the focus offsets the daemon publishes, and log the true residual focus."
        ),
    )
    p.add_argument("--scenario", default="S4", help="scenario S1-S8 (default S4)")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second (default 10)")
    p.add_argument("--frames-endpoint", default=DEFAULT_FRAME_ENDPOINT, help="PUB bind")
    p.add_argument(
        "--offsets-endpoint",
        default=DEFAULT_PUB_ENDPOINT,
        help="daemon PUB endpoint to take focus.offset from ('none': no feedback)",
    )
    p.add_argument(
        "--control-endpoint",
        default=DEFAULT_CONTROL,
        help="bench control REP bind ('none': no control socket)",
    )
    p.add_argument(
        "--drift",
        choices=("constant", "ramp", "random-walk", "profile"),
        default="ramp",
        help="sodium drift model (default ramp)",
    )
    p.add_argument("--drift-start-km", type=float, default=90.0, help="altitude at start, km")
    p.add_argument(
        "--drift-rate-km-per-hour", type=float, default=0.5, help="ramp rate, km/h (default 0.5)"
    )
    p.add_argument(
        "--drift-sigma-km-per-sqrt-hour",
        type=float,
        default=0.5,
        help="random-walk diffusion, km/sqrt(h) (default 0.5)",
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
        default=1.0,
        help="drift clock / wall clock, e.g. 60 shows an hour of drift in a minute",
    )
    p.add_argument(
        "--background-every-s",
        type=float,
        default=None,
        help="publish a burst of background frames this often, s (default: only on request)",
    )
    p.add_argument("--background-frames", type=int, default=20, help="frames per background burst")
    p.add_argument("--truth-log", default=None, help="CSV of the true residual focus")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: fresh)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many s")
    p.add_argument(
        "--startup-delay-s",
        type=float,
        default=1.0,
        help="wait after binding before the first frame, for subscribers to join (default 1)",
    )
    p.set_defaults(func=_run)


def _none(endpoint: str) -> str | None:
    return None if endpoint.lower() == "none" else endpoint


def _run(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    import numpy as np
    import zmq
    from pydantic import ValidationError

    from service.clitools import UserError, stop_on_signals
    from sim_bench.drift import DriftConfig, make_drift
    from sim_bench.live import LiveBench, LiveConfig, TruthLog, open_sockets

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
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
    }
    try:
        config = LiveConfig(
            rate_hz=args.rate,
            frames_endpoint=args.frames_endpoint,
            offsets_endpoint=_none(args.offsets_endpoint),
            control_endpoint=_none(args.control_endpoint),
            time_compression=args.time_compression,
            background_every_s=args.background_every_s,
            background_frames=args.background_frames,
            duration_s=args.duration_s,
            startup_delay_s=args.startup_delay_s,
        )
        drift_config = DriftConfig(
            kind=args.drift,
            start_km=args.drift_start_km,
            rate_km_per_hour=args.drift_rate_km_per_hour,
            sigma_km_per_sqrt_hour=args.drift_sigma_km_per_sqrt_hour,
            restore_hours=args.drift_restore_hours,
            profile=None if args.profile is None else Path(args.profile),
        )
    except ValidationError as exc:
        err = exc.errors()[0]
        name = str(err["loc"][0]) if err["loc"] else "--drift"
        raise UserError(f"{flags.get(name, '--drift')}: {err['msg']}") from None

    seeds = np.random.SeedSequence(args.seed)
    drift_seed, stream_seed = seeds.spawn(2)
    try:
        drift = make_drift(drift_config, rng=np.random.default_rng(drift_seed))
    except ValueError as exc:
        raise UserError(f"--profile: {exc}") from None

    from sim_bench.scenarios import scenario
    from sim_bench.stream import ExposureStream

    try:
        scen = scenario(args.scenario)
    except (KeyError, ValueError) as exc:
        raise UserError(f"--scenario: {exc}") from None
    stream = ExposureStream(config=scen, rng=np.random.default_rng(stream_seed))

    truth_file = None
    if args.truth_log is not None:
        truth_path = Path(args.truth_log)
        if not truth_path.parent.is_dir():
            raise UserError(f"--truth-log: directory {truth_path.parent} does not exist")
        truth_file = truth_path.open("w", newline="")

    ctx = zmq.Context()
    try:
        sockets = open_sockets(ctx, config)
    except zmq.ZMQError as exc:
        ctx.term()
        if truth_file is not None:
            truth_file.close()
        raise UserError(f"endpoint: cannot bind or connect ({exc})") from None

    stop = stop_on_signals()
    try:
        bench = LiveBench(
            config=config,
            stream=stream,
            drift=drift,
            sockets=sockets,
            truth=None if truth_file is None else TruthLog(truth_file),
        )
        bench.run(stop)
    finally:
        sockets.close()
        ctx.term()
        if truth_file is not None:
            truth_file.close()
    return 0
