"""The frame source: a ZeroMQ SUB socket, drained in bursts, and sequence tracking.

The SUB socket connects (so the camera or simulator may start, stop and
restart in any order: ZeroMQ reconnects by itself) and has a large receive
high-water mark, so that a burst waiting while a batch is inferred is not
dropped. :meth:`FrameSource.drain` takes every message already waiting, up
to a maximum, without blocking: that is the micro-batch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import zmq

from service.protocol import TOPIC_FRAME

# The largest forward jump of seq counted as lost frames: 10**7 frames are
# almost 3 hours at 1 kHz. Beyond it the source has been renumbered.
MAX_SEQ_GAP: Final = 10_000_000


@dataclass(frozen=True, slots=True)
class Received:
    """One raw frame message and its receipt time (s since the epoch)."""

    parts: list[bytes]
    t_recv_s: float


class FrameSource:
    """SUB socket on the frame endpoint, subscribed to ``trick.frame``.

    Parameters
    ----------
    context
        ZeroMQ context (injected).
    endpoint
        Frame source's PUB endpoint; connected, not bound.
    rcvhwm
        Receive high-water mark, messages.
    clock
        Wall clock, s since the epoch, for receipt times.
    max_message_bytes
        Largest message taken, bytes; ZeroMQ drops the connection of a
        sender that exceeds it, so one huge message cannot take the memory.
    """

    def __init__(
        self,
        context: zmq.Context,
        endpoint: str,
        *,
        rcvhwm: int,
        clock: Callable[[], float],
        max_message_bytes: int = -1,
    ) -> None:
        self.socket: zmq.Socket = context.socket(zmq.SUB)
        self.socket.setsockopt(zmq.RCVHWM, rcvhwm)
        self.socket.setsockopt(zmq.MAXMSGSIZE, max_message_bytes)
        self.socket.setsockopt(zmq.LINGER, 0)
        # kernel buffer too, so a burst survives while the loop is busy
        self.socket.setsockopt(zmq.RCVBUF, 8 << 20)
        self.socket.setsockopt(zmq.SUBSCRIBE, TOPIC_FRAME)
        self.socket.connect(endpoint)
        self._clock = clock

    def drain(self, max_messages: int) -> list[Received]:
        """All messages already waiting, up to ``max_messages``, without blocking."""
        out: list[Received] = []
        while len(out) < max_messages:
            try:
                parts = self.socket.recv_multipart(flags=zmq.NOBLOCK, copy=True)
            except zmq.Again:
                break
            out.append(Received(parts=parts, t_recv_s=self._clock()))
        return out

    def waiting(self) -> bool:
        """Is a message already waiting (after a drain: is the daemon behind)?"""
        return bool(int(self.socket.get(zmq.EVENTS)) & zmq.POLLIN)

    def close(self) -> None:
        """Close the socket."""
        self.socket.close(linger=0)


@dataclass(frozen=True, slots=True)
class SeqEvent:
    """What one frame's ``seq`` says: ``lost`` frames before it, or a source reset."""

    lost: int = 0
    reset: bool = False


class SequenceTracker:
    """Detects lost frames (gaps in ``seq``) and source restarts (``seq`` going back).

    A jump forward by more than :data:`MAX_SEQ_GAP` is a renumbered source
    (a reset), not lost frames: one corrupt ``seq`` must not add 2**64 to
    the lost-frame counter for good.
    """

    def __init__(self) -> None:
        self.last_seq: int | None = None

    def observe(self, seq: int) -> SeqEvent:
        """Account for one received frame's ``seq``."""
        last, self.last_seq = self.last_seq, seq
        if last is None:
            return SeqEvent()
        if seq <= last or seq - last - 1 > MAX_SEQ_GAP:
            # a restarted source counts from 0 again: not a loss
            return SeqEvent(reset=True)
        return SeqEvent(lost=seq - last - 1)
