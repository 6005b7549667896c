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
    rejections = Rejections(metrics, RejectionSummary(log, interval_s=60.0, clock=lambda: 0.0), log)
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


def msg(seq: int, pixels: np.ndarray[Any, Any], t_recv: float = 0.0, **over: Any) -> Received:
    over.setdefault("shape", list(pixels.shape))
    return Received([P.TOPIC_FRAME, P.pack(header(seq, **over)), pixels.tobytes()], t_recv)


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


def test_a_stuck_seq_logs_one_reset_line_per_interval_and_a_wild_seq_loses_nothing(
    parts: tuple[FrameIntake, Rejections, Metrics, Log],
) -> None:
    intake, _, metrics, log = parts
    frame = star_frame(5000.0)
    # 200 frames of one seq over 5 s: 199 resets counted, one line
    intake.prepare([msg(7, frame, t_recv=i * 0.025) for i in range(200)])
    assert metrics.source_resets._value.get() == 199
    resets = [kw for _, e, kw in log.events if e == "source_reset"]
    assert resets == [{"seq": 7, "resets": 1}]
    # 10 s after that line, the next one counts the resets it did not log
    intake.prepare([msg(7, frame, t_recv=10.5)])
    resets = [kw for _, e, kw in log.events if e == "source_reset"]
    assert resets[1:] == [{"seq": 7, "resets": 199}]
    # one corrupt seq far ahead is a renumbering, not 2**64 lost frames
    intake.prepare([msg(8, frame, t_recv=11.0), msg(2**64 - 1, frame, t_recv=11.0)])
    assert metrics.frames_lost._value.get() == 0
    assert metrics.source_resets._value.get() == 201


def test_a_background_completed_in_a_batch_applies_to_the_frames_after_it(
    parts: tuple[FrameIntake, Rejections, Metrics, Log],
) -> None:
    intake, _, _, _ = parts
    # a background with structure, so that subtracting it or the border median differ
    ramp = np.linspace(0.0, 300.0, 32 * 32, dtype=np.float32).reshape(32, 32)
    bg = (200.0 + ramp).astype(np.float32)
    before, after = star_frame(5000.0) + ramp, star_frame(4000.0) + ramp
    intake._background.start(2, deadline_s=1e9)
    prep = intake.prepare(
        [msg(1, before), msg(2, bg, kind="background"), msg(3, bg, kind="background"),
         msg(4, after)]
    )  # fmt: skip
    assert prep is not None and prep.stack is not None
    assert [(it.seq, it.reason, it.index) for it in prep.items] == [(1, None, 0), (4, None, 1)]
    master = intake._background.background
    assert master is not None
    # the frame before the master was cut as it would have been on arrival
    np.testing.assert_array_equal(prep.stack[0, 0], preprocess(before, window_px=WINDOW_PX))
    np.testing.assert_array_equal(
        prep.stack[1, 0], preprocess(after, window_px=WINDOW_PX, background=master)
    )


def test_a_collection_takes_only_backgrounds_the_object_frames_checks_pass(
    parts: tuple[FrameIntake, Rejections, Metrics, Log],
) -> None:
    intake, rejections, _, log = parts
    flat = np.full((32, 32), 200.0, dtype=np.float32)
    intake._background.start(1, deadline_s=1e9)
    # another camera's frame, and one smaller than the window: counted, not collected
    intake.prepare([msg(1, flat, kind="background", band="H")])
    intake.prepare([msg(2, np.full((2, 2), 200.0, np.float32), kind="background")])
    assert dict(rejections.by_reason) == {"band": 1, "shape": 1}
    assert intake._background.background is None and intake._background.pending == 1
    intake.prepare([msg(3, flat, kind="background")])
    assert intake._background.background is not None
    assert [e for _, e, _ in log.events] == ["background_built"]
    # outside a collection a background frame is ignored, whatever its header
    intake.prepare([msg(4, flat, kind="background", band="H")])
    assert rejections.total == 2


def test_a_refused_master_keeps_the_old_one_and_is_counted(
    parts: tuple[FrameIntake, Rejections, Metrics, Log],
) -> None:
    intake, _, metrics, log = parts
    intake._background.start(1, deadline_s=1e9)
    intake.prepare([msg(1, np.full((32, 32), 61000.0, np.float32), kind="background")])
    assert intake._background.background is None
    assert metrics.backgrounds_refused._value.get() == 1
    assert [e for _, e, _ in log.events] == ["background_refused"]


def test_an_unforeseen_error_is_counted_each_time_and_logged_once() -> None:
    log = Log()
    metrics = Metrics(CollectorRegistry())
    rejections = Rejections(metrics, RejectionSummary(log, interval_s=60.0, clock=lambda: 0.0), log)
    for _ in range(3):
        rejections.failed(RuntimeError("boom"))
    rejections.failed(ValueError("other"))
    assert rejections.by_reason["internal"] == 4
    assert metrics.frames_rejected.labels(reason="internal")._value.get() == 4
    assert [e for _, e, _ in log.events] == ["frame_failed", "frame_failed"]
