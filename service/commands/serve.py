"""``focusloop serve --config FILE``: run the focus-loop daemon (under systemd or by hand).

Exit codes: 0 after a clean stop (SIGTERM or SIGINT), 2 for a configuration,
model, background, endpoint or metrics problem at start (one line on stderr).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``serve``."""
    p = subparsers.add_parser(
        "serve",
        help="run the focus-loop daemon",
        description="Run the focus-loop daemon: frames in, focus estimates and offsets out. "
        "Settings come from the TOML file and FOCUSLOOP_<SECTION>__<KEY> environment "
        "variables (which override the file).",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML configuration file")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import os
    import sys

    from service.clitools import UserError, stop_on_signals
    from service.config import ConfigError, load_config
    from service.daemon import DaemonStartError
    from service.startup import start

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    try:
        daemon, cleanup = start(cfg, environ=os.environ, stdout=sys.stdout)
    except DaemonStartError as exc:
        raise UserError(str(exc)) from None
    # installed once start-up succeeded: a signal during start-up simply ends the
    # process (nothing is persisted yet), and a failed start leaves handlers alone;
    # the handlers only set the event, which the main loop sees within one poll
    stop = stop_on_signals()
    try:
        return daemon.run(stop.is_set)
    finally:
        cleanup()
