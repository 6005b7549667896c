"""The ZeroMQ wire protocol, version 1, defined once for senders and receivers.

Everything that crosses a socket is built and parsed here and in
:mod:`service.control_protocol`: this module has the three-part frame
message (topic, MessagePack header, raw pixels), the two-part
``focus.estimate`` and ``focus.offset`` messages, the shared enums and the
MessagePack helpers (:func:`pack`, :func:`unpack_map`, :func:`required`,
:func:`optional`); ``control_protocol`` has the control request/reply maps.
The camera simulator, the replay tool, the daemon, the benchmark and the
CLI client all import these functions, so the schema cannot drift between
sender and receiver (``docs/protocol.md``).

Receivers ignore unknown keys (forward compatibility); a missing required
key or a wrong type raises :class:`ProtocolError` whose ``reason`` is a
short machine-readable token used as a Prometheus label.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final

import msgpack
import numpy as np
import numpy.typing as npt

PROTOCOL_VERSION: Final = 1

TOPIC_FRAME: Final = b"trick.frame"
TOPIC_ESTIMATE: Final = b"focus.estimate"
TOPIC_OFFSET: Final = b"focus.offset"

DEFAULT_FRAME_ENDPOINT: Final = "tcp://127.0.0.1:5555"
DEFAULT_PUB_ENDPOINT: Final = "tcp://127.0.0.1:5556"
DEFAULT_CONTROL_ENDPOINT: Final = "tcp://127.0.0.1:5557"

#: Pixel dtypes allowed on the wire (little-endian only, by design).
WIRE_DTYPES: Final[frozenset[str]] = frozenset({"<u2", "<i2", "<u4", "<i4", "<f4", "<f8"})
BANDS: Final[frozenset[str]] = frozenset({"H", "K", "Ks"})


class Guard(StrEnum):
    """The guards a ``focus.offset`` message names in ``guards`` (protocol section 2).

    The one list of them: :class:`service.loop.FocusLoop` emits these members
    and the metrics pre-create a label series for each.
    """

    RANGE_CLIP = "range_clip"
    STEP_LIMIT = "step_limit"
    OFFSET_LIMIT = "offset_limit"
    LOW_FLUX = "low_flux"
    SATURATED = "saturated"
    STALE = "stale"


GUARDS: Final[tuple[str, ...]] = tuple(g.value for g in Guard)

# The reasons decode_frame gives a bad frame (ProtocolError.reason): with the
# checks' (service.frames) the labels of focusloop_frames_rejected_total.
DECODE_REASONS: Final[tuple[str, ...]] = (
    "parts",
    "topic",
    "header",
    "missing",
    "type",
    "version",
    "value",
    "shape",
    "dtype",
    "kind",
    "band",
    "size",
    "nonfinite",
)


class FrameKind(StrEnum):
    """What a frame shows: the star, or a background (dark/sky) without it."""

    OBJECT = "object"
    BACKGROUND = "background"


class LoopState(StrEnum):
    """Loop state published in ``focus.offset`` and reported by ``status``."""

    OPEN = "open"
    CLOSED = "closed"
    HOLD = "hold"


class ProtocolError(ValueError):
    """A message that violates the protocol.

    Parameters
    ----------
    reason
        Short token naming the violation (``parts``, ``header``, ``type``,
        ``version``, ``dtype``, ``size``, ...). Used as a metric label.
    detail
        One human-readable line.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --------------------------------------------------------------------------- helpers


def pack(obj: Mapping[str, Any]) -> bytes:
    """MessagePack body of a protocol map (str keys, bytes as bin)."""
    return msgpack.packb(obj, use_bin_type=True)


