"""Shared command-line plumbing for ``sim-bench``, ``model-export`` and ``focusloop``.

Each subcommand lives in its own module that exposes ``register(subparsers)``;
the module's ``register`` adds its parser and sets ``func`` (a callable
taking the parsed namespace and returning an exit code). Heavy imports happen
inside ``func``, never at import time, so ``--help`` is instant.

Errors that users can cause raise :class:`UserError`; the dispatcher prints
them as one line, ``PROG: error: MESSAGE``, and exits with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Final

EXIT_USAGE: Final = 2


class UserError(Exception):
    """Bad input from the user: reported as one line, exit code 2."""


def build_parser(prog: str, description: str, modules: Sequence[str]) -> argparse.ArgumentParser:
    """The top-level parser, with one subcommand per module in ``modules``."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def run_cli(
    prog: str, description: str, modules: Sequence[str], argv: Sequence[str] | None = None
) -> int:
    """Parse ``argv``, run the chosen subcommand, and map errors to exit codes."""
    parser = build_parser(prog, description, modules)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader (e.g. `| head`) went away: not an error of ours
        sys.stderr.close()
        return 0


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, for the main loop of a long-running command.

    Installs the handlers (call it from the main thread, in the command's
    ``func``, never at import time), so Ctrl-C and ``systemctl stop`` end the
    loop cleanly instead of raising inside it.
    """
    stop = threading.Event()

    def _stop(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    return stop
