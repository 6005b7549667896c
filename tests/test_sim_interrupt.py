"""SIGTERM stops a long command as Ctrl-C does, and no run leaves worker processes behind.

Real subprocesses with two spawned workers: the signal goes to the parent
alone (``kill PID``, ``systemctl stop``), not to its process group, so the
workers never see it; they must be stopped by the parent, or notice that it
has gone.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_bench.interrupts import sigterm_as_interrupt

REPO = Path(__file__).resolve().parents[1]

# (program name in its messages, module, arguments before --out): long enough
# (tens of seconds with 2 workers) to be stopped in the middle of a task
LONG_RUNS = {
    "generate": (
        "sim-bench",
        "sim_bench.cli",
        ["generate", "--scenario", "S4", "--exposures", "1000", "--seed", "9"],
    ),
    "valid-ramp": ("model-export", "model_export.cli", ["valid-ramp", "--scenario", "S4"]),
}


def _children(pid: int) -> list[int]:
    """Pids of the live processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            # "pid (comm) state ppid ...": comm may hold spaces and parentheses
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(stat.parent.name))
    return out


def _running(pid: int) -> bool:
    # an orphan that exited may stay a zombie until init reaps it: that is not running
    status = Path(f"/proc/{pid}/status")
    try:
        return "State:\tZ" not in status.read_text()
    except OSError:
        return False


def _start(name: str, out: Path, err: Path) -> tuple[subprocess.Popen[bytes], list[int], str]:
    """Start the run ``name``; return it once both workers have begun the first tasks.

    Its stderr goes to the file ``err``: orphaned workers would hold a pipe open.
    """
    prog, module, argv = LONG_RUNS[name]
    cmd = [sys.executable, "-m", module, *argv, "--workers", "2", "--quiet", "--out", str(out)]
    with err.open("wb") as f:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=f)
    t_end = time.monotonic() + 30
    workers: list[int] = []
    while len(workers) < 2:
        assert proc.poll() is None, err.read_text()
        assert time.monotonic() < t_end, "the workers did not start"
        time.sleep(0.1)
        workers = [
            p for p in _children(proc.pid) if "spawn_main" in _cmdline(p)
        ]  # the resource tracker is a child too, but no worker
    time.sleep(1.5)  # the workers' imports, then the first tasks
    assert proc.poll() is None, "the run ended before it could be stopped"
    return proc, _children(proc.pid), prog


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _gone_within(pids: list[int], timeout_s: float) -> list[int]:
    """The processes among ``pids`` still running after ``timeout_s`` s."""
    t_end = time.monotonic() + timeout_s
    while any(_running(p) for p in pids) and time.monotonic() < t_end:
        time.sleep(0.1)
    return [p for p in pids if _running(p)]


def _kill_left(pids: list[int]) -> None:
    for pid in pids:  # only the test's own run's processes, by pid
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("name", list(LONG_RUNS))
def test_sigterm_stops_the_run_and_its_workers(name: str, tmp_path: Path) -> None:
    err_path = tmp_path / "stderr.txt"
    proc, children, prog = _start(name, tmp_path / "out", err_path)
    assert len(children) >= 2
    try:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
        took_s = time.monotonic() - t0
        left = _gone_within(children, 5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        _kill_left(_children(proc.pid) + children)
    err = err_path.read_text()
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == [f"{prog}: interrupted"], err
    assert took_s < 5.0, f"{took_s:.1f} s to stop"  # not the rest of the running tasks
    assert left == [], f"left running: {[_cmdline(p) for p in left]}"
    manifest = "dataset.json" if name == "generate" else "ramp.json"
    assert '"complete": false' in (tmp_path / "out" / manifest).read_text()  # resumable


def test_workers_exit_when_the_parent_is_killed(tmp_path: Path) -> None:
    # SIGKILL cannot be caught: the workers notice that their parent has gone
    proc, children, _ = _start("generate", tmp_path / "out", tmp_path / "stderr.txt")
    try:
        proc.kill()
        proc.wait(timeout=10)
        left = _gone_within(children, 5.0)
    finally:
        _kill_left(children)
    assert left == [], f"left running: {[_cmdline(p) for p in left]}"


def test_sigterm_as_interrupt_raises_and_restores_the_handler() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt), sigterm_as_interrupt():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler runs at once: never reached
    assert signal.getsignal(signal.SIGTERM) == before


def test_sigterm_as_interrupt_leaves_an_ignored_sigterm_ignored() -> None:
    before = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        with sigterm_as_interrupt():
            assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGTERM)  # ignored, as asked
    finally:
        signal.signal(signal.SIGTERM, before)


def test_a_handler_set_outside_python_is_replaced_by_the_default(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # signal.getsignal gives None for a handler installed from C: it cannot be restored
    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(signal, "getsignal", lambda signum: None)
    try:
        with sigterm_as_interrupt():
            pass
        monkeypatch.undo()
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, before)
