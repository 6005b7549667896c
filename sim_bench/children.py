"""Child processes for the demo and the end-to-end tests: started, watched, stopped.

Each child runs in its own session (process group), so a Ctrl-C in the
terminal reaches only the orchestrator, which then stops the children in
order (SIGTERM to each group, wait, SIGKILL if needed: no orphans).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, TypeVar

T = TypeVar("T")


class Child:
    """A child process in its own session (process group), with its output in a log file."""

    def __init__(
        self, name: str, argv: Sequence[str], *, log_path: Path | None, env: dict[str, str]
    ) -> None:
        self.name = name
        self.log_path = log_path
        self._log: IO[bytes] | None = None if log_path is None else log_path.open("ab")
        out = self._log if self._log is not None else None
        self.proc = subprocess.Popen(
            list(argv),
            stdout=out,
            stderr=subprocess.STDOUT if out is not None else None,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches the orchestrator only; it stops us in order
            env=env,
        )

    def alive(self) -> bool:
        """Whether the child's process is still running."""
        return self.proc.poll() is None

    def log_tail(self, n_chars: int = 2000) -> str:
        """The last ``n_chars`` characters of the child's log (empty without one)."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")[-n_chars:]

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM the child's process group, wait, SIGKILL if it does not stop."""
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5.0)
        if self._log is not None:
            self._log.close()
            self._log = None
        return int(self.proc.returncode)


class Children:
    """Started children, stopped in reverse order on exit (also on errors and Ctrl-C)."""

    def __init__(self) -> None:
        self.children: list[Child] = []
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def start(self, name: str, argv: Sequence[str], log_path: Path | None) -> Child:
        """Start ``argv`` as child ``name``, its output to ``log_path`` (None: inherited)."""
        child = Child(name, argv, log_path=log_path, env=self.env)
        self.children.append(child)
        return child

    def stop_all(self) -> dict[str, int]:
        """Stop every child, last started first; their exit codes by name."""
        codes: dict[str, int] = {}
        for child in reversed(self.children):
            codes[child.name] = child.stop()
        self.children.clear()
        return codes

    def __enter__(self) -> Children:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Ctrl-C while stopping must not leave children behind
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            self.stop_all()
        finally:
            signal.signal(signal.SIGINT, old)


def wait_for(
    what: str,
    probe: Callable[[], T | None],
    *,
    timeout_s: float,
    alive: Callable[[], bool] = lambda: True,
    interval_s: float = 0.2,
) -> T:
    """Call ``probe`` until it returns a value; raise ``RuntimeError`` on timeout or death."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not alive():
            raise RuntimeError(f"{what}: the process exited")
        try:
            value = probe()
        except (TimeoutError, OSError):
            value = None
        if value is not None:
            return value
        time.sleep(interval_s)
    raise RuntimeError(f"{what}: no answer within {timeout_s:.0f} s")
