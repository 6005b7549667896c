"""Structured JSON logs on stdout (structlog), and rate-limited rejection summaries.

One event per state change, start and stop; never one line per frame:
rejections are counted and summarised at most once per
``rejection_summary_s`` with counts by reason.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, Final, Protocol, TextIO

import structlog

from service.config import LogLevel

# the stdlib's numbers, which structlog's filtering loggers compare against
_LEVELS: Final[Mapping[LogLevel, int]] = MappingProxyType(
    {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARNING: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }
)


class Logger(Protocol):
    """The part of a structlog logger the service uses: an event name and its fields.

    :func:`make_logger` builds the real one; tests pass fakes that keep the events.
    """

    def debug(self, event: str, **fields: Any) -> Any: ...

    def info(self, event: str, **fields: Any) -> Any: ...

    def warning(self, event: str, **fields: Any) -> Any: ...

    def error(self, event: str, **fields: Any) -> Any: ...


def make_logger(level: LogLevel, stream: TextIO) -> Logger:
    """A JSON event logger writing one line per event at ``level`` or above to ``stream``.

    Built with :func:`structlog.wrap_logger` rather than the global
    ``structlog.configure``, so nothing global changes (tests build several).
    """
    return structlog.wrap_logger(
        structlog.PrintLogger(stream),
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.JSONRenderer(sort_keys=False),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
        cache_logger_on_first_use=True,
    ).bind(logger="focusloop")


class RejectionSummary:
    """Counts rejections by reason and logs one summary per interval.

    Parameters
    ----------
    log
        Structured logger.
    interval_s
        Least time between two summary events, s.
    clock
        Monotonic clock, s (injected).
    """

    def __init__(self, log: Logger, *, interval_s: float, clock: Callable[[], float]) -> None:
        self._log = log
        self._interval_s = interval_s
        self._clock = clock
        self._counts: Counter[str] = Counter()
        self._since = clock()

    def add(self, reason: str, n: int = 1) -> None:
        """Count ``n`` rejections with ``reason`` (no logging here: hot path)."""
        self._counts[reason] += n

    def maybe_log(self) -> bool:
        """Log the summary if the interval has passed and something was rejected."""
        now = self._clock()
        if now - self._since < self._interval_s:
            return False
        if not self._counts:
            self._since = now
            return False
        self.flush(now)
        return True

    def flush(self, now_s: float | None = None) -> None:
        """Log what was counted (if anything) and start a new interval at ``now_s``.

        ``now_s`` is a time of the injected clock, s; None reads the clock.
        """
        now_s = self._clock() if now_s is None else now_s
        if self._counts:
            self._log.warning(
                "frames_rejected",
                counts=dict(self._counts),
                total=sum(self._counts.values()),
                interval_s=round(now_s - self._since, 3),
            )
        self._counts.clear()
        self._since = now_s
