"""The live bench's sockets: frames PUB (bound), offsets SUB and control REP (optional).

:func:`open_sockets` binds and connects them as a :class:`~sim_bench.live.LiveConfig`
says; an endpoint that cannot be bound or connected is an :class:`EndpointError`
naming the configuration field, so that the command line can name its flag.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import zmq

from service.endpoints import bind as bind_endpoint
from service.protocol import TOPIC_OFFSET

if TYPE_CHECKING:
    from sim_bench.live import LiveConfig


@dataclass
class BenchSockets:
    """The bench's sockets: frames PUB (bound), offsets SUB and control REP (optional)."""

    frames: zmq.Socket[Any]
    offsets: zmq.Socket[Any] | None
    control: zmq.Socket[Any] | None

    def close(self) -> None:
        """Close the sockets that are open."""
        for s in (self.frames, self.offsets, self.control):
            if s is not None:
                s.close(linger=0)


class EndpointError(zmq.ZMQError):
    """A bench socket could not bind or connect.

    A ``zmq.ZMQError`` (so callers that catch that keep working) that also
    says which endpoint failed, so the command line can name its flag.

    Attributes
    ----------
    field
        The :class:`LiveConfig` field: ``frames_endpoint``, ``offsets_endpoint``
        or ``control_endpoint``.
    endpoint
        The endpoint as configured.
    reason
        ZeroMQ's one-line reason, e.g. ``Address already in use``.
    """

    def __init__(self, field: str, endpoint: str, action: str, exc: zmq.ZMQError) -> None:
        self.field = field
        self.endpoint = endpoint
        self.reason = str(exc.strerror)
        super().__init__(exc.errno, f"{endpoint}: cannot {action} ({self.reason})")


def _attach(sock: zmq.Socket[Any], field: str, endpoint: str, *, bind: bool) -> None:
    try:
        if bind:
            bind_endpoint(sock, endpoint)
        else:
            sock.connect(endpoint)
    except zmq.ZMQError as exc:
        raise EndpointError(field, endpoint, "bind" if bind else "connect", exc) from None


def open_sockets(ctx: zmq.Context[Any], config: LiveConfig) -> BenchSockets:
    """Bind and connect the bench's sockets.

    Raises
    ------
    EndpointError
        An endpoint is malformed, in use or unreachable; nothing stays bound.
    """
    frames = ctx.socket(zmq.PUB)
    frames.setsockopt(zmq.SNDHWM, 10_000)
    offsets = control = None
    try:
        _attach(frames, "frames_endpoint", config.frames_endpoint, bind=True)
        if config.offsets_endpoint is not None:
            offsets = ctx.socket(zmq.SUB)
            offsets.setsockopt(zmq.SUBSCRIBE, TOPIC_OFFSET)
            _attach(offsets, "offsets_endpoint", config.offsets_endpoint, bind=False)
        if config.control_endpoint is not None:
            control = ctx.socket(zmq.REP)
            _attach(control, "control_endpoint", config.control_endpoint, bind=True)
    except zmq.ZMQError:
        BenchSockets(frames, offsets, control).close()
        raise
    return BenchSockets(frames=frames, offsets=offsets, control=control)
