"""The live bench on loopback: pacing, truth in headers, applied offsets, backgrounds, truth log."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from test_e2e_support import OracleStream, loopback

from service.control_protocol import Command, ControlRequest, decode_reply, encode_request
from service.protocol import (
    TOPIC_FRAME,
    FrameKind,
    LoopState,
    OffsetMsg,
    decode_frame,
    encode_offset,
)
from service.sodium import sodium_focus_nm
from sim_bench.drift import DriftConfig, DriftKind, make_drift
from sim_bench.live import LiveBench, LiveConfig
from sim_bench.live_sockets import open_sockets
from sim_bench.truthlog import TruthLog, read_truth_log


def _offset(offset_nm: float, seq: int = 0) -> list[bytes]:
    return encode_offset(
        OffsetMsg(
            seq=seq,
            t=time.time(),
            state=LoopState.CLOSED,
            estimate_nm=0.0,
            estimate_err_nm=1.0,
            frames_used=10,
            frames_rejected=0,
            first_frame_seq=0,
            last_frame_seq=9,
            delta_nm=0.0,
            offset_nm=offset_nm,
            sodium_km=0.0,
            guards=(),
            model="abc",
        )
    )


class _Rig:
    """A bench in a thread, a frame subscriber, an offset publisher and a control client."""

    def __init__(self, tmp_path: Path, **cfg: Any) -> None:
        self.ctx = zmq.Context()
        self.config = LiveConfig(
            frames_endpoint=loopback(),
            offsets_endpoint=loopback(),
            control_endpoint=loopback(),
            startup_delay_s=0.0,
            **cfg,
        )
        self.offsets = self.ctx.socket(zmq.PUB)
        assert self.config.offsets_endpoint is not None
        self.offsets.bind(self.config.offsets_endpoint)
        self.sockets = open_sockets(self.ctx, self.config)
        self.frames = self.ctx.socket(zmq.SUB)
        self.frames.setsockopt(zmq.SUBSCRIBE, TOPIC_FRAME)
        self.frames.connect(self.config.frames_endpoint)
        self.truth_path = tmp_path / "truth.csv"
        self._truth_file = self.truth_path.open("w", newline="")
        drift = make_drift(
            DriftConfig(kind=DriftKind.RAMP, start_km=89.5, rate_km_per_hour=3.6),
            rng=np.random.default_rng(0),
        )
        self.bench = LiveBench(
            config=self.config,
            stream=OracleStream(np.random.default_rng(0)),
            drift=drift,
            sockets=self.sockets,
            truth=TruthLog(self._truth_file),
        )
        self.stop = threading.Event()
        time.sleep(0.3)  # slow joiner: let the SUB sockets connect
        self.thread = threading.Thread(target=self.bench.run, args=(self.stop,), daemon=True)
        self.thread.start()

    def recv(self, n: int, timeout_s: float = 10.0) -> list[tuple[Any, Any]]:
        out: list[tuple[Any, Any]] = []
        t_end = time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < t_end:
            if self.frames.poll(100):
                out.append(decode_frame(self.frames.recv_multipart()))
        return out

    def control(self, req: ControlRequest) -> dict[str, Any]:
        s = self.ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        assert self.config.control_endpoint is not None
        s.connect(self.config.control_endpoint)
        s.send(encode_request(req))
        assert s.poll(5000), "bench did not answer"
        reply = decode_reply(s.recv())
        s.close()
        return reply

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self._truth_file.close()
        for s in (self.offsets, self.frames):
            s.close(0)
        self.sockets.close()
        self.ctx.term()


@pytest.fixture
def rig(tmp_path: Path) -> Any:
    r = _Rig(tmp_path, rate_hz=50.0, time_compression=100.0)
    yield r
    r.close()


def test_frames_are_paced_and_carry_the_true_focus(rig: _Rig) -> None:
    t0 = time.monotonic()
    frames = rig.recv(50)
    elapsed = time.monotonic() - t0
    assert len(frames) == 50
    # 50 frames at 50 Hz: about one second (the first may have been in flight); paced,
    # so never faster than the rate (a slower machine may take longer: not asserted)
    assert elapsed > 0.7
    seqs = [h.seq for h, _ in frames]
    assert seqs == list(range(seqs[0], seqs[0] + 50))
    h, pix = frames[-1]
    assert h.kind is FrameKind.OBJECT and h.band == "H" and h.dtype == "<u2"
    assert pix.shape == (32, 32) and h.source == "sim-bench"
    # the layer starts at 89.5 km (positive focus) and rises at 3.6 km/h x 100 (time
    # compression) = 0.1 km/s; near 89.5 km that is -d(focus)/dh * 0.1 km/s of focus per s
    focus = np.array([h.focus_nm for h, _ in frames])
    assert focus[0] > 200.0
    assert np.all(np.diff(focus) < 0)
    slope_nm_per_s = float(sodium_focus_nm(89_550.0) - sodium_focus_nm(89_450.0)) / 1.0
    measured = (focus[-1] - focus[0]) / (frames[-1][0].t - frames[0][0].t)
    assert measured == pytest.approx(slope_nm_per_s, rel=0.1)
    assert abs(h.t - time.time()) < 2.0


def test_offsets_from_the_daemon_are_subtracted(rig: _Rig, tmp_path: Path) -> None:
    rig.recv(5)
    for i in range(3):  # PUB/SUB may drop the first message while connecting
        rig.offsets.send_multipart(_offset(250.0, i))
        time.sleep(0.1)
    frames = rig.recv(20)
    rows = read_truth_log(rig.truth_path)
    assert rig.bench.offset_nm == 250.0
    last = frames[-1][0]
    row = rows.seq.tolist().index(last.seq) if last.seq in rows.seq else None
    assert row is not None
    assert rows.offset_nm[row] == pytest.approx(250.0)
    assert rows.residual_focus_nm[row] == pytest.approx(rows.sodium_focus_nm[row] - 250.0, abs=0.01)
    assert last.focus_nm == pytest.approx(rows.residual_focus_nm[row], abs=0.01)


def test_background_on_request(rig: _Rig) -> None:
    rig.recv(3)
    reply = rig.control(ControlRequest(cmd=Command.BACKGROUND, frames=7))
    assert reply["ok"] and reply["frames"] == 7
    frames = rig.recv(30)
    kinds = [h.kind for h, _ in frames]
    assert kinds.count(FrameKind.BACKGROUND) == 7
    first = kinds.index(FrameKind.BACKGROUND)
    assert kinds[first : first + 7] == [FrameKind.BACKGROUND] * 7
    bg = [(h, p) for h, p in frames if h.kind is FrameKind.BACKGROUND]
    assert all(h.focus_nm is None for h, _ in bg)
    # a background has no star: its peak is near the bias
    assert max(int(p.max()) for _, p in bg) < 1100
    status = rig.control(ControlRequest(cmd=Command.STATUS))
    assert status["ok"] and status["seq"] > 0
    refused = rig.control(ControlRequest(cmd=Command.CLOSE))
    assert not refused["ok"] and "background" in refused["error"]


def test_periodic_background_bursts_and_duration(tmp_path: Path) -> None:
    r = _Rig(tmp_path, rate_hz=100.0, background_every_s=0.5, background_frames=3, duration_s=1.2)
    try:
        frames = r.recv(200, timeout_s=3.0)
        r.thread.join(3.0)
        assert not r.thread.is_alive(), "the bench did not stop after duration_s"
    finally:
        r.close()
    n_bg = sum(h.kind is FrameKind.BACKGROUND for h, _ in frames)
    assert n_bg in (6, 9)  # bursts at 0, 0.5 and maybe 1.0 s, 3 frames each
    rows = read_truth_log(r.truth_path)
    # one truth row per object frame, none for backgrounds
    objects = [h.seq for h, _ in frames if h.kind is FrameKind.OBJECT]
    assert set(objects) <= set(rows.seq.tolist())
    assert not {h.seq for h, _ in frames if h.kind is FrameKind.BACKGROUND} & set(rows.seq.tolist())
