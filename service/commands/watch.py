"""``focusloop watch``: a live terminal view of the focus loop."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.protocol import DEFAULT_CONTROL_ENDPOINT, DEFAULT_PUB_ENDPOINT

if TYPE_CHECKING:
    import zmq

    from service.client import ControlClient
    from service.watch import WatchState


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``watch``."""
    p = subparsers.add_parser(
        "watch",
        help="live terminal view of estimates, offset, state, rates and guards",
        description=(
            "Subscribe to the daemon's focus.estimate and focus.offset messages and show them "
            "live; poll the control channel for the daemon's status. With --plot, write the "
            "time series (estimates and offset) as a PNG on exit; if that fails, the series "
            "is kept as CSV in the temporary directory."
        ),
    )
    p.add_argument(
        "--endpoint", default=DEFAULT_PUB_ENDPOINT, help="daemon PUB endpoint (%(default)s)"
    )
    p.add_argument(
        "--control-endpoint",
        default=DEFAULT_CONTROL_ENDPOINT,
        help="daemon control endpoint for status ('none': do not poll) (%(default)s)",
    )
    p.add_argument("--plot", default=None, help="PNG file to write on exit")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many s")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import time

    import zmq
    from rich.console import Console
    from rich.live import Live

    from service.clitools import UserError, stop_on_signals
    from service.protocol import ProtocolError, decode_published
    from service.watch import WatchState, render

    if args.duration_s is not None and not args.duration_s > 0:
        raise UserError(f"--duration-s: must be > 0, got {args.duration_s}")
    # everything that can be wrong with the arguments is found before the session,
    # not after it, when its time series would be lost
    plot_path = _check_plot(args.plot)
    poll_status = args.control_endpoint.lower() != "none"
    _check_endpoint("--endpoint", args.endpoint)
    if poll_status:
        _check_endpoint("--control-endpoint", args.control_endpoint)

    ctx = zmq.Context()
    client = None
    try:
        sub = _subscribe(ctx, args.endpoint)
        if poll_status:
            client = _control_client(ctx, args.control_endpoint)
        stop = stop_on_signals()
        state = WatchState()
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        next_status = time.monotonic()
        console = Console()
        with Live(render(state), console=console, refresh_per_second=4, transient=False) as live:
            while not stop.is_set():
                now_m = time.monotonic()
                if t_end is not None and now_m >= t_end:
                    break
                if client is not None and now_m >= next_status:
                    try:
                        state.status = client.status()
                        state.status_error = None
                    except (TimeoutError, RuntimeError, ProtocolError, zmq.ZMQError) as exc:
                        state.status, state.status_error = None, str(exc)
                    next_status = now_m + 1.0
                if sub.poll(250):
                    while sub.poll(0):
                        try:
                            state.update(decode_published(sub.recv_multipart()), time.time())
                        except ProtocolError:
                            continue
                live.update(render(state))
    finally:
        if client is not None:
            client.close()
        # destroy, not term: a socket left open by a failed start must not block the exit
        ctx.destroy(linger=0)
    if plot_path is not None:
        _save_plot(state, plot_path)
        console.print(f"wrote {plot_path}")
    return 0


def _check_plot(value: str | None) -> Path | None:
    """The ``--plot`` path, checked for a writable location and a known image format."""
    if value is None:
        return None
    from matplotlib.backend_bases import FigureCanvasBase

    from service.clitools import UserError
    from service.paths import output_file_problem

    path = Path(value)
    problem = output_file_problem(path)
    if problem is not None:
        raise UserError(f"--plot: {problem}")
    formats = FigureCanvasBase.get_supported_filetypes()
    if path.suffix.lstrip(".").lower() not in formats:
        raise UserError(
            f"--plot: {path.name} does not end in an image format matplotlib writes "
            f"({', '.join('.' + f for f in sorted(formats))})"
        )
    return path


def _check_endpoint(flag: str, endpoint: str) -> None:
    """The daemon configuration's endpoint check, reported against ``flag``."""
    from service.clitools import UserError
    from service.config import check_endpoint

    try:
        check_endpoint(endpoint)
    except ValueError as exc:
        raise UserError(f"{flag}: {exc}") from None


def _subscribe(ctx: zmq.Context[Any], endpoint: str) -> zmq.Socket[Any]:
    """A SUB socket on the daemon's estimates and offsets (closed by ``ctx.destroy``)."""
    import zmq

    from service.clitools import UserError
    from service.protocol import TOPIC_ESTIMATE, TOPIC_OFFSET

    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for topic in (TOPIC_ESTIMATE, TOPIC_OFFSET):
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    try:
        sub.connect(endpoint)
    except zmq.ZMQError as exc:
        raise UserError(f"--endpoint: cannot connect {endpoint} ({exc})") from None
    return sub


def _control_client(ctx: zmq.Context[Any], endpoint: str) -> ControlClient:
    """A connected control client for the status polls."""
    import zmq

    from service.client import ControlClient, ControlClientConfig
    from service.clitools import UserError

    client = ControlClient(ControlClientConfig(endpoint=endpoint, timeout_s=0.5), context=ctx)
    try:
        client.connect()
    except zmq.ZMQError as exc:
        raise UserError(f"--control-endpoint: cannot connect {endpoint} ({exc})") from None
    return client


def _save_plot(state: WatchState, path: Path) -> None:
    """Write the plot; if that fails after all, keep the time series as CSV and say where."""
    from service.clitools import UserError
    from service.watch import plot, save_series

    try:
        plot(state, path)
    except Exception as exc:  # the session is over: whatever matplotlib raises, keep the data
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        try:
            kept = f"the time series is in {save_series(state)}"
        except OSError as err:
            kept = f"the time series could not be saved either ({err.strerror or err})"
        first = reason.strip().splitlines()[0] if reason.strip() else type(exc).__name__
        raise UserError(f"--plot: cannot write {path} ({first}); {kept}") from None
