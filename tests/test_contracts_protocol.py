"""The wire protocol's schema: round trips and every rejection reason."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from service import control_protocol as CP
from service import protocol as P

_DROP = object()  # marks a key to delete


def _header(**kw: object) -> P.FrameHeader:
    base: dict[str, object] = {
        "seq": 7,
        "t": 1.7e9,
        "exptime_s": 0.01,
        "shape": (4, 6),
        "dtype": "<u2",
        "kind": P.FrameKind.OBJECT,
        "band": "H",
        "pixscale_arcsec": 0.0467,
    }
    base.update(kw)
    return P.FrameHeader(**base)  # type: ignore[arg-type]


def _wire(**override: object) -> dict[str, object]:
    m = _header().to_wire()
    m.update(override)
    return m


def _parts(header_map: dict[str, object], pixels: bytes | None = None) -> list[bytes]:
    raw = pixels if pixels is not None else np.zeros((4, 6), "<u2").tobytes()
    return [P.TOPIC_FRAME, msgpack.packb(header_map), raw]


@pytest.mark.parametrize("dtype", sorted(P.WIRE_DTYPES))
def test_frame_round_trip_every_dtype(dtype: str) -> None:
    h = _header(dtype=dtype, focus_nm=-123.5, source="test")
    px = (np.arange(24).reshape(4, 6) * 3).astype(dtype)
    got_h, got_px = P.decode_frame(P.encode_frame(h, px))
    assert got_h == h
    np.testing.assert_array_equal(got_px, px)
    assert got_px.dtype == np.dtype(dtype)


def test_frame_wire_keys_are_the_protocol_names() -> None:
    m = _header(focus_nm=1.0).to_wire()
    assert set(m) == {
        "v", "seq", "t", "exptime", "shape", "dtype", "kind", "band", "pixscale", "focus_nm",
    }  # fmt: skip
    assert m["shape"] == [4, 6] and m["v"] == 1


def test_unknown_keys_are_ignored() -> None:
    h, _ = P.decode_frame(_parts(_wire(future_key={"a": 1})))
    assert h.seq == 7


@pytest.mark.parametrize(
    ("parts", "reason"),
    [
        ([P.TOPIC_FRAME, msgpack.packb(_wire())], "parts"),
        ([*_parts(_wire()), b"extra"], "parts"),
        ([P.TOPIC_FRAME, b"\xc1not msgpack", b""], "header"),
        ([P.TOPIC_FRAME, msgpack.packb([1, 2]), b""], "header"),
        ([b"other", msgpack.packb(_wire()), b""], "topic"),
    ],
)
def test_structural_rejections(parts: list[bytes], reason: str) -> None:
    with pytest.raises(P.ProtocolError) as exc:
        P.decode_frame(parts)
    assert exc.value.reason == reason


@pytest.mark.parametrize(
    ("override", "reason"),
    [
        ({"v": 2}, "version"),
        ({"seq": "7"}, "type"),
        ({"seq": -1}, "value"),
        ({"exptime": 0.0}, "value"),
        ({"shape": [4]}, "shape"),
        ({"shape": [4, 0]}, "shape"),
        ({"shape": [4.0, 6]}, "shape"),
        ({"dtype": ">u2"}, "dtype"),
        ({"dtype": "<u8"}, "dtype"),
        ({"kind": "flat"}, "kind"),
        ({"band": "J"}, "band"),
        ({"pixscale": -0.05}, "value"),
        ({"pixscale": True}, "type"),
        ({"focus_nm": "12"}, "type"),
        # "float, optional": absent is fine, an explicit nil is a wrong type
        ({"focus_nm": None}, "type"),
        ({"source": None}, "type"),
    ],
)
def test_header_rejections(override: dict[str, object], reason: str) -> None:
    with pytest.raises(P.ProtocolError) as exc:
        P.decode_frame(_parts(_wire(**override)))
    assert exc.value.reason == reason


def test_missing_key_is_rejected() -> None:
    m = _wire()
    del m["band"]
    with pytest.raises(P.ProtocolError) as exc:
        P.decode_frame(_parts(m))
    assert exc.value.reason == "missing"


def test_byte_count_must_match_shape_times_dtype() -> None:
    for n_pixels in (23, 25):  # one short of the header's 4 x 6, and one over
        with pytest.raises(P.ProtocolError) as exc:
            P.decode_frame(_parts(_wire(), np.zeros(n_pixels, "<u2").tobytes()))
        assert exc.value.reason == "size"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_pixels_are_rejected(bad: float) -> None:
    px = np.ones((4, 6), "<f4")
    px[2, 3] = bad
    with pytest.raises(P.ProtocolError) as exc:
        P.decode_frame(P.encode_frame(_header(dtype="<f4"), px))
    assert exc.value.reason == "nonfinite"


def _rejected_estimate() -> P.EstimateMsg:
    return P.EstimateMsg(
        frame_seq=3,
        t=10.0,
        accepted=False,
        reason="low_flux",
        estimate_nm=None,
        raw_estimate_nm=None,
        latency_s=0.001,
    )


def test_published_messages_round_trip() -> None:
    est = _rejected_estimate()
    assert P.decode_published(P.encode_estimate(est)) == est
    off = P.OffsetMsg(
        seq=1,
        t=11.0,
        state=P.LoopState.CLOSED,
        estimate_nm=12.0,
        estimate_err_nm=1.5,
        frames_used=10,
        frames_rejected=2,
        first_frame_seq=0,
        last_frame_seq=11,
        delta_nm=3.0,
        offset_nm=3.0,
        sodium_km=-0.01,
        guards=("range_clip",),
        model="0123456789ab",
    )
    assert P.decode_offset(P.encode_offset(off)) == off
    assert set(off.to_wire()) >= {"first_frame_seq", "last_frame_seq", "sodium_km", "guards"}


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"v": 7}, "version"),
        ({"reason": _DROP}, "missing"),  # "str or nil" is required, nil or not
        ({"estimate_nm": _DROP}, "missing"),
        ({"raw_estimate_nm": _DROP}, "missing"),
        ({"estimate_nm": "1.0"}, "type"),
        ({"accepted": 1}, "type"),
    ],
)
def test_published_estimate_rejections(change: dict[str, object], reason: str) -> None:
    m = _rejected_estimate().to_wire()
    for key, value in change.items():
        if value is _DROP:
            del m[key]
        else:
            m[key] = value
    with pytest.raises(P.ProtocolError) as exc:
        P.decode_published([P.TOPIC_ESTIMATE, msgpack.packb(m)])
    assert exc.value.reason == reason


def test_control_requests() -> None:
    req = CP.decode_request(CP.encode_request(CP.ControlRequest(cmd=CP.Command.SET, gain=0.5)))
    assert req.cmd is CP.Command.SET and req.gain == 0.5 and req.frames_per_update is None
    assert CP.decode_request(msgpack.packb({"cmd": "status", "x": 1})).cmd is CP.Command.STATUS
    # the gain's upper bound is inclusive (0 < gain <= 1)
    assert CP.decode_request(msgpack.packb({"cmd": "set", "gain": 1.0})).gain == 1.0
    bad = [
        (b"\xc1", "header"),
        (msgpack.packb({"nocmd": 1}), "missing"),
        (msgpack.packb({"cmd": "explode"}), "cmd"),
        (msgpack.packb({"cmd": "set"}), "value"),
        (msgpack.packb({"cmd": "set", "gain": 0.0}), "value"),
        (msgpack.packb({"cmd": "set", "gain": 1.5}), "value"),
        (msgpack.packb({"cmd": "set", "frames_per_update": 0}), "value"),
        (msgpack.packb({"cmd": "set", "gain": None, "frames_per_update": 3}), "type"),
        (msgpack.packb({"cmd": "background"}), "missing"),
        (msgpack.packb({"cmd": "background", "frames": 0}), "value"),
    ]
    for raw, reason in bad:
        with pytest.raises(P.ProtocolError) as exc:
            CP.decode_request(raw)
        assert exc.value.reason == reason, raw


def test_reply_has_error_only_when_not_ok() -> None:
    assert CP.decode_reply(CP.encode_reply(True, state="open")) == {"ok": True, "state": "open"}
    err = CP.decode_reply(CP.encode_reply(False, "gain out of range"))
    assert err == {"ok": False, "error": "gain out of range"}


def _header_variants() -> list[dict[str, object]]:
    base = _wire(focus_nm=12.5, source="cam")
    out: list[dict[str, object]] = [base, _wire()]
    bad: dict[str, list[object]] = {
        "v": [2, True, 1.0, "1", None],
        "seq": [-1, True, 1.5, "3", None],
        "t": [1700000000, True, "x", None, math.nan],
        "exptime": [0.0, -1.0, math.inf, math.nan, 1, True, None],
        "shape": [(4, 6), [4], [4, 6, 1], [0, 6], [4.0, 6], [True, 6], "4x6", None],
        "dtype": ["<u8", ">u2", b"<u2", ["<u2"], None],
        "kind": ["dark", b"object", None],
        "band": ["J", "h", None],
        "pixscale": [0.0, -0.05, math.inf, math.nan, 1, None],
        "focus_nm": [None, 3, True, "1.0", math.nan],
        "source": [None, 5, b"cam"],
    }
    for key, values in bad.items():
        for value in values:
            m = dict(base)
            if value is None:
                m.pop(key)
            else:
                m[key] = value
            out.append(m)
    return out


@pytest.mark.parametrize("m", _header_variants())
def test_the_fast_header_path_agrees_with_the_general_checks(m: dict[str, object]) -> None:
    # the daemon's fast path may only accept what the general checks accept, equal
    fast = P._header_fast(m)
    try:
        general: P.FrameHeader | None = P._header_checked(m)
    except P.ProtocolError:
        general = None
    if fast is not None:
        # repr, not ==: a NaN focus_nm is not equal to itself
        assert general is not None and repr(fast) == repr(general)
    # and from_wire gives the general answer either way
    if general is None:
        with pytest.raises(P.ProtocolError):
            P.FrameHeader.from_wire(m)
    else:
        assert repr(P.FrameHeader.from_wire(m)) == repr(general)


def test_the_fast_header_path_takes_the_usual_header() -> None:
    m = msgpack.unpackb(msgpack.packb(_wire(focus_nm=1.0, source="sim")), raw=False)
    assert P._header_fast(m) == P._header_checked(m)