def unpack_map(raw: bytes, what: str) -> dict[str, Any]:
    """Decode a MessagePack map with str keys; ``what`` names it in the error.

    Anything else raises ``ProtocolError("header")``.
    """
    try:
        obj = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        detail = str(exc).splitlines()[0][:120] if str(exc) else ""
        # e.g. "int is not allowed for map key": valid MessagePack, but not the protocol's
        why = f"{type(exc).__name__}: {detail}" if detail else type(exc).__name__
        raise ProtocolError("header", f"{what} is not valid protocol MessagePack ({why})") from exc
    if not isinstance(obj, dict):
        raise ProtocolError("header", f"{what} is a MessagePack {type(obj).__name__}, not a map")
    return obj


def required(m: Mapping[str, Any], key: str, types: type | tuple[type, ...]) -> Any:
    """A required key of one of ``types`` (never bool unless named); else :class:`ProtocolError`."""
    if key not in m:
        raise ProtocolError("missing", f"required key {key!r} is missing")
    value = m[key]
    # bool is an int subclass in Python; the protocol never accepts it as a number
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise ProtocolError("type", f"key {key!r} must be {_names(types)}, got bool")
    if not isinstance(value, types):
        got = type(value).__name__
        raise ProtocolError("type", f"key {key!r} must be {_names(types)}, got {got}")
    return value


def optional(m: Mapping[str, Any], key: str, types: type | tuple[type, ...]) -> Any:
    """An optional key: None when absent; present, it must have its type (nil has not)."""
    if key not in m:
        return None
    return required(m, key, types)


def _nullable(m: Mapping[str, Any], key: str, types: type | tuple[type, ...]) -> Any:
    """A required key whose value may be nil (the protocol's "X or nil")."""
    if key not in m:
        raise ProtocolError("missing", f"required key {key!r} is missing")
    return None if m[key] is None else required(m, key, types)


def _version(m: Mapping[str, Any]) -> int:
    v: int = required(m, "v", int)
    if v != PROTOCOL_VERSION:
        raise ProtocolError(
            "version", f"protocol version {v} is not supported (want {PROTOCOL_VERSION})"
        )
    return v


def _names(types: type | tuple[type, ...]) -> str:
    ts = types if isinstance(types, tuple) else (types,)
    return " or ".join(t.__name__ for t in ts)


#: The types a numeric key takes (:func:`required` still refuses bool).
NUMBER: Final = (int, float)
_F32_MAX: Final = float(np.finfo(np.float32).max)


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True, slots=True)
class FrameHeader:
    """Header of one ``trick.frame`` message (protocol section 1).

    Attributes
    ----------
    seq
        Frame counter of the source, +1 per frame.
    t
        Exposure start, seconds since the Unix epoch (UTC).
    exptime_s
        Exposure time, s (wire key ``exptime``).
    shape
        ``(ny, nx)`` in pixels.
    dtype
        Wire dtype string, one of :data:`WIRE_DTYPES`.
    kind
        :class:`FrameKind`.
    band
        ``H``, ``K`` or ``Ks``.
    pixscale_arcsec
        Pixel scale, arcsec per pixel (wire key ``pixscale``).
    focus_nm
        True focus in nm RMS, only known to simulators and ramp replays.
    source
        Optional name of the source.
    """

    seq: int
    t: float
    exptime_s: float
    shape: tuple[int, int]
    dtype: str
    kind: FrameKind
    band: str
    pixscale_arcsec: float
    focus_nm: float | None = None
    source: str | None = None
    v: int = PROTOCOL_VERSION

    @property
    def nbytes(self) -> int:
        """Expected size of the pixel part, bytes."""
        return self.shape[0] * self.shape[1] * np.dtype(self.dtype).itemsize

    def to_wire(self) -> dict[str, Any]:
        """The header as the MessagePack map the protocol names."""
        m: dict[str, Any] = {
            "v": self.v,
            "seq": self.seq,
            "t": float(self.t),
            "exptime": float(self.exptime_s),
            "shape": [int(self.shape[0]), int(self.shape[1])],
            "dtype": self.dtype,
            "kind": str(self.kind),
            "band": self.band,
            "pixscale": float(self.pixscale_arcsec),
        }
        if self.focus_nm is not None:
            m["focus_nm"] = float(self.focus_nm)
        if self.source is not None:
            m["source"] = self.source
        return m

    @classmethod
    def from_wire(cls, m: Mapping[str, Any]) -> FrameHeader:
        """Validate a decoded header map; raises :class:`ProtocolError`."""
        fast = _header_fast(m)
        return fast if fast is not None else _header_checked(m)


