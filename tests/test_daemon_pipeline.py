"""Inference in a worker thread (``model.pipeline``): overlap, order, stop, failures.

In-process daemon on inproc sockets with fake sessions, driven through
:meth:`Daemon.run` in a thread as ``serve`` drives it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from conftest import TinyModel
from test_daemon_support import header, inproc_daemon, star_frame

from service import protocol as P
from service.config import DaemonConfig
from service.inference import InferenceWorker

Interval = tuple[float, float]


class SlowSession:
    """Fake session: focus = window sum / 100, after ``delay_s``; records its run times."""

    def __init__(self, delay_s: float, *, fail_batches: frozenset[int] = frozenset()) -> None:
        self.delay_s = delay_s
        self.fail_batches = fail_batches
        self.runs: list[Interval] = []
        self.sizes: list[int] = []
        self.release = threading.Event()
        self.release.set()

    def run(self, output_names: list[str] | None, input_feed: dict[str, Any]) -> list[Any]:
        (x,) = input_feed.values()
        t0 = time.monotonic()
        self.release.wait(5.0)
        time.sleep(self.delay_s)
        self.runs.append((t0, time.monotonic()))
        self.sizes.append(int(x.shape[0]))
        if len(self.sizes) - 1 in self.fail_batches:
            raise RuntimeError("model exploded\nsecond line")
        return [x.sum(axis=(1, 2, 3))[:, None] / 100.0]


class Rig:
    """A daemon running in a thread, a frame PUB and an output SUB."""

    def __init__(self, tiny: TinyModel, tmp: Path, session: SlowSession, pipeline: bool) -> None:
        self.ctx = zmq.Context()
        tag = f"{id(self)}"
        cfg = DaemonConfig.model_validate(
            {
                "endpoints": {
                    "frames": f"inproc://frames{tag}",
                    "publish": f"inproc://out{tag}",
                    "control": f"inproc://ctl{tag}",
                },
                "model": {"path": str(tiny.path), "max_batch": 32, "pipeline": pipeline},
                "loop": {"frames_per_update": 10, "initial_state": "closed"},
                "state": {"path": str(tmp / "state.json")},
            }
        )
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.bind(f"inproc://frames{tag}")
        self.d = inproc_daemon(cfg, session, tiny.meta, self.ctx, tmp)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(f"inproc://out{tag}")
        self.prepared: list[Interval] = []
        real = self.d._prepare_batch

        def timed(batch: Any) -> Any:
            t0 = time.monotonic()
            out = real(batch)
            self.prepared.append((t0, time.monotonic()))
            return out

        self.d._prepare_batch = timed
        self.frame = star_frame(5000.0).astype("<f4")
        # the SUB's subscription reaches the PUB asynchronously: wait for a probe
        for _ in range(200):
            self.pub.send_multipart([P.TOPIC_FRAME, P.pack(header(0)), self.frame.tobytes()])
            if self.d.source.socket.poll(10):
                break
        self.d.source.drain(1000)
        self.stop = threading.Event()
        self.code: list[int] = []
        self.thread = threading.Thread(
            target=lambda: self.code.append(self.d.run(self.stop.is_set))
        )
        self.thread.start()

    def send(self, seqs: range) -> None:
        for s in seqs:
            self.pub.send_multipart([P.TOPIC_FRAME, P.pack(header(s)), self.frame.tobytes()])

    def collect(self, n_estimates: int, timeout_s: float = 10.0) -> list[Any]:
        out: list[Any] = []
        end = time.monotonic() + timeout_s
        while sum(isinstance(m, P.EstimateMsg) for m in out) < n_estimates:
            assert time.monotonic() < end, f"only {len(out)} messages"
            if self.sub.poll(50):
                out.append(P.decode_published(self.sub.recv_multipart()))
        return out

    def finish(self) -> list[Any]:
        self.stop.set()
        self.thread.join(10.0)
        assert not self.thread.is_alive() and self.code == [0]
        rest = []
        while self.sub.poll(200):
            rest.append(P.decode_published(self.sub.recv_multipart()))
        return rest

    def close(self) -> None:
        self.ctx.destroy(linger=0)


@pytest.fixture
def rigs(tiny_model: TinyModel, tmp_path: Path) -> Iterator[Any]:
    made: list[Rig] = []

    def make(session: SlowSession, pipeline: bool) -> Rig:
        r = Rig(tiny_model, tmp_path, session, pipeline)
        made.append(r)
        return r

    yield make
    for r in made:
        if r.thread.is_alive():  # a test failed mid-way: stop the daemon thread
            r.stop.set()
            r.thread.join(10.0)
        r.close()


def _overlaps(a: list[Interval], b: list[Interval]) -> bool:
    return any(a0 < b1 and b0 < a1 for a0, a1 in a for b0, b1 in b)


def _expected_nm(frame: np.ndarray[Any, Any]) -> float:
    from service.window import preprocess

    return float(preprocess(frame, window_px=16).sum()) / 100.0


@pytest.mark.parametrize("pipeline", [True, False])
def test_every_frame_gets_its_estimate_in_order(rigs: Any, pipeline: bool) -> None:
    session = SlowSession(0.02)
    rig = rigs(session, pipeline)
    rig.send(range(1, 41))
    time.sleep(0.005)
    rig.send(range(41, 81))
    msgs = rig.collect(80)
    msgs += rig.finish()
    est = [m for m in msgs if isinstance(m, P.EstimateMsg)]
    assert [m.frame_seq for m in est] == list(range(1, 81))
    want = _expected_nm(rig.frame)
    assert all(
        m.accepted and m.estimate_nm is not None and abs(m.estimate_nm - want) < 1e-3 for m in est
    )
    offsets = [m for m in msgs if isinstance(m, P.OffsetMsg)]
    assert [o.last_frame_seq for o in offsets[:8]] == list(range(10, 81, 10))
    assert sum(session.sizes) == 80 and max(session.sizes) <= 32
    # the thread split is what the option says: decoding overlaps the model only if pipelined
    assert _overlaps(rig.prepared, session.runs) is pipeline


def test_frames_in_the_model_at_stop_are_published_before_the_final_offset(rigs: Any) -> None:
    session = SlowSession(0.0)
    rig = rigs(session, True)
    session.release.clear()  # the first batch stays in the model
    rig.send(range(1, 6))
    deadline = time.monotonic() + 5.0
    while not rig.prepared and time.monotonic() < deadline:
        time.sleep(0.001)
    rig.stop.set()
    time.sleep(0.05)
    session.release.set()
    msgs = rig.finish()
    # frames still queued in the socket at stop are not taken; every frame taken
    # (the batch blocked in the model included) is published before the final offset
    n = rig.d.frames_received
    assert n >= 1 and session.sizes[0] >= 1
    kinds = [type(m).__name__ for m in msgs]
    assert kinds == ["EstimateMsg"] * n + ["OffsetMsg"]
    assert [m.frame_seq for m in msgs[:n]] == list(range(1, n + 1))


def test_a_model_failure_in_the_worker_rejects_that_batch_only(rigs: Any) -> None:
    session = SlowSession(0.0, fail_batches=frozenset({0}))
    rig = rigs(session, True)
    rig.send(range(1, 4))
    first = rig.collect(3)
    time.sleep(0.05)
    rig.send(range(4, 7))
    second = rig.collect(3)
    rig.finish()
    est = [m for m in first + second if isinstance(m, P.EstimateMsg)]
    n_bad = session.sizes[0]  # the frames of the failing session call
    assert [m.frame_seq for m in est] == [1, 2, 3, 4, 5, 6]
    assert [(m.accepted, m.reason) for m in est[:n_bad]] == [(False, "inference")] * n_bad
    assert all(m.accepted and m.reason is None for m in est[n_bad:])
    rejected = rig.d.metrics.frames_rejected.labels(reason="inference")._value.get()
    assert rejected == n_bad


def test_worker_runs_in_submission_order_and_propagates_errors() -> None:
    calls: list[int] = []

    def estimate(x: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
        calls.append(int(x[0, 0, 0, 0]))
        if x[0, 0, 0, 0] == 2:
            raise ValueError("bad batch")
        time.sleep(0.001 * (5 - float(x[0, 0, 0, 0])))
        return np.full(len(x), float(x[0, 0, 0, 0]))

    w = InferenceWorker(estimate)
    futs = [w.submit(np.full((3, 1, 2, 2), i, np.float32)) for i in range(5)]
    outs: list[float | str] = []
    for f in futs:
        try:
            r = f.result(5.0)
            outs.append(float(r.raw_nm[0]))
            assert r.duration_s >= 0.0
        except ValueError as exc:
            outs.append(str(exc))
    w.close()
    assert calls == [0, 1, 2, 3, 4]
    assert outs == [0.0, 1.0, "bad batch", 3.0, 4.0]
