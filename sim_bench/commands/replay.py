"""``sim-bench replay DIR``: publish a FITS directory as TRICK frames."""

from __future__ import annotations

import argparse
from typing import Any

from service.protocol import DEFAULT_FRAME_ENDPOINT

# ReplayConfig field -> argparse dest of the flags whose defaults are its own
_REPLAY_FLAGS = {"rate_hz": "rate", "startup_delay_s": "startup_delay_s"}


def _flag_default(dest: str) -> Any:
    """The ReplayConfig default behind the flag ``dest`` (for ``--help``)."""
    from sim_bench.replay import ReplayConfig

    field = next(f for f, d in _REPLAY_FLAGS.items() if d == dest)
    return ReplayConfig.model_fields[field].default


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``replay`` subcommand and its flags to ``subparsers``."""
    from service.clitools import lazy_defaults_formatter

    p = subparsers.add_parser(
        "replay",
        formatter_class=lazy_defaults_formatter(_flag_default, frozenset(_REPLAY_FLAGS.values())),
        help="publish a FITS directory (ramp, recording, data set) as frames",
        description=(
            "Publish the frames of a FITS directory (docs/fits-layout.md) on a ZeroMQ PUB socket: "
            "background files first, then object files in sorted name order. Waits "
            "--startup-delay-s after binding so that subscribers can connect (slow joiner)."
        ),
    )
    p.add_argument("directory", help="directory of FITS files")
    # --rate's and --startup-delay-s's defaults are ReplayConfig's (None: not given), read
    # when the help is printed, so that a plain parse does not import zmq
    p.add_argument(
        "--rate", type=float, default=None, help="frames per second (default %(default)s)"
    )
    p.add_argument("--loop", action="store_true", help="repeat until stopped")
    p.add_argument(
        "--endpoint", default=DEFAULT_FRAME_ENDPOINT, help="PUB endpoint to bind (%(default)s)"
    )
    p.add_argument(
        "--startup-delay-s",
        type=float,
        default=None,
        help="wait after binding before the first frame, s (default %(default)s)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import logging
    import sys
    from pathlib import Path

    import zmq
    from pydantic import ValidationError
    from tqdm import tqdm

    from service.clitools import UserError, stop_on_signals, validation_message
    from service.endpoints import bind
    from service.fitsfiles import FitsLayoutError
    from service.manifests import unfinished_manifest
    from service.outgoing import directory_frames
    from sim_bench.replay import ReplayConfig, replay

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        given = {"rate_hz": args.rate, "startup_delay_s": args.startup_delay_s}
        config = ReplayConfig(
            loop=args.loop,
            endpoint=args.endpoint,
            **{k: v for k, v in given.items() if v is not None},
        )
    except ValidationError as exc:
        raise UserError(validation_message(exc, {"rate_hz": "--rate"})) from None
    directory = Path(args.directory)
    if not directory.is_dir():
        raise UserError(f"DIR: {directory} is not a directory")
    try:
        frames = directory_frames(directory)
    except FitsLayoutError as exc:
        raise UserError(str(exc)) from None
    if not frames:
        raise UserError(f"DIR: {directory} holds no FITS frames")
    unfinished = unfinished_manifest(directory)
    if unfinished is not None:
        # every file present is whole: replaying them is fine, but say it is a part
        print(
            f"sim-bench: warning: {directory}: {unfinished.name} says the run that wrote it "
            "was interrupted (complete: false); replaying the files present",
            file=sys.stderr,
        )

    ctx = zmq.Context()
    sock = ctx.socket(zmq.PUB)
    sock.setsockopt(zmq.LINGER, 1000)
    sock.setsockopt(zmq.SNDHWM, 100_000)
    try:
        bind(sock, config.endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        ctx.term()
        raise UserError(f"--endpoint: cannot bind {config.endpoint} ({exc})") from None

    stop = stop_on_signals()
    bar = tqdm(
        total=None if config.loop else len(frames),
        unit="frame",
        desc=f"replay {directory.name}",
        file=sys.stderr,
    )
    try:
        n = replay(
            frames,
            config=config,
            send=sock.send_multipart,
            stop=stop,
            progress=lambda _n: bar.update(1),
        )
    finally:
        bar.close()
        sock.close()
        ctx.term()
    print(f"published {n} frames from {directory}", file=sys.stderr)
    return 0
