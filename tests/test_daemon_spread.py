"""model.max_spread_nm: frames whose estimate the model itself doubts are rejected."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from conftest import TinyModel
from pydantic import ValidationError
from test_daemon_support import header, inproc_daemon, star_frame

from service import protocol as P
from service.config import DaemonConfig
from service.daemon import DaemonStartError
from service.estimator import Estimator
from service.inference import InferenceWorker
from service.startup import load_checked_model

BRIGHT_ADU, FAINT_ADU = 5000.0, 1500.0
LIMIT_NM = 100.0


class SpreadSession:
    """Fake bins-head session: focus = window sum / 100; spread 20 nm for a bright
    window, 500 nm for a faint one (the spread a faint star's frame gets)."""

    def run(self, output_names: list[str] | None, input_feed: dict[str, Any]) -> list[Any]:
        (x,) = input_feed.values()
        total = x.sum(axis=(1, 2, 3))
        spread = np.where(total > 3000.0, 20.0, 500.0)
        return [np.stack([total / 100.0, spread], axis=1)]


def _spread_meta(tiny_model: TinyModel) -> Any:
    return tiny_model.meta.model_copy(update={"outputs": ("focus_nm", "focus_sd_nm")})


def test_estimator_reads_the_spread_column_only_where_the_metadata_names_it(
    tiny_model: TinyModel,
) -> None:
    x = np.ones((2, 1, 16, 16), np.float32)
    x[1] *= 20.0
    focus, spread = Estimator(SpreadSession(), _spread_meta(tiny_model)).estimate_with_spread(x)
    np.testing.assert_allclose(focus, [2.56, 51.2], rtol=1e-6)
    assert spread is not None and list(spread) == [500.0, 20.0]
    plain = Estimator(SpreadSession(), tiny_model.meta)
    assert not plain.has_spread and plain.estimate_with_spread(x)[1] is None
    np.testing.assert_allclose(plain.estimate(x), [2.56, 51.2], rtol=1e-6)


def test_a_missing_spread_column_is_an_error_not_a_guess(tiny_model: TinyModel) -> None:
    class OneColumn:
        def run(self, output_names: Any, input_feed: dict[str, Any]) -> list[Any]:
            (x,) = input_feed.values()
            return [np.zeros((x.shape[0], 1))]

    est = Estimator(OneColumn(), _spread_meta(tiny_model))
    with pytest.raises(ValueError, match="no focus_sd_nm"):
        est.estimate_with_spread(np.ones((2, 1, 16, 16), np.float32))


def _cfg(tiny_model: TinyModel, **model: Any) -> DaemonConfig:
    return DaemonConfig.model_validate(
        {
            "endpoints": {
                "frames": "inproc://frames",
                "publish": "inproc://out",
                "control": "inproc://ctl",
            },
            "model": {"path": str(tiny_model.path), **model},
            "loop": {"frames_per_update": 4, "initial_state": "open"},
        }
    )


def test_uncertain_frames_are_rejected_with_their_raw_estimate(
    tiny_model: TinyModel, tmp_path: Path
) -> None:
    ctx = zmq.Context()
    cfg = _cfg(tiny_model, max_spread_nm=LIMIT_NM)
    pub = ctx.socket(zmq.PUB)
    pub.bind("inproc://frames")
    d = inproc_daemon(cfg, SpreadSession(), _spread_meta(tiny_model), ctx, tmp_path)
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect("inproc://out")
    bright = star_frame(BRIGHT_ADU).astype("<f4")
    faint = star_frame(FAINT_ADU).astype("<f4")
    try:
        for _ in range(200):  # the slow joiner: wait until frames arrive
            pub.send_multipart([P.TOPIC_FRAME, P._pack(header(0)), bright.tobytes()])
            if d.source.socket.poll(10):
                break
        d.source.drain(1000)
        # seq 1-6: bright, faint, bright, faint, bright, bright
        for seq, frame in enumerate([bright, faint, bright, faint, bright, bright], start=1):
            pub.send_multipart([P.TOPIC_FRAME, P._pack(header(seq)), frame.tobytes()])
        time.sleep(0.05)
        d.process(d.source.drain(32))
        msgs = []
        while sub.poll(100):
            msgs.append(P.decode_published(sub.recv_multipart()))
    finally:
        d.shutdown()
        ctx.destroy(linger=0)
    est = {m.frame_seq: m for m in msgs if isinstance(m, P.EstimateMsg)}
    assert sorted(est) == [1, 2, 3, 4, 5, 6]
    for seq in (2, 4):
        m = est[seq]
        assert not m.accepted and m.reason == "uncertain" and m.estimate_nm is None
        assert m.raw_estimate_nm is not None and m.raw_estimate_nm > 0  # shown, not used
    assert all(est[s].accepted and est[s].reason is None for s in (1, 3, 5, 6))
    (upd,) = [m for m in msgs if isinstance(m, P.OffsetMsg)]
    assert (upd.frames_used, upd.frames_rejected) == (4, 2)
    assert upd.estimate_nm == pytest.approx(est[1].estimate_nm, rel=1e-6)
    assert d.metrics.frames_rejected.labels(reason="uncertain")._value.get() == 2


def test_without_a_limit_every_frame_is_kept(tiny_model: TinyModel, tmp_path: Path) -> None:
    ctx = zmq.Context()
    cfg = _cfg(tiny_model)
    d = inproc_daemon(cfg, SpreadSession(), _spread_meta(tiny_model), ctx, tmp_path)
    try:
        assert cfg.model.max_spread_nm is None
        d._reject_uncertain([], np.array([1e9]))  # no limit: nothing to do, no error
        assert d.metrics.frames_rejected.labels(reason="uncertain")._value.get() == 0
    finally:
        d.shutdown()
        ctx.destroy(linger=0)


def test_the_inference_thread_carries_the_spread(tiny_model: TinyModel) -> None:
    # model.pipeline: the worker's result feeds the same _finish as the synchronous path
    est = Estimator(SpreadSession(), _spread_meta(tiny_model))
    worker = InferenceWorker(est.estimate_with_spread)
    try:
        x = np.ones((3, 1, 16, 16), np.float32) * np.array([1.0, 20.0, 1.0])[:, None, None, None]
        result = worker.submit(x).result(5.0)
    finally:
        worker.close()
    assert result.spread_nm is not None and list(result.spread_nm) == [500.0, 20.0, 500.0]
    np.testing.assert_allclose(result.raw_nm, [2.56, 51.2, 2.56], rtol=1e-6)


def test_a_limit_needs_a_model_that_reports_its_spread(tiny_model: TinyModel) -> None:
    cfg = DaemonConfig.model_validate(
        {"model": {"path": str(tiny_model.path), "max_spread_nm": LIMIT_NM, "warmup_runs": 1}}
    )
    with pytest.raises(DaemonStartError, match=r"model\.max_spread_nm: .* reports no spread"):
        load_checked_model(cfg)


@pytest.mark.parametrize("bad", [0.0, -5.0, float("nan"), float("inf")])
def test_the_limit_must_be_a_positive_number(tiny_model: TinyModel, bad: float) -> None:
    with pytest.raises(ValidationError, match="max_spread_nm"):
        DaemonConfig.model_validate({"model": {"path": str(tiny_model.path), "max_spread_nm": bad}})
