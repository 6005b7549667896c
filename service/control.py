"""The control channel's server side: REP socket and command dispatch (protocol section 3).

The REP socket sits in the main loop's poller, so control requests are
answered between batches without a thread. Every request gets exactly one
reply; a malformed one gets ``ok: false`` with a one-line ``error`` and
never reaches the loop. Dispatch is :func:`handle_request`, a function of
the request and a :class:`ControlTarget`, so it is tested without sockets.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Protocol

import zmq

from service.control_protocol import (
    MAX_CONTROL_REQUEST_BYTES,
    BackgroundReply,
    Command,
    ControlRequest,
    ParamsReply,
    StateReply,
    StatusReply,
    decode_request,
    encode_reply,
)
from service.endpoints import bind
from service.protocol import LoopState, ProtocolError


class ControlTarget(Protocol):
    """What the commands act on (the daemon); each returns its reply's fields.

    The reply types are :mod:`service.control_protocol`'s.
    """

    def status(self) -> StatusReply: ...

    def set_state(self, state: LoopState) -> StateReply: ...

    def reset(self) -> StateReply: ...

    def set_params(self, gain: float | None, frames_per_update: int | None) -> ParamsReply: ...

    def start_background(self, frames: int) -> BackgroundReply: ...


class CommandRefusedError(ValueError):
    """A well-formed command the daemon refuses (e.g. a value out of its range)."""


_STATES: Mapping[Command, LoopState] = MappingProxyType(
    {
        Command.CLOSE: LoopState.CLOSED,
        Command.OPEN: LoopState.OPEN,
        Command.HOLD: LoopState.HOLD,
    }
)


def handle_request(raw: bytes, target: ControlTarget) -> tuple[bytes, ControlRequest | None]:
    """Decode, dispatch and build the reply for one request.

    Returns the reply body and the decoded request (None if malformed).
    """
    try:
        req = decode_request(raw)
    except ProtocolError as exc:
        return encode_reply(False, error=f"bad request: {exc.detail}"), None
    fields: Mapping[str, Any]
    try:
        if req.cmd is Command.STATUS:
            fields = target.status()
        elif req.cmd in _STATES:
            fields = target.set_state(_STATES[req.cmd])
        elif req.cmd is Command.RESET:
            fields = target.reset()
        elif req.cmd is Command.SET:
            fields = target.set_params(req.gain, req.frames_per_update)
        else:
            assert req.frames is not None  # decode_request requires it for background
            fields = target.start_background(req.frames)
    except CommandRefusedError as exc:
        return encode_reply(False, error=str(exc)), req
    return encode_reply(True, **fields), req


class ControlServer:
    """Bound REP socket; :meth:`serve_pending` answers every waiting request.

    Parameters
    ----------
    context
        ZeroMQ context (injected).
    endpoint
        Endpoint to bind.
    """

    def __init__(self, context: zmq.Context, endpoint: str) -> None:
        self.socket: zmq.Socket = context.socket(zmq.REP)
        self.socket.setsockopt(zmq.LINGER, 0)
        # read no request of any size in the main thread: a request is a small map
        self.socket.setsockopt(zmq.MAXMSGSIZE, MAX_CONTROL_REQUEST_BYTES)
        bind(self.socket, endpoint)

    def serve_pending(
        self, target: ControlTarget, max_requests: int = 16
    ) -> list[ControlRequest | None]:
        """Answer the requests already waiting (at most ``max_requests``), never blocking."""
        handled: list[ControlRequest | None] = []
        for _ in range(max_requests):
            try:
                frames = self.socket.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            # a REQ sends one part; anything else is malformed but still gets its reply
            if len(frames) != 1:
                reply = encode_reply(False, error=f"bad request: {len(frames)} parts, want 1")
                req = None
            else:
                try:
                    reply, req = handle_request(frames[0], target)
                except Exception as exc:
                    # a REP socket must answer every request or it stays stuck: a bug in a
                    # command becomes ok=false for that request, never a dead control channel
                    reply, req = encode_reply(False, error=f"internal error: {exc!r}"[:200]), None
            self.socket.send(reply)
            handled.append(req)
        return handled

    def close(self) -> None:
        """Close the socket."""
        self.socket.close(linger=0)
