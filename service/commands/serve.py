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
    import signal
    import sys

    from service.clitools import UserError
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
    stop = {"requested": False}

    def _on_signal(signum: int, _frame: object) -> None:
        # only set a flag: the main loop notices it within one poll interval
        stop["requested"] = True

    # installed once start-up succeeded: a signal during start-up simply ends the
    # process (nothing is persisted yet), and a failed start leaves handlers alone
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    try:
        return daemon.run(lambda: stop["requested"])
    finally:
        cleanup()
