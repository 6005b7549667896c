"""One list of rejection reasons: what decode_frame gives, and what the metrics pre-create."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from service.frames import CHECK_REASONS, DAEMON_REASONS
from service.metrics import REJECT_REASONS, Metrics
from service.protocol import (
    DECODE_REASONS,
    FrameHeader,
    FrameKind,
    ProtocolError,
    decode_frame,
    encode_frame,
)

DOCS = Path(__file__).resolve().parent.parent / "docs"


def _good() -> tuple[dict[str, Any], bytes]:
    header = FrameHeader(
        seq=3,
        t=1.7e9,
        exptime_s=0.01,
        shape=(4, 5),
        dtype="<u2",
        kind=FrameKind.OBJECT,
        band="H",
        pixscale_arcsec=0.05,
    )
    parts = encode_frame(header, np.zeros((4, 5), dtype="<u2"))
    return header.to_wire(), parts[2]


def _message(change: Callable[[dict[str, Any]], None], pixels: bytes | None = None) -> list[bytes]:
    m, px = _good()
    change(m)
    return [b"trick.frame", msgpack.packb(m), px if pixels is None else pixels]


def _float_frame(pixels: np.ndarray) -> list[bytes]:
    m, _ = _good()
    m["dtype"] = "<f4"
    return [b"trick.frame", msgpack.packb(m), pixels.astype("<f4").tobytes()]


# one malformed frame per reason, each the smallest change to a valid one
CASES: dict[str, list[bytes]] = {
    "parts": [b"trick.frame", b""],
    "topic": [b"trick.frames", *(_message(lambda m: None)[1:])],
    "header": [b"trick.frame", b"\xc1", b""],
    "missing": _message(lambda m: m.pop("exptime")),
    "type": _message(lambda m: m.update(seq="3")),
    "version": _message(lambda m: m.update(v=2)),
    "value": _message(lambda m: m.update(exptime=0.0)),
    "shape": _message(lambda m: m.update(shape=[4, 0])),
    "dtype": _message(lambda m: m.update(dtype="<c8")),
    "kind": _message(lambda m: m.update(kind="flat")),
    "band": _message(lambda m: m.update(band="J")),
    "size": _message(lambda m: None, pixels=b"\x00" * 39),
    "nonfinite": _float_frame(np.full((4, 5), np.nan)),
}


def test_the_cases_are_valid_but_for_one_change() -> None:
    m, px = _good()
    header, pixels = decode_frame([b"trick.frame", msgpack.packb(m), px])
    assert header.seq == 3 and pixels.shape == (4, 5)


@pytest.mark.parametrize("reason", sorted(CASES))
def test_decode_frame_gives_each_listed_reason(reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        decode_frame(CASES[reason])
    assert info.value.reason == reason


def test_the_list_is_exactly_the_reasons_decode_gives() -> None:
    assert set(CASES) == set(DECODE_REASONS)
    assert len(DECODE_REASONS) == len(set(DECODE_REASONS))


def test_metrics_pre_create_every_reason_at_zero() -> None:
    registry = CollectorRegistry()
    Metrics(registry)
    for reason in (*DECODE_REASONS, *CHECK_REASONS, *DAEMON_REASONS):
        value = registry.get_sample_value("focusloop_frames_rejected_total", {"reason": reason})
        assert value == 0.0, reason
    assert set(REJECT_REASONS) == {*DECODE_REASONS, *CHECK_REASONS, *DAEMON_REASONS}


def test_daemon_docs_list_the_decode_reasons() -> None:
    text = (DOCS / "daemon.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| decode |"))
    listed = re.search(r"reason \(([^)]*)\)", row)
    assert listed is not None
    assert set(re.findall(r"`([a-z_]+)`", listed.group(1))) == set(DECODE_REASONS)


def test_no_reason_in_the_protocol_module_is_left_off_the_list() -> None:
    # a new ProtocolError reason on the frame path must join DECODE_REASONS, or
    # its series is not pre-created; the control socket's reasons (its own module)
    # label no metric
    service = Path(__file__).resolve().parent.parent / "service"
    source = (service / "protocol.py").read_text()
    raised = set(re.findall(r'ProtocolError\(\s*"([a-z_]+)"', source))
    assert "nonfinite" in raised and "size" in raised  # the scan sees the raises
    assert raised <= set(DECODE_REASONS)
    control = set(
        re.findall(r'ProtocolError\(\s*"([a-z_]+)"', (service / "control_protocol.py").read_text())
    )
    assert "cmd" in control  # and the control module raises its own


def test_the_estimate_gauge_is_nan_before_the_first_estimate() -> None:
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    value = registry.get_sample_value("focusloop_estimate_nm")
    assert value is not None and np.isnan(value)
    metrics.estimate_nm.set(-12.5)
    assert registry.get_sample_value("focusloop_estimate_nm") == -12.5
