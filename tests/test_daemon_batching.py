"""Micro-batching inside the daemon (in-process, inproc sockets, fake session)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq
from conftest import TinyModel
from test_daemon_support import header, inproc_daemon, star_frame

from service import protocol as P
from service.config import DaemonConfig


class CountingSession:
    """Fake session: focus = window sum / 100; records the batch sizes."""

    def __init__(self) -> None:
        self.batches: list[int] = []

    def run(self, output_names: list[str] | None, input_feed: dict[str, Any]) -> list[Any]:
        (x,) = input_feed.values()
        self.batches.append(int(x.shape[0]))
        return [x.sum(axis=(1, 2, 3))[:, None] / 100.0]


def test_waiting_frames_run_in_one_session_call(tiny_model: TinyModel, tmp_path: Path) -> None:
    ctx = zmq.Context()
    cfg = DaemonConfig.model_validate(
        {
            "endpoints": {
                "frames": "inproc://frames",
                "publish": "inproc://out",
                "control": "inproc://ctl",
            },
            "model": {"path": str(tiny_model.path), "max_batch": 32},
            "loop": {"frames_per_update": 10, "initial_state": "closed"},
        }
    )
    session = CountingSession()
    pub = ctx.socket(zmq.PUB)
    pub.bind("inproc://frames")
    d = inproc_daemon(cfg, session, tiny_model.meta, ctx, tmp_path)
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect("inproc://out")
    try:
        frame = star_frame(5000.0).astype("<f4")
        # the SUB's subscription reaches the PUB asynchronously: wait for a probe
        for _ in range(200):
            pub.send_multipart([P.TOPIC_FRAME, P.pack(header(0)), frame.tobytes()])
            if d.source.socket.poll(10):
                break
        d.source.drain(1000)
        for seq in range(1, 41):
            pub.send_multipart([P.TOPIC_FRAME, P.pack(header(seq)), frame.tobytes()])
        time.sleep(0.05)
        batch = d.source.drain(cfg.model.max_batch)
        assert len(batch) == 32
        d.process(batch)
        assert session.batches == [32]  # 32 frames, one inference call
        msgs = []
        while sub.poll(100):
            msgs.append(P.decode_published(sub.recv_multipart()))
        est = [m for m in msgs if isinstance(m, P.EstimateMsg)]
        off = [m for m in msgs if isinstance(m, P.OffsetMsg)]
        assert [m.frame_seq for m in est] == list(range(1, 33))  # arrival order kept
        want = float(np.float32(session_expect(frame)))
        assert all(abs(m.estimate_nm - want) < 1e-3 for m in est if m.estimate_nm is not None)
        assert len(off) == 3 and [o.last_frame_seq for o in off] == [10, 20, 30]
        rest = d.source.drain(cfg.model.max_batch)
        assert len(rest) == 8
        # a frame that trips an unexpected error is dropped and counted; the rest go on
        calls = {"n": 0}
        real = d.background.window
        real_batch = d.background.windows

        def flaky(pixels: Any, window_px: int, resampling: Any = None) -> Any:
            calls["n"] += 1
            if calls["n"] == 3:
                raise RuntimeError("unexpected")
            return real(pixels, window_px, resampling)

        def broken_batch(stack: Any, window_px: int, resampling: Any = None) -> Any:
            raise RuntimeError("unexpected in the batch")

        # the batched call fails, so the daemon redoes the group frame by frame
        d.background.windows = broken_batch
        d.background.window = flaky
        d.process(rest)
        assert session.batches[-1] == 7
        assert d.metrics.frames_rejected.labels(reason="internal")._value.get() == 1
        # protocol.md: one focus.estimate per object frame, the failed one rejected
        est = []
        while sub.poll(100):
            m = P.decode_published(sub.recv_multipart())
            if isinstance(m, P.EstimateMsg):
                est.append(m)
        assert [m.frame_seq for m in est] == list(range(33, 41))
        failed = [m for m in est if not m.accepted]
        assert [(m.frame_seq, m.reason, m.estimate_nm) for m in failed] == [(35, "internal", None)]
        # and an error in the header checks rejects that frame alone, with its seq
        import service.intake as D

        real_check = D.check_header

        def flaky_check(h: Any, *args: Any) -> Any:
            if h.seq in (42, 44):
                raise RuntimeError("unexpected in the checks")
            return real_check(h, *args)

        events: list[str] = []
        real_error = d.log.error

        def record(event: str, **kw: Any) -> Any:
            events.append(event)
            return real_error(event, **kw)

        # the logger object is shared by the daemon's parts: patch its method
        d.log.error = record

        D.check_header = flaky_check  # type: ignore[assignment]
        try:
            d.background.windows = real_batch
            d.background.window = real
            for seq in (41, 42, 43, 44):
                pub.send_multipart([P.TOPIC_FRAME, P.pack(header(seq)), frame.tobytes()])
            time.sleep(0.05)
            d.process(d.source.drain(cfg.model.max_batch))
        finally:
            D.check_header = real_check
        est = []
        while sub.poll(100):
            m = P.decode_published(sub.recv_multipart())
            if isinstance(m, P.EstimateMsg):
                est.append(m)
        assert [(m.frame_seq, m.accepted, m.reason) for m in est] == [
            (41, True, None),
            (42, False, "internal"),
            (43, True, None),
            (44, False, "internal"),
        ]
        assert d.metrics.frames_rejected.labels(reason="internal")._value.get() == 3
        assert events.count("frame_failed") == 1  # the same error again is only counted
    finally:
        d.shutdown()
        ctx.destroy(linger=0)


def session_expect(frame: np.ndarray[Any, Any]) -> float:
    from service.window import preprocess

    return float(preprocess(frame, window_px=16).sum()) / 100.0
