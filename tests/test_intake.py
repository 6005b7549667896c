"""The frame intake on its own: messages in, items and windows out (no sockets, no model)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry
from test_daemon_support import header, star_frame

from service import protocol as P
from service.background import BackgroundStore
from service.frames import FrameCriteria
from service.intake import FrameIntake, Rejections
from service.logs import RejectionSummary
from service.metrics import Metrics
from service.model_meta import ModelMetadata
from service.source import Received
from service.window import preprocess

WINDOW_PX = 16


class Log:
    """A logger that keeps its events."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict[str, Any]]] = []

    def __getattr__(self, level: str) -> Any:
        def record(event: str, **kw: Any) -> None:
            self.events.append((level, event, kw))

        return record


@pytest.fixture
def parts() -> tuple[FrameIntake, Rejections, Metrics, Log]:
    log = Log()
    metrics = Metrics(CollectorRegistry())
    rejections = Rejections(metrics, RejectionSummary(log, 60.0, lambda: 0.0), log)
    criteria = FrameCriteria(
        window_px=WINDOW_PX,
        accept_bands=frozenset({"K"}),
        pixscale_arcsec=0.05,
        pixscale_rtol=0.02,
        saturation_adu=60000.0,
        min_flux_adu=100.0,
    )
    meta = ModelMetadata(
        name="t",
        band="K",
        pixscale_arcsec=0.05,
        input_shape=(WINDOW_PX, WINDOW_PX),
        scenario="test",
        valid_range_nm=(-600.0, 600.0),
    )
    intake = FrameIntake(
        criteria,
        meta,
        background=BackgroundStore(saturation_adu=60000.0),
        rejections=rejections,
        metrics=metrics,
        log=log,
    )
    return intake, rejections, metrics, log


def msg(seq: int, pixels: np.ndarray[Any, Any], **over: Any) -> Received:
    return Received([P.TOPIC_FRAME, P._pack(header(seq, **over)), pixels.tobytes()], 0.0)


def test_accepted_frames_get_rows_in_arrival_order_and_rejected_ones_their_reason(
    parts: tuple[FrameIntake, Rejections, Metrics, Log],
) -> None:
    intake, rejections, _, _ = parts
    bright, faint = star_frame(5000.0), star_frame(20.0)
    prep = intake.prepare(
        [msg(1, bright), msg(2, faint), msg(3, bright, band="H"), msg(4, bright * 0.5)]
    )
    assert prep is not None and prep.stack is not None
    got = [(it.seq, it.reason, it.index) for it in prep.items]
    assert got == [(1, None, 0), (2, "low_flux", -1), (3, "band", -1), (4, None, 1)]
    assert prep.stack.shape == (2, 1, WINDOW_PX, WINDOW_PX)
    # the window is the shared preprocess, bit for bit
    np.testing.assert_array_equal(prep.stack[0, 0], preprocess(bright, window_px=WINDOW_PX))
    assert dict(rejections.by_reason) == {"low_flux": 1, "band": 1} and rejections.total == 2


def test_background_frames_and_unreadable_messages_give_no_item(
    parts: tuple[FrameIntake, Rejections, Metrics, Log],
) -> None:
    intake, rejections, metrics, _ = parts
    frame = star_frame(5000.0)
    junk = Received([P.TOPIC_FRAME, b"\xc1", frame.tobytes()], 0.0)
    assert intake.prepare([msg(1, frame, kind="background"), junk]) is None
    assert rejections.total == 1  # the unreadable header is counted, the background is not
    # a bad header with a readable seq and kind: the object frame is answered, rejected
    prep = intake.prepare([msg(2, frame, exptime=-1.0)])
    assert prep is not None and prep.stack is None
    assert [(it.seq, it.reason) for it in prep.items] == [(2, "value")]
    # seq 2 was tracked though rejected: seq 3 follows it with nothing lost,
    # and seq 5 then shows the one gap
    assert intake.prepare([msg(3, frame)]) is not None
    assert metrics.frames_lost._value.get() == 0
    assert intake.prepare([msg(5, frame)]) is not None
    assert metrics.frames_lost._value.get() == 1


def test_a_sequence_gap_is_counted_as_lost_frames(
    parts: tuple[FrameIntake, Rejections, Metrics, Log],
) -> None:
    intake, _, metrics, log = parts
    frame = star_frame(5000.0)
    intake.prepare([msg(10, frame), msg(14, frame)])
    assert metrics.frames_lost._value.get() == 3
    intake.prepare([msg(2, frame)])
    assert metrics.source_resets._value.get() == 1
    assert [e for _, e, _ in log.events] == ["source_reset"]


def test_an_unforeseen_error_is_counted_each_time_and_logged_once() -> None:
    log = Log()
    metrics = Metrics(CollectorRegistry())
    rejections = Rejections(metrics, RejectionSummary(log, 60.0, lambda: 0.0), log)
    for _ in range(3):
        rejections.failed(RuntimeError("boom"))
    rejections.failed(ValueError("other"))
    assert rejections.by_reason["internal"] == 4
    assert metrics.frames_rejected.labels(reason="internal")._value.get() == 4
    assert [e for _, e, _ in log.events] == ["frame_failed", "frame_failed"]