def _header_checked(m: Mapping[str, Any]) -> FrameHeader:
    """The general header checks, each failure a :class:`ProtocolError` with its reason."""
    _version(m)
    seq = required(m, "seq", int)
    if seq < 0:
        raise ProtocolError("value", f"seq must be >= 0, got {seq}")
    t = float(required(m, "t", NUMBER))
    if not math.isfinite(t):
        raise ProtocolError("value", f"t must be a finite time, got {t}")
    exptime = float(required(m, "exptime", NUMBER))
    if not exptime > 0 or not math.isfinite(exptime):
        raise ProtocolError("value", f"exptime must be > 0, got {exptime}")
    shape = required(m, "shape", (list, tuple))
    if (
        len(shape) != 2
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in shape)
        or min(shape) < 1
    ):
        raise ProtocolError("shape", f"shape must be [ny, nx] of positive ints, got {shape!r}")
    dtype = required(m, "dtype", str)
    if dtype not in WIRE_DTYPES:
        raise ProtocolError("dtype", f"dtype {dtype!r} is not one of {sorted(WIRE_DTYPES)}")
    kind_s = required(m, "kind", str)
    try:
        kind = FrameKind(kind_s)
    except ValueError:
        raise ProtocolError("kind", f"kind {kind_s!r} is not object or background") from None
    band = required(m, "band", str)
    if band not in BANDS:
        raise ProtocolError("band", f"band {band!r} is not H, K or Ks")
    pixscale = float(required(m, "pixscale", NUMBER))
    if not pixscale > 0 or not math.isfinite(pixscale):
        raise ProtocolError("value", f"pixscale must be > 0, got {pixscale}")
    focus = optional(m, "focus_nm", NUMBER)
    source = optional(m, "source", str)
    return FrameHeader(
        seq=seq,
        t=t,
        exptime_s=exptime,
        shape=(int(shape[0]), int(shape[1])),
        dtype=dtype,
        kind=kind,
        band=band,
        pixscale_arcsec=pixscale,
        focus_nm=None if focus is None else float(focus),
        source=source,
    )


_KIND_BY_NAME: Final[dict[str, FrameKind]] = {k.value: k for k in FrameKind}


def _header_fast(m: Mapping[str, Any]) -> FrameHeader | None:
    """:meth:`FrameHeader.from_wire` for the usual header, in a few exact type tests.

    The daemon decodes every frame, so the common case (msgpack floats for
    ``t``, ``exptime`` and ``pixscale``, ints in a list for ``shape``) skips the
    general checks. It returns a header only where the general checks would
    accept the same map with the same values, and None in every other case
    (ints for floats, tuples, anything invalid), which then goes through the
    general checks and gets their precise rejection reason.
    """
    get = m.get
    v, seq, t, exptime, shape = get("v"), get("seq"), get("t"), get("exptime"), get("shape")
    dtype, kind, band, pixscale = get("dtype"), get("kind"), get("band"), get("pixscale")
    focus, source = get("focus_nm"), get("source")
    # type(x) is int rejects bool (an int subclass), as the general checks do
    if not (
        type(v) is int
        and v == PROTOCOL_VERSION
        and type(seq) is int
        and seq >= 0
        and type(t) is float
        and -math.inf < t < math.inf
        and type(exptime) is float
        and 0.0 < exptime < math.inf
        and type(pixscale) is float
        and 0.0 < pixscale < math.inf
        and type(shape) is list
        and len(shape) == 2
        and type(shape[0]) is int
        and type(shape[1]) is int
        and shape[0] >= 1
        and shape[1] >= 1
        and type(dtype) is str
        and dtype in WIRE_DTYPES
        and type(kind) is str
        and kind in _KIND_BY_NAME
        and type(band) is str
        and band in BANDS
        # an explicit nil is a wrong type: the general checks give its reason
        and (type(focus) is float or (focus is None and "focus_nm" not in m))
        and (type(source) is str or (source is None and "source" not in m))
    ):
        return None
    return FrameHeader(
        seq=seq,
        t=t,
        exptime_s=exptime,
        shape=(shape[0], shape[1]),
        dtype=dtype,
        kind=_KIND_BY_NAME[kind],
        band=band,
        pixscale_arcsec=pixscale,
        focus_nm=focus,
        source=source,
    )


