"""Pacing of the publishing loops: an injectable clock and a fixed-rate ticker.

``sim-bench replay`` and the live bench (``sim-bench serve``) publish at a
fixed rate with the same schedule: advance the tick by one period, sleep
until it (waking at once when ``stop`` is set), and, when more than a period
behind, restart the schedule from now instead of bursting to catch up.
"""

from __future__ import annotations

import threading
import time


class Clock:
    """Wall and monotonic clocks and sleeping, injectable for tests."""

    def time(self) -> float:
        """Wall time, s since the epoch (the frames' timestamps)."""
        return time.time()

    def monotonic(self) -> float:
        """Monotonic time, s (the pacing)."""
        return time.monotonic()

    def sleep(self, seconds: float, stop: threading.Event) -> bool:
        """Sleep up to ``seconds``; return True if ``stop`` was set meanwhile."""
        return stop.wait(max(seconds, 0.0))


class Ticker:
    """A schedule of one tick every ``period_s`` seconds of ``clock``'s monotonic time.

    Parameters
    ----------
    clock
        The clock that is read and slept on.
    period_s
        Time between ticks, s.
    start_s
        Monotonic time of the first tick, s (the caller's reading of ``clock``).

    Attributes
    ----------
    behind_at_s
        After :meth:`wait`: the monotonic time, s, at which the schedule was
        restarted because it was more than a period behind; None when the
        tick was on time.
    """

    def __init__(self, clock: Clock, *, period_s: float, start_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self._clock = clock
        self._period_s = period_s
        self._next_s = start_s
        self.behind_at_s: float | None = None

    def wait(self, stop: threading.Event) -> bool:
        """Sleep until the next tick; True if ``stop`` was set meanwhile.

        More than one period behind, it does not sleep: the schedule restarts
        from now and :attr:`behind_at_s` says when.
        """
        self._next_s += self._period_s
        wait_s = self._next_s - self._clock.monotonic()
        self.behind_at_s = None
        if wait_s < -self._period_s:
            now = self._clock.monotonic()
            self._next_s = now
            self.behind_at_s = now
            return False
        return self._clock.sleep(wait_s, stop)
