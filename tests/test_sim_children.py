"""Waiting on children and stopping one that ignores SIGTERM (sim_bench.children).

Gaps found by the 2026-12-15 mutation audit of sim_bench (round 2): finding 10 (CH1, CH2,
``wait_for`` gives up at once on a child that exited, and retries a probe whose
connection is refused while the daemon starts) and finding 11 (CH5, ``Child.stop``
falls back to SIGKILL for a child that ignores SIGTERM). The stop order of
``Children`` is checked in test_sim_process_control.py.

``wait_for`` runs on a fake clock (its ``time`` swapped for one whose ``sleep``
only advances the clock): no test waits out a timeout for real.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import pytest

from sim_bench import children
from sim_bench.children import Child, wait_for


class FakeClock:
    """``time.monotonic`` / ``time.sleep`` for ``wait_for``: sleeping only moves the clock."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    fake = FakeClock()
    monkeypatch.setattr(
        children, "time", types.SimpleNamespace(monotonic=fake.monotonic, sleep=fake.sleep)
    )
    return fake


def test_wait_for_gives_up_at_once_when_the_process_exited(clock: FakeClock) -> None:
    """A dead child ends the wait at the first check, saying it exited (CH1).

    The demo waits up to 60-120 s for the daemon and the bench: without the
    check a child that crashed on start would be waited on for the whole
    timeout, and the error would say "no answer", hiding the crash.
    """
    t0 = clock.now
    with pytest.raises(RuntimeError, match="daemon: the process exited"):
        wait_for("daemon", lambda: None, timeout_s=30.0, alive=lambda: False)
    assert clock.now - t0 < 1.0


def test_wait_for_notices_a_child_that_dies_while_it_is_waited_on(clock: FakeClock) -> None:
    """A child alive for the first two probes, then gone: "exited" at the next check (CH1)."""
    probes: list[float] = []

    def probe() -> None:
        probes.append(clock.now)

    t0 = clock.now
    with pytest.raises(RuntimeError, match="exited"):
        wait_for("bench", probe, timeout_s=30.0, alive=lambda: len(probes) < 2)
    assert len(probes) == 2
    assert clock.now - t0 < 1.0


def refused_then(value: int, n_refused: int) -> tuple[Callable[[], int], list[int]]:
    """A probe whose connection is refused ``n_refused`` times, then answers ``value``."""
    calls: list[int] = []

    def probe() -> int:
        calls.append(1)
        if len(calls) <= n_refused:
            raise ConnectionRefusedError(111, "Connection refused")
        return value

    return probe, calls


def test_wait_for_retries_a_probe_whose_connection_is_refused(clock: FakeClock) -> None:
    """``ConnectionRefusedError`` means "not listening yet": try again (CH2).

    While a daemon starts, a probe of its port is refused; letting that error
    through would abort the demo (or an end-to-end test) on a healthy start.
    """
    probe, calls = refused_then(5, n_refused=2)
    assert wait_for("daemon", probe, timeout_s=30.0) == 5
    assert len(calls) == 3


def test_wait_for_retries_other_os_errors_too(clock: FakeClock) -> None:
    """Any ``OSError`` of a probe (here a socket file not there yet) is retried (CH2)."""
    calls: list[int] = []

    def probe() -> str:
        calls.append(1)
        if len(calls) == 1:
            raise FileNotFoundError(2, "No such file or directory", "/tmp/daemon.sock")
        return "up"

    assert wait_for("daemon", probe, timeout_s=30.0) == "up"
    assert len(calls) == 2


def test_wait_for_says_no_answer_after_the_timeout(clock: FakeClock) -> None:
    """A probe that never answers (refused each time) ends in "no answer" at the timeout."""
    probe, calls = refused_then(5, n_refused=10**6)
    t0 = clock.now
    with pytest.raises(RuntimeError, match="daemon: no answer within 3 s"):
        wait_for("daemon", probe, timeout_s=3.0)
    assert 3.0 <= clock.now - t0 < 3.5
    assert len(calls) > 1


# Ignores SIGTERM, says so, then sleeps: only SIGKILL ends it.
_STUBBORN = (
    "import signal, time\n"
    "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    "print('up', flush=True)\n"
    "time.sleep(60)\n"
)


def _group_exists(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_stop_kills_a_child_that_ignores_sigterm(tmp_path: Path) -> None:
    """SIGTERM ignored: ``stop`` sends SIGKILL after its timeout; nothing is left (CH5).

    Sending SIGTERM again would leave the child running and make ``stop`` raise,
    breaking the module's promise that the demo leaves no orphans.
    """
    log = tmp_path / "stubborn.log"
    child = Child("stubborn", [sys.executable, "-c", _STUBBORN], log_path=log, env=dict(os.environ))
    pid = child.proc.pid
    try:
        t_end = time.monotonic() + 10.0
        while "up" not in child.log_tail():
            assert child.alive(), child.log_tail()
            assert time.monotonic() < t_end, "the child did not start"
            time.sleep(0.02)
        t0 = time.monotonic()
        code = child.stop(timeout_s=0.5)
        took_s = time.monotonic() - t0
    finally:
        with contextlib.suppress(ProcessLookupError):  # only this test's own child, by pid
            if child.proc.poll() is None:
                os.killpg(pid, signal.SIGKILL)
        child.proc.wait(5.0)
    assert code == -signal.SIGKILL
    assert 0.5 <= took_s < 3.0
    assert not _group_exists(pid)