def encode_frame(header: FrameHeader, pixels: npt.NDArray[Any]) -> list[bytes]:
    """Build the three-part frame message.

    ``pixels`` is converted to ``header.dtype`` (C order) if it is not already.
    The header is checked as a receiver checks it (:class:`ProtocolError`),
    so no sender can put an invalid header on the wire.
    """
    wire = header.to_wire()
    if _header_fast(wire) is None:
        _header_checked(wire)
    arr = np.ascontiguousarray(pixels, dtype=np.dtype(header.dtype))
    if arr.shape != header.shape:
        raise ValueError(f"pixels have shape {arr.shape}, header says {header.shape}")
    return [TOPIC_FRAME, pack(wire), arr.tobytes()]


def decode_frame(parts: Sequence[bytes]) -> tuple[FrameHeader, npt.NDArray[Any]]:
    """Parse and validate a received frame message.

    Returns the header and a read-only ``(ny, nx)`` view of the pixels in
    their wire dtype. NaN/inf pixels raise ``ProtocolError("nonfinite")``.
    """
    if len(parts) != 3:
        raise ProtocolError("parts", f"frame message has {len(parts)} parts, want 3")
    if bytes(parts[0]) != TOPIC_FRAME:
        raise ProtocolError("topic", f"topic {bytes(parts[0])[:32]!r} is not trick.frame")
    header = FrameHeader.from_wire(unpack_map(bytes(parts[1]), "frame header"))
    raw = parts[2]
    if len(raw) != header.nbytes:
        raise ProtocolError(
            "size",
            f"pixel part has {len(raw)} bytes, shape {list(header.shape)} x {header.dtype} "
            f"needs {header.nbytes}",
        )
    pixels = np.frombuffer(raw, dtype=np.dtype(header.dtype)).reshape(header.shape)
    if pixels.dtype.kind == "f":
        if not np.isfinite(pixels).all():
            raise ProtocolError("nonfinite", "frame has NaN or inf pixels")
        # the daemon computes in float32: a <f8 pixel beyond its range would become inf
        # max and min, not abs(): no copy of the frame
        if (
            pixels.dtype.itemsize > 4
            and pixels.size
            and (pixels.max() > _F32_MAX or pixels.min() < -_F32_MAX)
        ):
            raise ProtocolError("nonfinite", "frame has pixels beyond the float32 range")
    return header, pixels


def peek_frame_identity(parts: Sequence[bytes]) -> tuple[int, FrameKind] | None:
    """``(seq, kind)`` of a frame message that :func:`decode_frame` rejected, if it has them.

    A frame whose pixels are bad (wrong byte count, NaN or inf), or whose
    header is a map with a valid ``seq`` and ``kind`` but another key wrong
    (a band the protocol does not know, ``exptime`` 0, ...), still says which
    frame it is: the daemon tracks its ``seq`` (it arrived, so it is not
    lost) and publishes a rejected ``focus.estimate`` for an object frame.
    Returns None when the header is not a map or lacks a valid ``seq`` or
    ``kind``: such a message is only counted.
    """
    if len(parts) < 2:
        return None
    try:
        m = unpack_map(bytes(parts[1]), "frame header")
    except ProtocolError:
        return None
    seq, kind = m.get("seq"), m.get("kind")
    # type() is int rejects bool, as the header checks do
    if type(seq) is not int or seq < 0 or type(kind) is not str or kind not in _KIND_BY_NAME:
        return None
    return seq, _KIND_BY_NAME[kind]


