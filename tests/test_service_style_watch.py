"""``service.watch.plot`` leaves the matplotlib backend alone (style audit, finding 11)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def test_plot_does_not_choose_a_backend(tmp_path: Path) -> None:
    """In a fresh process whose caller picked a backend, plotting keeps it (and writes the PNG)."""
    code = (
        "import matplotlib\n"
        "matplotlib.use('svg')\n"
        "from pathlib import Path\n"
        "from service.protocol import OffsetMsg, LoopState\n"
        "from service.watch import WatchState, plot\n"
        "s = WatchState()\n"
        "s.update(OffsetMsg(seq=1, t=1.0, state=LoopState.OPEN, estimate_nm=1.0,\n"
        "    estimate_err_nm=0.1, frames_used=1, frames_rejected=0, first_frame_seq=0,\n"
        "    last_frame_seq=0, delta_nm=0.0, offset_nm=0.0, sodium_km=0.0, guards=(),\n"
        "    model='m'), 1.0)\n"
        f"plot(s, Path({str(tmp_path / 'w.png')!r}))\n"
        "print(matplotlib.get_backend())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "svg"
    assert (tmp_path / "w.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
