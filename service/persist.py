"""Background persistence of the loop state: the hot path hands over, a thread writes.

:func:`service.state.save_state` is atomic and durable (temporary file,
fsync, rename, fsync of the directory), which costs a few hundred
microseconds of disk wait. At 1 kHz and 30 frames per update that is about
10 % of the daemon's time if done inline, so the main loop only hands the
newest state to :class:`StateWriter` and goes on. The writer keeps the
newest state only (an older one that has not been written yet is
superseded: the file must end with the latest offset, not with every
intermediate one), and :meth:`StateWriter.flush` waits until the file holds
what was last submitted. Writes are at least ``min_interval_s`` apart:
each costs about a millisecond of CPU in system calls, and at the
daemon's full capacity (several thousand frames/s, an update every few
milliseconds) writing every one would take a tenth of a core; at the
nominal 1 kHz and 30 frames per update (33 ms) every update is written.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

from service.state import PersistedState, save_state

SaveFn = Callable[[Path, PersistedState], None]
ErrorFn = Callable[[Path, Exception], None]


class StateWriter:
    """A thread that writes the newest submitted state to ``path``.

    Parameters
    ----------
    path
        The state file.
    on_error
        Called (in the writer thread) with the path and the exception when a
        save fails (usually an ``OSError``); the next submitted state retries.
    min_interval_s
        Least time between the starts of two writes, s; a state submitted
        sooner waits (and may be superseded). Closing does not wait.
    save
        The writing function (injected for tests); :func:`service.state.save_state`.
    clock
        Monotonic clock, s (injected for tests).
    """

    def __init__(
        self,
        path: Path,
        on_error: ErrorFn,
        *,
        min_interval_s: float = 0.0,
        save: SaveFn = save_state,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if min_interval_s < 0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self.path = path
        self._on_error = on_error
        self._min_interval_s = min_interval_s
        self._save = save
        self._clock = clock
        self._next_write_s = -float("inf")
        self._cond = threading.Condition()
        self._pending: PersistedState | None = None
        self._submitted = 0  # counters, so flush() knows when its state is on disk
        self._done = 0
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="state-writer", daemon=True)
        self._thread.start()

    def submit(self, state: PersistedState) -> None:
        """Queue ``state`` for writing (replaces one not yet written); never blocks on I/O."""
        with self._cond:
            if self._closing:
                raise RuntimeError("StateWriter is closed")
            self._pending = state
            self._submitted += 1
            self._cond.notify_all()

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until the last submitted state has been written (or failed); True if so."""
        with self._cond:
            target = self._submitted
            return self._cond.wait_for(lambda: self._done >= target, timeout=timeout_s)

    def close(self, timeout_s: float = 2.0) -> bool:
        """Write what is pending, stop the thread; True if it stopped in time."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closing)
                wait_s = self._next_write_s - self._clock()
                if wait_s > 0 and not self._closing:
                    # too soon after the last write: let newer states supersede this one
                    self._cond.wait_for(lambda: self._closing, timeout=wait_s)
                state, self._pending = self._pending, None
                seen = self._submitted
                if state is None:  # closing with nothing left to write
                    return
            self._next_write_s = self._clock() + self._min_interval_s
            try:
                self._save(self.path, state)
            except Exception as exc:  # the thread must outlive any failed save
                self._on_error(self.path, exc)
            with self._cond:
                self._done = seen
                self._cond.notify_all()