# --------------------------------------------------------------------------- daemon output


@dataclass(frozen=True, slots=True)
class EstimateMsg:
    """``focus.estimate``: one per accepted or rejected object frame (protocol section 2).

    Attributes
    ----------
    frame_seq
        ``seq`` of the frame this estimate is for.
    t
        When the estimate was published, s since the Unix epoch (UTC).
    accepted
        Whether the frame was accepted (its estimate went to the loop).
    reason
        Why the frame was rejected (a ``focusloop_frames_rejected_total``
        reason); None when accepted.
    estimate_nm
        Focus after the range guard, nm RMS (in the frame's band); None when rejected.
    raw_estimate_nm
        The model's output before the guard, nm RMS; None when rejected.
    latency_s
        From the frame's receipt by the daemon to this message's publish, s.
    v
        Protocol version, :data:`PROTOCOL_VERSION`.
    """

    frame_seq: int
    t: float
    accepted: bool
    reason: str | None
    estimate_nm: float | None
    raw_estimate_nm: float | None
    latency_s: float
    v: int = PROTOCOL_VERSION

    def to_wire(self) -> dict[str, Any]:
        """The message as the MessagePack map the protocol names."""
        return {
            "v": self.v,
            "frame_seq": int(self.frame_seq),
            "t": float(self.t),
            "accepted": bool(self.accepted),
            "reason": self.reason,
            "estimate_nm": None if self.estimate_nm is None else float(self.estimate_nm),
            "raw_estimate_nm": (
                None if self.raw_estimate_nm is None else float(self.raw_estimate_nm)
            ),
            "latency_s": float(self.latency_s),
        }

    @classmethod
    def from_wire(cls, m: Mapping[str, Any]) -> EstimateMsg:
        """Validate a decoded ``focus.estimate`` map; raises :class:`ProtocolError`."""
        est = _nullable(m, "estimate_nm", NUMBER)
        raw = _nullable(m, "raw_estimate_nm", NUMBER)
        return cls(
            v=_version(m),
            frame_seq=required(m, "frame_seq", int),
            t=float(required(m, "t", NUMBER)),
            accepted=required(m, "accepted", bool),
            reason=_nullable(m, "reason", str),
            estimate_nm=None if est is None else float(est),
            raw_estimate_nm=None if raw is None else float(raw),
            latency_s=float(required(m, "latency_s", NUMBER)),
        )


