"""Mutation probe (session 6): the recorder's lost-frame count around invalid frames."""

from __future__ import annotations

from pathlib import Path

from test_service_style_record import frame

from service.record import RecordConfig, Recorder


def test_a_gap_before_an_invalid_frame_is_lost_frames(tmp_path: Path) -> None:
    """0, (invalid 3), 4: frames 1 and 2 never came; the invalid frame 3 did."""
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=100))
    rec.add(*frame(0))
    rec.seen(3)
    assert rec.lost == 2
    rec.add(*frame(4))
    assert rec.lost == 2 and rec.frames == 2


def test_an_invalid_frame_after_the_last_recorded_one_counts_nothing(tmp_path: Path) -> None:
    """Once ``max_frames`` are in, the recorder stops counting, as ``add`` stops recording."""
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=100, max_frames=1))
    rec.add(*frame(0))
    assert rec.done
    rec.seen(10)
    assert rec.lost == 0
