"""The control channel of the wire protocol, version 1 (protocol section 3).

The REQ/REP request and reply maps: :class:`ControlRequest` with
:func:`encode_request` / :func:`decode_request`, :func:`encode_reply` /
:func:`decode_reply`, the reply fields the daemon returns
(:class:`StatusReply` ...) and the ranges a ``set`` carries. With
:mod:`service.protocol` (frames, published messages, the shared enums and
the MessagePack helpers) it is everything that crosses a socket, imported by
the daemon, the CLI client and the bench so the schema cannot drift
(``docs/protocol.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final, TypedDict

from service.protocol import NUMBER, ProtocolError, optional, pack, required, unpack_map

# The ranges of the loop parameters that ``set`` carries (protocol section 3),
# shared by the config's loop section, service.loop.LoopParams and the CLI:
# GAIN_MIN < gain <= GAIN_MAX (GAIN_MIN exclusive: a gain of 0 is no loop) and
# frames_per_update >= MIN_FRAMES_PER_UPDATE. The daemon's own upper bound on
# frames_per_update is service.loop.MAX_FRAMES_PER_UPDATE.
GAIN_MIN: Final = 0.0
GAIN_MAX: Final = 1.0
MIN_FRAMES_PER_UPDATE: Final = 1

#: Characters of a client's string that an error reply repeats.
MAX_ECHO_CHARS: Final = 40
#: Largest control request the daemon reads, bytes (ZMQ_MAXMSGSIZE of its REP
#: socket): a request is a small map; a larger message drops the connection.
MAX_CONTROL_REQUEST_BYTES: Final = 64 * 1024


class Command(StrEnum):
    """Control-channel commands (protocol section 3)."""

    STATUS = "status"
    CLOSE = "close"
    OPEN = "open"
    HOLD = "hold"
    RESET = "reset"
    SET = "set"
    BACKGROUND = "background"


@dataclass(frozen=True, slots=True)
class ControlRequest:
    """A control request.

    ``gain`` and ``frames_per_update`` are only meaningful for ``set``;
    ``frames`` only for ``background``. Range checks that depend on the
    daemon's configuration are left to the daemon; the protocol's own
    ranges (0 < gain <= 1, frames_per_update >= 1, frames >= 1) are
    enforced by :func:`decode_request` and, so that no client sends a
    request the daemon refuses, by :func:`encode_request`.
    """

    cmd: Command
    gain: float | None = None
    frames_per_update: int | None = None
    frames: int | None = None

    def to_wire(self) -> dict[str, Any]:
        """The request as the MessagePack map the protocol names (the command's keys only)."""
        m: dict[str, Any] = {"cmd": str(self.cmd)}
        if self.gain is not None:
            m["gain"] = float(self.gain)
        if self.frames_per_update is not None:
            m["frames_per_update"] = int(self.frames_per_update)
        if self.frames is not None:
            m["frames"] = int(self.frames)
        return m


def encode_request(req: ControlRequest) -> bytes:
    """MessagePack body of a control request.

    The request is checked as the daemon checks it (:func:`decode_request`,
    :class:`ProtocolError`), as :func:`encode_frame` checks a header, so no
    client can put an invalid request on the wire.
    """
    wire = req.to_wire()
    try:
        raw = pack(wire)
    except OverflowError:  # an integer beyond MessagePack's 64 bits
        big = next(k for k, v in wire.items() if isinstance(v, int) and not -(2**63) <= v < 2**64)
        raise ProtocolError("value", f"{big} {wire[big]} is beyond 64-bit integers") from None
    decode_request(raw)
    return raw


def decode_request(raw: bytes) -> ControlRequest:
    """Parse and validate a control request; raises :class:`ProtocolError`."""
    m = unpack_map(raw, "control request")
    cmd_s = required(m, "cmd", str)
    try:
        cmd = Command(cmd_s)
    except ValueError:
        # the client's string is echoed in part only: a reply must not grow with it
        shown = cmd_s if len(cmd_s) <= MAX_ECHO_CHARS else cmd_s[:MAX_ECHO_CHARS] + "..."
        raise ProtocolError("cmd", f"unknown cmd {shown!r}") from None
    if cmd is Command.SET:
        gain = optional(m, "gain", NUMBER)
        fpu = optional(m, "frames_per_update", int)
        if gain is None and fpu is None:
            raise ProtocolError("value", "set needs gain and/or frames_per_update")
        if gain is not None and not (GAIN_MIN < float(gain) <= GAIN_MAX):
            raise ProtocolError(
                "value", f"gain must satisfy {GAIN_MIN:g} < gain <= {GAIN_MAX:g}, got {gain}"
            )
        if fpu is not None and fpu < MIN_FRAMES_PER_UPDATE:
            raise ProtocolError(
                "value", f"frames_per_update must be >= {MIN_FRAMES_PER_UPDATE}, got {fpu}"
            )
        return ControlRequest(
            cmd=cmd, gain=None if gain is None else float(gain), frames_per_update=fpu
        )
    if cmd is Command.BACKGROUND:
        frames = required(m, "frames", int)
        if frames < 1:
            raise ProtocolError("value", f"frames must be >= 1, got {frames}")
        return ControlRequest(cmd=cmd, frames=frames)
    return ControlRequest(cmd=cmd)


def encode_reply(ok: bool, error: str | None = None, **fields: Any) -> bytes:
    """MessagePack body of a control reply: ``ok`` and, when false, ``error``."""
    m: dict[str, Any] = {"ok": bool(ok)}
    if not ok:
        m["error"] = error or "error"
    m.update(fields)
    return pack(m)


class ModelInfo(TypedDict):
    """The ``model`` map of a ``status`` reply (protocol section 3)."""

    id: str  # first 12 hex digits of the model file's sha256
    band: str
    pixscale: float  # arcsec/px
    input_shape: list[int]  # px
    valid_range_nm: list[float]  # nm RMS, [lo, hi]


class StatusReply(TypedDict):
    """The fields of a ``status`` reply, besides ``ok``.

    The first eight are protocol.md's (:data:`STATUS_SPEC_KEYS`); the last
    four go beyond it (receivers ignore unknown keys): why frames are
    rejected, what holds the loop, and the master background.
    """

    state: str
    offset_nm: float
    gain: float
    frames_per_update: int
    frames_received: int
    frames_rejected: int
    uptime_s: float
    model: ModelInfo
    rejected_by_reason: dict[str, int]
    hold_cause: str | None  # a Guard value (low_flux, saturated, stale) or None
    background_shape: list[int] | None  # px, (ny, nx); None: the border median
    background_pending: int  # frames a running collection still wants; 0: none


class StateReply(TypedDict):
    """The fields of a ``close``, ``open``, ``hold`` or ``reset`` reply, besides ``ok``.

    ``hold_cause`` goes beyond protocol.md, as in :class:`StatusReply`.
    """

    state: str
    offset_nm: float
    hold_cause: str | None


class ParamsReply(TypedDict):
    """The fields of a ``set`` reply: the loop parameters now in force."""

    gain: float
    frames_per_update: int


class BackgroundReply(TypedDict):
    """The fields of a ``background`` reply: the frames the collection takes."""

    frames: int


# The keys protocol.md gives the status reply; StatusReply's others are ours.
STATUS_SPEC_KEYS: Final = (
    "state",
    "offset_nm",
    "gain",
    "frames_per_update",
    "frames_received",
    "frames_rejected",
    "uptime_s",
    "model",
)


def decode_reply(raw: bytes) -> dict[str, Any]:
    """Parse a control reply (for the CLI client and tests)."""
    m = unpack_map(raw, "control reply")
    ok = required(m, "ok", bool)
    if not ok:
        required(m, "error", str)
    return m