@dataclass(frozen=True, slots=True)
class OffsetMsg:
    """``focus.offset``: one per loop update (every N accepted frames; protocol section 2).

    Attributes
    ----------
    seq
        Update counter, +1 per message (kept across restarts in the state file).
    t
        When the update was published, s since the Unix epoch (UTC).
    state
        The loop's effective state (:class:`LoopState`).
    estimate_nm
        Sigma-clipped mean of the window's accepted estimates, nm RMS.
    estimate_err_nm
        Its standard error, nm RMS.
    frames_used
        Accepted frames in the window.
    frames_rejected
        Object frames of the window that were rejected.
    first_frame_seq, last_frame_seq
        ``seq`` of the window's first and last object frames that reached the
        loop (-1 before any has).
    delta_nm
        Change of the offset by this update, nm RMS (0 unless ``closed``).
    offset_nm
        The accumulated focus offset to apply, nm RMS.
    sodium_km
        The sodium-altitude change equivalent to ``offset_nm``, km.
    guards
        The guards that acted in this update (:class:`Guard` values).
    model
        Identifier of the model (first 12 hex digits of its sha256).
    v
        Protocol version, :data:`PROTOCOL_VERSION`.
    """

    seq: int
    t: float
    state: LoopState
    estimate_nm: float
    estimate_err_nm: float
    frames_used: int
    frames_rejected: int
    first_frame_seq: int
    last_frame_seq: int
    delta_nm: float
    offset_nm: float
    sodium_km: float
    guards: tuple[str, ...]
    model: str
    v: int = PROTOCOL_VERSION

    def to_wire(self) -> dict[str, Any]:
        """The message as the MessagePack map the protocol names."""
        return {
            "v": self.v,
            "seq": int(self.seq),
            "t": float(self.t),
            "state": str(self.state),
            "estimate_nm": float(self.estimate_nm),
            "estimate_err_nm": float(self.estimate_err_nm),
            "frames_used": int(self.frames_used),
            "frames_rejected": int(self.frames_rejected),
            "first_frame_seq": int(self.first_frame_seq),
            "last_frame_seq": int(self.last_frame_seq),
            "delta_nm": float(self.delta_nm),
            "offset_nm": float(self.offset_nm),
            "sodium_km": float(self.sodium_km),
            "guards": [str(g) for g in self.guards],
            "model": self.model,
        }

    @classmethod
    def from_wire(cls, m: Mapping[str, Any]) -> OffsetMsg:
        """Validate a decoded ``focus.offset`` map; raises :class:`ProtocolError`."""
        state_s = required(m, "state", str)
        try:
            state = LoopState(state_s)
        except ValueError:
            raise ProtocolError("value", f"state {state_s!r} is not open, closed or hold") from None
        guards = required(m, "guards", (list, tuple))
        if not all(isinstance(g, str) for g in guards):
            raise ProtocolError("type", "guards must be a list of str")
        return cls(
            v=_version(m),
            seq=required(m, "seq", int),
            t=float(required(m, "t", NUMBER)),
            state=state,
            estimate_nm=float(required(m, "estimate_nm", NUMBER)),
            estimate_err_nm=float(required(m, "estimate_err_nm", NUMBER)),
            frames_used=required(m, "frames_used", int),
            frames_rejected=required(m, "frames_rejected", int),
            first_frame_seq=required(m, "first_frame_seq", int),
            last_frame_seq=required(m, "last_frame_seq", int),
            delta_nm=float(required(m, "delta_nm", NUMBER)),
            offset_nm=float(required(m, "offset_nm", NUMBER)),
            sodium_km=float(required(m, "sodium_km", NUMBER)),
            guards=tuple(guards),
            model=required(m, "model", str),
        )


def encode_estimate(msg: EstimateMsg) -> list[bytes]:
    """Two-part ``focus.estimate`` message."""
    return [TOPIC_ESTIMATE, pack(msg.to_wire())]


def encode_offset(msg: OffsetMsg) -> list[bytes]:
    """Two-part ``focus.offset`` message."""
    return [TOPIC_OFFSET, pack(msg.to_wire())]


def decode_published(parts: Sequence[bytes]) -> EstimateMsg | OffsetMsg:
    """Parse a message from the daemon's PUB socket (for clients and tests)."""
    if len(parts) != 2:
        raise ProtocolError("parts", f"published message has {len(parts)} parts, want 2")
    topic = bytes(parts[0])
    body = unpack_map(bytes(parts[1]), topic.decode(errors="replace"))
    if topic == TOPIC_ESTIMATE:
        return EstimateMsg.from_wire(body)
    if topic == TOPIC_OFFSET:
        return OffsetMsg.from_wire(body)
    raise ProtocolError("topic", f"unknown topic {topic[:32]!r}")


def decode_offset(parts: Sequence[bytes]) -> OffsetMsg:
    """Parse a ``focus.offset`` message (the bench simulator applies it)."""
    msg = decode_published(parts)
    if not isinstance(msg, OffsetMsg):
        raise ProtocolError("topic", "expected focus.offset")
    return msg
