"""The daemon's PUB socket: ``focus.estimate`` and ``focus.offset`` (protocol section 2).

Messages are built by :mod:`service.protocol` only. The socket never blocks
the loop: a slow subscriber loses messages at its high-water mark instead.
"""

from __future__ import annotations

import contextlib

import zmq

from service.endpoints import bind
from service.protocol import EstimateMsg, OffsetMsg, encode_estimate, encode_offset


class Publisher:
    """Bound PUB socket for the loop's output.

    Parameters
    ----------
    context
        ZeroMQ context (injected).
    endpoint
        Endpoint to bind.
    sndhwm
        Send high-water mark, messages.
    """

    def __init__(self, context: zmq.Context, endpoint: str, *, sndhwm: int) -> None:
        self.socket: zmq.Socket = context.socket(zmq.PUB)
        self.socket.setsockopt(zmq.SNDHWM, sndhwm)
        self.socket.setsockopt(zmq.LINGER, 200)  # let the final offset leave at shutdown
        bind(self.socket, endpoint)

    def estimate(self, msg: EstimateMsg) -> None:
        """Publish one ``focus.estimate``."""
        self._send(encode_estimate(msg))

    def offset(self, msg: OffsetMsg) -> None:
        """Publish one ``focus.offset``."""
        self._send(encode_offset(msg))

    def _send(self, parts: list[bytes]) -> None:
        # PUB drops at HWM by design; never stall the loop for a subscriber.
        # Plain copying sends, one per part: for messages of a few hundred bytes
        # that is cheaper than zero-copy's frame bookkeeping and than
        # send_multipart's wrapper (a PUB socket queues a multipart message
        # whole or drops it whole, so NOBLOCK cannot split one).
        send = self.socket.send
        last = len(parts) - 1
        with contextlib.suppress(zmq.Again):
            for i, part in enumerate(parts):
                send(part, zmq.NOBLOCK | (zmq.SNDMORE if i < last else 0))

    def close(self) -> None:
        """Close the socket (waits up to the linger for queued messages)."""
        self.socket.close()
