"""The live bench's control socket counts, and its out-of-range sodium warning.

Added for the 2026-12-15 mutation audit of sim_bench (round 1), finding 5 (L7 and L8
in ``sim_bench/live.py``)
and the low finding L12. Two ``background`` requests must add up (5 then 4 is 9 background
frames, not 4); ``status`` must count ignored offsets as messages, not as kinds of problem;
and a sodium layer outside the training range is reported once, not in every frame.
In-memory sockets, no ports and no sleeping.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import pytest
import zmq
from test_e2e_support import OracleStream
from test_live_bench import _offset
from test_live_robustness import _Inbox

from service.control_protocol import Command, ControlRequest, decode_reply, encode_request
from service.protocol import FrameKind, decode_frame
from service.sodium import sodium_focus_nm
from sim_bench.drift import ConstantDrift, in_sodium_range
from sim_bench.live import LiveBench, LiveConfig
from sim_bench.live_sockets import BenchSockets

IN_RANGE_M = 89_500.0
OUT_OF_RANGE_M = 95_000.0  # inside the 80-100 km layer, outside the 88-92 km training range
UNDECODABLE = [b"focus.offset", b"\x81\xa1v\x01"]  # a map without the required keys


class _Rep:
    """The control REP socket holding queued requests; answers are decoded into ``replies``."""

    def __init__(self, requests: Sequence[ControlRequest]) -> None:
        self.requests: deque[bytes] = deque(encode_request(r) for r in requests)
        self.replies: list[dict[str, Any]] = []

    def poll(self, timeout: int = 0) -> int:
        return zmq.POLLIN if self.requests else 0

    def recv(self) -> bytes:
        return self.requests.popleft()

    def send(self, raw: bytes) -> None:
        self.replies.append(decode_reply(raw))

    def close(self, linger: int | None = None) -> None:
        pass


class _Frames:
    """The frames PUB socket: records the kind of each frame."""

    def __init__(self) -> None:
        self.kinds: list[FrameKind] = []

    def send_multipart(self, parts: list[bytes]) -> None:
        header, _pixels = decode_frame(parts)
        self.kinds.append(header.kind)

    def close(self, linger: int | None = None) -> None:
        pass


def _bench(
    *,
    requests: Sequence[ControlRequest] = (),
    offsets: Sequence[list[bytes]] = (),
    altitude_m: float = IN_RANGE_M,
) -> tuple[LiveBench, _Rep, _Frames]:
    rep, frames = _Rep(requests), _Frames()
    sockets = BenchSockets(
        frames=cast(Any, frames), offsets=cast(Any, _Inbox(offsets)), control=cast(Any, rep)
    )
    bench = LiveBench(
        config=LiveConfig(),
        stream=OracleStream(np.random.default_rng(0)),
        drift=ConstantDrift(altitude_m=altitude_m),
        sockets=sockets,
    )
    return bench, rep, frames


def test_two_background_requests_add_up() -> None:
    """BACKGROUND 5 then 4 before the next frame: 9 background frames, not one burst of 4.

    The daemon may ask again while a burst is pending (a retry, two clients); dropping the
    first request would leave it waiting for frames that never come.
    """
    bench, rep, frames = _bench(
        requests=[
            ControlRequest(cmd=Command.BACKGROUND, frames=5),
            ControlRequest(cmd=Command.BACKGROUND, frames=4),
            ControlRequest(cmd=Command.STATUS),
        ]
    )
    for _ in range(3):
        bench.poll_control()  # one request per call
    assert [r["ok"] for r in rep.replies] == [True, True, True]
    assert [r.get("frames") for r in rep.replies[:2]] == [5, 4]
    assert rep.replies[2]["pending_backgrounds"] == 9
    for _ in range(12):
        bench.step(0.0)
    assert frames.kinds == [FrameKind.BACKGROUND] * 9 + [FrameKind.OBJECT] * 3
    assert bench.pending_backgrounds == 0


def test_status_counts_every_ignored_offset_message() -> None:
    """Three NaN offsets and two undecodable messages: status says 5 ignored, not 2 kinds."""
    bench, rep, _frames = _bench(
        requests=[ControlRequest(cmd=Command.STATUS)],
        offsets=[_offset(math.nan, i) for i in range(3)] + [UNDECODABLE, UNDECODABLE],
    )
    bench.poll_offsets()
    bench.poll_control()
    assert dict(bench.offsets_ignored) == {"non-finite": 3, "invalid": 2}
    assert len(rep.replies) == 1 and rep.replies[0]["ok"]
    assert rep.replies[0]["offsets_ignored"] == 5
    assert bench.offset_nm == 0.0  # none was applied


def test_out_of_range_sodium_is_warned_about_once(caplog: pytest.LogCaptureFixture) -> None:
    """A layer outside the training range is logged on the first frame only, not per frame."""
    assert not in_sodium_range(float(sodium_focus_nm(OUT_OF_RANGE_M)))
    bench, _rep, frames = _bench(altitude_m=OUT_OF_RANGE_M)
    with caplog.at_level(logging.WARNING, logger="sim_bench.live"):
        for _ in range(5):
            bench.step(0.0)
    assert len(frames.kinds) == 5
    range_warnings = [r for r in caplog.records if "training range" in r.getMessage()]
    assert len(range_warnings) == 1


def test_in_range_sodium_is_not_warned_about(caplog: pytest.LogCaptureFixture) -> None:
    """The control case: a layer at 89.5 km gives no range warning at all."""
    bench, _rep, _frames = _bench(altitude_m=IN_RANGE_M)
    with caplog.at_level(logging.WARNING, logger="sim_bench.live"):
        for _ in range(5):
            bench.step(0.0)
    assert not [r for r in caplog.records if "training range" in r.getMessage()]
