"""``focusloop watch``: a live terminal view of the focus loop."""

from __future__ import annotations

import argparse

from service.protocol import DEFAULT_CONTROL_ENDPOINT, DEFAULT_PUB_ENDPOINT


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "watch",
        help="live terminal view of estimates, offset, state, rates and guards",
        description=(
            "Subscribe to the daemon's focus.estimate and focus.offset messages and show them "
            "live; poll the control channel for the daemon's status. With --plot, write the "
            "time series (estimates and offset) as a PNG on exit."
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
    from pathlib import Path

    import zmq
    from rich.console import Console
    from rich.live import Live

    from service.client import ControlClient, ControlClientConfig
    from service.clitools import UserError, stop_on_signals
    from service.protocol import TOPIC_ESTIMATE, TOPIC_OFFSET, ProtocolError, decode_published
    from service.watch import WatchState, plot, render

    if args.duration_s is not None and not args.duration_s > 0:
        raise UserError(f"--duration-s: must be > 0, got {args.duration_s}")
    plot_path = None if args.plot is None else Path(args.plot)
    if plot_path is not None and not plot_path.parent.is_dir():
        raise UserError(f"--plot: directory {plot_path.parent} does not exist")

    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for topic in (TOPIC_ESTIMATE, TOPIC_OFFSET):
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    try:
        sub.connect(args.endpoint)
    except zmq.ZMQError as exc:
        sub.close(0)
        ctx.term()
        raise UserError(f"--endpoint: cannot connect {args.endpoint} ({exc})") from None
    client = None
    if args.control_endpoint.lower() != "none":
        client = ControlClient(
            ControlClientConfig(endpoint=args.control_endpoint, timeout_s=0.5), context=ctx
        )

    stop = stop_on_signals()
    state = WatchState()
    t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
    next_status = time.monotonic()
    console = Console()
    try:
        with Live(render(state), console=console, refresh_per_second=4, transient=False) as live:
            while not stop.is_set():
                now_m = time.monotonic()
                if t_end is not None and now_m >= t_end:
                    break
                if client is not None and now_m >= next_status:
                    try:
                        state.status = client.status()
                        state.status_error = None
                    except (TimeoutError, RuntimeError, ProtocolError) as exc:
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
        sub.close(0)
        ctx.term()
    if plot_path is not None:
        plot(state, plot_path)
        console.print(f"wrote {plot_path}")
    return 0
