"""Process control of long sim-bench runs: pool shutdown, SIGTERM handler, child stop order.

Gaps found by the 2026-12-15 mutation audit of sim_bench (round 1): finding 10 (E3, an interrupted
``Executor`` must terminate its running task, not wait for it), finding 11 (I1, I3,
``sigterm_as_interrupt`` puts back a custom handler and is a no-op off the main
thread) and the low finding C1 (``Children`` stops the last-started child first).
"""

from __future__ import annotations

import functools
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType

import pytest

from sim_bench.children import Children
from sim_bench.execution import TERMINATE_WAIT_S, ExecutionConfig, Executor
from sim_bench.interrupts import sigterm_as_interrupt


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is not)."""
    try:
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


def _kill(pids: list[int]) -> None:
    for pid in pids:  # only this test's own worker, by pid
        if _running(pid):
            os.kill(pid, signal.SIGKILL)


def test_interrupted_executor_terminates_the_running_task() -> None:
    """Ctrl-C in a ``with Executor`` block must not wait out a long batch (E3).

    Real batches run for minutes; waiting for them would make Ctrl-C (and the
    SIGTERM turned into it) hang, and a worker left running burns a core.
    """
    # one worker: it returns its pid, then starts the 60 s task (already in its call queue,
    # so cancel_futures cannot drop it: only terminating the worker ends it)
    tasks: list[tuple[int, Callable[[], object]]] = [
        (0, os.getpid),
        (1, functools.partial(time.sleep, 60.0)),
    ]
    limit_s = TERMINATE_WAIT_S + 3.0
    worker: list[int] = []
    # safety net: a pool that waits would hold the test for 60 s; kill the worker at the limit
    rescue = threading.Timer(limit_s, _kill, args=(worker,))
    t0 = 0.0
    try:
        with pytest.raises(KeyboardInterrupt), Executor(ExecutionConfig(workers=1)) as ex:
            _, pid = next(iter(ex.run(tasks)))
            assert isinstance(pid, int)
            worker.append(pid)
            rescue.start()
            t0 = time.monotonic()
            raise KeyboardInterrupt
        took_s = time.monotonic() - t0
        gone = not _running(worker[0])
    finally:
        rescue.cancel()
        _kill(worker)
    assert worker[0] != os.getpid()  # the task ran in a worker process
    assert took_s < limit_s - 1.0, f"{took_s:.1f} s to leave the block"
    assert gone, "the worker still runs after the block"


def _custom_handler(signum: int, frame: FrameType | None) -> None:
    """A caller's own SIGTERM handler (does nothing)."""


def test_sigterm_as_interrupt_restores_a_custom_handler() -> None:
    """The caller's own SIGTERM handler is put back, not the default (I1).

    The default action kills the process at once, with no cleanup: a command
    that set its own handler would lose it after the block.
    """
    before = signal.signal(signal.SIGTERM, _custom_handler)
    try:
        with sigterm_as_interrupt():
            assert signal.getsignal(signal.SIGTERM) is not _custom_handler
        assert signal.getsignal(signal.SIGTERM) is _custom_handler
        with pytest.raises(KeyboardInterrupt), sigterm_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler runs at once: never reached
        assert signal.getsignal(signal.SIGTERM) is _custom_handler
    finally:
        signal.signal(signal.SIGTERM, before)


def test_sigterm_as_interrupt_is_a_no_op_off_the_main_thread() -> None:
    """In a thread the block runs unchanged, without error (I3).

    Handlers can be set only in the main thread: ``signal.signal`` raises
    ``ValueError`` elsewhere, which would fail a run started from a thread.
    """
    before = signal.signal(signal.SIGTERM, _custom_handler)
    seen: list[object] = []
    errors: list[BaseException] = []

    def body() -> None:
        try:
            with sigterm_as_interrupt():
                seen.append(signal.getsignal(signal.SIGTERM))
        except BaseException as exc:  # reported to the main thread
            errors.append(exc)

    try:
        thread = threading.Thread(target=body)
        thread.start()
        thread.join(10.0)
        after = signal.getsignal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, before)
    assert not thread.is_alive()
    assert errors == []
    assert seen == [_custom_handler]  # the block ran, with the handler untouched
    assert after is _custom_handler


# A child that appends its name to a shared file when it gets SIGTERM, then exits 0.
_CHILD = """\
import pathlib, signal, sys, time
name, order, ready = sys.argv[1:4]
def on_term(signum, frame):
    with open(order, "a") as f:
        f.write(name + "\\n")
    sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
pathlib.Path(ready).touch()
while True:
    time.sleep(0.05)
"""


def test_children_are_stopped_in_reverse_start_order(tmp_path: Path) -> None:
    """The last child started is stopped first (C1).

    The demo starts the daemon, then the bench that talks to it, then the live
    view: stopped in reverse, each child goes while what it depends on is still up.
    """
    order = tmp_path / "order.txt"
    with Children() as kids:
        for name in ("first", "second", "third"):
            ready = tmp_path / f"{name}.ready"
            argv = [sys.executable, "-c", _CHILD, name, str(order), str(ready)]
            kids.start(name, argv, tmp_path / f"{name}.log")
        t_end = time.monotonic() + 10.0
        while not all((tmp_path / f"{n}.ready").exists() for n in ("first", "second", "third")):
            assert time.monotonic() < t_end, "the children did not start"
            assert all(c.alive() for c in kids.children)
            time.sleep(0.02)
        started = list(kids.children)
    assert order.read_text().splitlines() == ["third", "second", "first"]
    assert [c.proc.returncode for c in started] == [0, 0, 0]  # each stopped by its SIGTERM
