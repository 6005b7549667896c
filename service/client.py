"""A small typed REQ client for the daemon's control channel (protocol section 3).

Used by the ``focusloop status|open|close|...`` commands, by the benchmark and
by tests and tools that drive a running daemon. Requests are built with
:class:`service.control_protocol.ControlRequest` /
:func:`~service.control_protocol.encode_request` and replies parsed with
:func:`~service.control_protocol.decode_reply`, so the client cannot drift
from the wire schema.

A REQ socket whose reply never came is stuck in its send-receive cycle; after
a timeout the client closes it with linger 0 and opens a fresh one, so the
next request works once the daemon is back.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import TracebackType
from typing import Any

import zmq
from pydantic import BaseModel, ConfigDict, Field

from service.control_protocol import Command, ControlRequest, decode_reply, encode_request
from service.protocol import DEFAULT_CONTROL_ENDPOINT


class ControlClientConfig(BaseModel):
    """Where the daemon's control REP socket is and how long to wait for it.

    Attributes
    ----------
    endpoint
        ZeroMQ endpoint of the daemon's control socket.
    timeout_s
        Longest wait for one reply, s.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    endpoint: str = Field(default=DEFAULT_CONTROL_ENDPOINT, min_length=1)
    timeout_s: float = Field(default=2.0, gt=0, le=3600)


class ControlTimeoutError(TimeoutError):
    """The daemon did not answer within the timeout."""


class ControlRefusedError(RuntimeError):
    """The daemon answered ``ok: false``; ``reply`` holds the whole reply map."""

    def __init__(self, reply: dict[str, Any]) -> None:
        super().__init__(str(reply.get("error", "error")))
        self.reply = reply


class ControlClient:
    """REQ client of one daemon's control channel.

    Parameters
    ----------
    config
        Endpoint and timeout.
    context
        ZeroMQ context to create sockets in (injected for tests); the global
        instance when omitted.
    """

    def __init__(
        self, config: ControlClientConfig, *, context: zmq.Context[Any] | None = None
    ) -> None:
        self.config = config
        self._ctx = context if context is not None else zmq.Context.instance()
        self._sock: zmq.Socket[Any] | None = None

    # -------------------------------------------------------------- socket life
    def _socket(self) -> zmq.Socket[Any]:
        if self._sock is None:
            sock = self._ctx.socket(zmq.REQ)
            # linger 0: a request nobody took must not keep the process alive
            sock.setsockopt(zmq.LINGER, 0)
            try:
                sock.connect(self.config.endpoint)
            except zmq.ZMQError:
                # a socket left open here would block the owner's context.term() forever
                sock.close(linger=0)
                raise
            self._sock = sock
        return self._sock

    def connect(self) -> None:
        """Open the socket now, so a malformed endpoint fails here (``zmq.ZMQError``).

        Requests connect on first use anyway; a tool calls this at start to
        report a bad endpoint before its main loop.
        """
        self._socket()

    def _discard(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def close(self) -> None:
        """Close the socket (the context is left to its owner)."""
        self._discard()

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -------------------------------------------------------------- requests
    def request(self, req: ControlRequest, *, check: bool = True) -> dict[str, Any]:
        """Send one request and return the decoded reply map.

        Parameters
        ----------
        req
            The request.
        check
            Raise :class:`ControlRefusedError` when the reply has ``ok: false``.

        Raises
        ------
        ControlTimeoutError
            No reply within ``config.timeout_s``; the socket is recreated.
        service.protocol.ProtocolError
            The request is outside the protocol's ranges (raised before
            anything is sent, by :func:`~service.control_protocol.encode_request`), or
            the reply is not a valid control reply.
        """
        body = encode_request(req)  # an invalid request raises here, before any socket
        sock = self._socket()
        timeout_ms = max(1, round(self.config.timeout_s * 1000.0))  # zmq polls in ms
        try:
            if not sock.poll(timeout_ms, zmq.POLLOUT):
                raise ControlTimeoutError(self._timeout_text())
            sock.send(body, zmq.NOBLOCK)
            if not sock.poll(timeout_ms, zmq.POLLIN):
                raise ControlTimeoutError(self._timeout_text())
            raw = sock.recv(zmq.NOBLOCK)
        except (ControlTimeoutError, zmq.ZMQError):
            # the REQ state machine now expects a recv that will never come
            self._discard()
            raise
        reply = decode_reply(raw)
        if check and not reply["ok"]:
            raise ControlRefusedError(reply)
        return reply

    def _timeout_text(self) -> str:
        return (
            f"no reply from the daemon at {self.config.endpoint} "
            f"within {self.config.timeout_s:g} s (is it running?)"
        )

    def status(self) -> dict[str, Any]:
        """The ``status`` reply: state, offset, gain, counters, uptime, model."""
        return self.request(ControlRequest(cmd=Command.STATUS))

    def close_loop(self) -> dict[str, Any]:
        """Start correcting (state ``closed``)."""
        return self.request(ControlRequest(cmd=Command.CLOSE))

    def open_loop(self) -> dict[str, Any]:
        """Keep estimating, stop correcting (state ``open``)."""
        return self.request(ControlRequest(cmd=Command.OPEN))

    def hold(self) -> dict[str, Any]:
        """Freeze the offset (state ``hold``)."""
        return self.request(ControlRequest(cmd=Command.HOLD))

    def reset(self) -> dict[str, Any]:
        """Set the offset back to 0."""
        return self.request(ControlRequest(cmd=Command.RESET))

    def set(
        self, *, gain: float | None = None, frames_per_update: int | None = None
    ) -> dict[str, Any]:
        """Change the loop gain (0 < g <= 1) and/or frames per update (>= 1).

        A value outside those ranges raises :class:`~service.protocol.ProtocolError`
        before anything is sent.
        """
        if gain is None and frames_per_update is None:
            raise ValueError("set needs gain and/or frames_per_update")
        return self.request(
            ControlRequest(cmd=Command.SET, gain=gain, frames_per_update=frames_per_update)
        )

    def background(self, frames: int) -> dict[str, Any]:
        """Build a new master background from the next ``frames`` background frames."""
        return self.request(ControlRequest(cmd=Command.BACKGROUND, frames=frames))


def background_summary(reply: Mapping[str, Any]) -> str:
    """The master background and a running collection, in words, from a ``status`` reply.

    ``background_shape`` and ``background_pending`` are this daemon's keys
    beyond the spec; another daemon's reply without them gives ``"?"``.
    """
    shape, pending = reply.get("background_shape"), reply.get("background_pending")
    if not isinstance(shape, list | tuple) and pending is None:
        return "?"  # a daemon that does not report it
    text = (
        f"master {'x'.join(str(s) for s in shape)} px"
        if isinstance(shape, list | tuple)
        else "none (each frame's border median)"
    )
    if isinstance(pending, int) and pending > 0:
        text += f", collecting: {pending} background frames still wanted"
    return text
