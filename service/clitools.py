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
import copy
import importlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Final, NoReturn

if TYPE_CHECKING:
    from pydantic import ValidationError

EXIT_USAGE: Final = 2


class UserError(Exception):
    """Bad input from the user: reported as one line, exit code 2."""


def error_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message, or its type's name if it has none.

    For errors of third-party code (onnxruntime, numpy, zipfile) quoted in one
    of our one-line messages.
    """
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def validation_message(
    exc: ValidationError, flags: Mapping[str, str], default: str | None = None
) -> str:
    """``FLAG: message`` of a pydantic error's first item, its field named by its flag.

    Parameters
    ----------
    exc
        The error of validating a configuration built from flags.
    flags
        Field name -> flag (``"batch_size"`` -> ``"--batch-size"``).
    default
        What to name when the field is not in ``flags`` or the error is the
        model's own check, which has no field. None: the field spelt as a flag
        (``frames_per_file`` -> ``--frames-per-file``).
    """
    err = exc.errors()[0]
    field = str(err["loc"][0]) if err["loc"] else ""
    if default is None:
        default = "--" + field.replace("_", "-") if field else "configuration"
    msg = str(err["msg"]).removeprefix("Value error, ")
    return f"{flags.get(field, default)}: {msg}"


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, exit code 2.

    argparse prints the whole usage block before a bad value, a missing
    option or an unknown command; the project's own checks give one line
    naming the parameter, and argparse's errors now read the same way.
    Subparsers inherit the class (``add_subparsers`` uses the parser's type).
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(prog: str, description: str, modules: Sequence[str]) -> argparse.ArgumentParser:
    """The top-level parser, with one subcommand per module in ``modules``."""
    parser = OneLineParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


# onnxruntime (1.32) writes a device id and a growing queue of telemetry events
# under $HOME/.cache/Microsoft at import unless this is set; under systemd $HOME
# is the state directory, and the unit's IPAddressDeny keeps the queue from
# ever draining.
ORT_TELEMETRY_ENV: Final = "ORT_DISABLE_TELEMETRY"


def quiet_onnxruntime() -> None:
    """Turn onnxruntime's telemetry off before anything imports it.

    An operator's explicit setting of the variable wins.
    """
    os.environ.setdefault(ORT_TELEMETRY_ENV, "1")


def run_cli(
    prog: str, description: str, modules: Sequence[str], argv: Sequence[str] | None = None
) -> int:
    """Parse ``argv``, run the chosen subcommand, and map errors to exit codes."""
    quiet_onnxruntime()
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


def lazy_defaults_formatter(
    default_of: Callable[[str], Any], dests: frozenset[str]
) -> type[argparse.HelpFormatter]:
    """A help formatter whose ``%(default)s`` of the flags ``dests`` is ``default_of(dest)``.

    Such a flag defaults to None, so that a flag not given leaves the field
    it sets at its configuration's default, the one source of it; the help
    looks that default up only when it is printed (a configuration may
    import torch, zmq or the simulator, which a plain parse must not wait
    for). Floats print as ``%g``, an enum as its value, tuples as their items.
    """

    class Formatter(argparse.HelpFormatter):
        def _expand_help(self, action: argparse.Action) -> str:
            if action.dest in dests:
                default = default_of(action.dest)
                items = default if isinstance(default, tuple) else (default,)
                action = copy.copy(action)
                action.default = " ".join(
                    f"{v:g}" if isinstance(v, float) else str(getattr(v, "value", v)) for v in items
                )
            return super()._expand_help(action)

    return Formatter
