"""SIGTERM as Ctrl-C, for the long commands whose workers must not outlive them.

Python's default action for SIGTERM kills the process at once: no
``finally`` runs, so the spawned workers of a ``with Executor`` block
(:mod:`sim_bench.execution`) are never stopped and run on, orphaned.
Turned into ``KeyboardInterrupt``, SIGTERM takes Ctrl-C's path instead: the
block terminates its workers, the files written so far stay complete (a
rerun resumes) and the command line says ``interrupted`` (exit code 130).

Standard library only: ``sim-bench`` installs it before parsing, and its
``--help`` stays instant.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Raise ``KeyboardInterrupt`` in the main thread on SIGTERM while the block runs.

    So ``kill PID``, ``systemctl stop`` or a batch scheduler's timeout end a
    run the way Ctrl-C does. A command that handles SIGTERM itself (``serve``,
    ``replay``: :func:`service.clitools.stop_on_signals`) sets its own handler
    inside the block, which then wins. Outside the main thread (handlers can
    only be set there), or where SIGTERM is ignored (the caller asked for
    that), nothing changes. The previous handler is restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous == signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        # None: a handler set outside Python, which cannot be put back; the default
        # action is the nearest
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
