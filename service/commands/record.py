"""``focusloop record``: write the frames on the wire to FITS files for later replay."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from pathlib import Path

from service.protocol import DEFAULT_FRAME_ENDPOINT


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``record``."""
    p = subparsers.add_parser(
        "record",
        help="record frames from the wire into FITS files (replay with sim-bench replay)",
        description=(
            "Subscribe to trick.frame and write the frames as FITS cubes (docs/fits-layout.md), "
            "objects and backgrounds in separate files, each with a FRAMES table (SEQ, TIME, "
            "FOCUSNM where known). Ctrl-C writes the partial files and stops."
        ),
    )
    p.add_argument(
        "--out", required=True, help="output directory (created with the first file if missing)"
    )
    p.add_argument(
        "--endpoint", default=DEFAULT_FRAME_ENDPOINT, help="frames PUB to connect to (%(default)s)"
    )
    p.add_argument("--frames-per-file", type=int, default=100, help="frames per cube (100)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many s")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import sys
    import time

    import zmq
    from pydantic import ValidationError

    from service.clitools import UserError, stop_on_signals, validation_message
    from service.config import EndpointsConfig, check_endpoint
    from service.paths import output_dir_problem
    from service.protocol import TOPIC_FRAME, ProtocolError, decode_frame, peek_frame_identity
    from service.record import RecordConfig, Recorder

    if args.duration_s is not None and not args.duration_s > 0:
        raise UserError(f"--duration-s: must be > 0, got {args.duration_s}")
    out = Path(args.out)
    problem = output_dir_problem(out)
    if problem is not None:
        raise UserError(f"--out: {problem}")
    try:
        check_endpoint(args.endpoint)
    except ValueError as exc:
        raise UserError(f"--endpoint: {exc}") from None
    prefix = "rec" + time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    try:
        config = RecordConfig(
            out_dir=out,
            frames_per_file=args.frames_per_file,
            max_frames=args.max_frames,
            prefix=prefix,
        )
    except ValidationError as exc:
        raise UserError(validation_message(exc, {})) from None
    # the Recorder creates the directory with its first file: a failed start leaves nothing
    recorder = Recorder(config)

    ctx = zmq.Context()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, EndpointsConfig().rcvhwm)  # the daemon's frame SUB's
    sock.setsockopt(zmq.SUBSCRIBE, TOPIC_FRAME)
    try:
        sock.connect(args.endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        ctx.term()
        raise UserError(f"--endpoint: cannot connect {args.endpoint} ({exc})") from None

    stop = stop_on_signals()
    invalid: dict[str, int] = {}
    t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
    next_report = time.monotonic() + 5.0
    print(f"recording {args.endpoint} to {out} (Ctrl-C to stop)", file=sys.stderr)
    try:
        while not stop.is_set() and not recorder.done:
            if t_end is not None and time.monotonic() >= t_end:
                break
            if time.monotonic() >= next_report:
                print(
                    f"  {recorder.frames} frames, {len(recorder.files)} files, "
                    f"{recorder.lost} lost",
                    file=sys.stderr,
                )
                next_report += 5.0
            if not sock.poll(200):
                continue
            parts = sock.recv_multipart()
            try:
                header, pixels = decode_frame(parts)
            except ProtocolError as exc:
                invalid[exc.reason] = invalid.get(exc.reason, 0) + 1
                identity = peek_frame_identity(parts)  # its seq, if the header has one
                if identity is not None:
                    recorder.seen(identity[0])
                continue
            with _write_errors(out):
                recorder.add(header, pixels)
    finally:
        try:
            with _write_errors(out):
                recorder.flush()  # the partial cubes
        finally:
            sock.close(0)
            ctx.term()
    rejected = ", ".join(f"{k}: {v}" for k, v in sorted(invalid.items())) or "none"
    print(
        f"recorded {recorder.frames} frames in {len(recorder.files)} files to {out} "
        f"({recorder.lost} lost by seq gaps; invalid: {rejected})",
        file=sys.stderr,
    )
    return 0


@contextlib.contextmanager
def _write_errors(out: Path) -> Iterator[None]:
    """Writing a cube fails in one line naming ``--out``; the files already written stay."""
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError

    try:
        yield
    except FitsLayoutError as exc:
        raise UserError(f"--out: {exc}") from None
    except OSError as exc:  # e.g. the disk filled up
        raise UserError(f"--out: cannot write in {out} ({exc.strerror or exc})") from None
