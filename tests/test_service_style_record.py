"""The recorder counts lost frames as the daemon does (style audit, finding 10)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.protocol import FrameHeader, FrameKind
from service.record import RecordConfig, Recorder
from service.source import MAX_SEQ_GAP


def frame(seq: int) -> tuple[FrameHeader, np.ndarray]:
    header = FrameHeader(
        seq=seq, t=1.8e9 + seq * 1e-3, exptime_s=0.01, shape=(4, 4), dtype="<u2",
        kind=FrameKind.OBJECT, band="H", pixscale_arcsec=0.05,
    )  # fmt: skip
    return header, np.zeros((4, 4), np.uint16)


def test_one_corrupt_huge_seq_is_a_reset_not_lost_frames(tmp_path: Path) -> None:
    """A ``seq`` of 2**63 after frame 2 is a renumbered source (SequenceTracker), not 2**63 lost."""
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=100))
    for seq in (0, 1, 2, 2**63, 3, 5):
        rec.add(*frame(seq))
    assert rec.lost == 1  # only the gap 3 -> 5
    # the largest gap that still counts as a loss, as in the daemon
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=100))
    rec.add(*frame(0))
    rec.add(*frame(MAX_SEQ_GAP + 1))
    assert rec.lost == MAX_SEQ_GAP
