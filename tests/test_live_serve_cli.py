"""``sim-bench serve`` and ``sim-bench replay`` as commands: bad input, and the real S4 bench."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zmq
from test_e2e_support import loopback

from service.protocol import TOPIC_FRAME, FrameKind, decode_frame

REPO = Path(__file__).resolve().parents[1]


def _sim_bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim_bench.cli", *args],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["serve", "--rate", "0"], "--rate"),
        (["serve", "--time-compression", "-2"], "--time-compression"),
        (["serve", "--drift", "profile"], "--profile: drift kind 'profile' needs a profile CSV"),
        (["serve", "--drift", "profile", "--profile", "/nonexistent.csv"], "--profile"),
        (["serve", "--truth-log", "/nonexistent/dir/t.csv", "--duration-s", "1"], "--truth-log"),
        (["serve", "--scenario", "S9"], "--scenario"),
        (["serve", "--sampling", "0"], "--sampling"),
        (["serve", "--magnitude", "nan"], "--magnitude"),
        (["serve", "--diversity-range-nm", "250", "150"], "--diversity-range-nm"),
        (["replay", "/nonexistent"], "DIR"),
        (["replay", ".", "--rate", "-1"], "--rate"),
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(args: list[str], flag: str) -> None:
    r = _sim_bench(*args)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if "error" in ln]
    assert len(lines) == 1 and flag in lines[0]


def test_replay_of_a_directory_without_frames(tmp_path: Path) -> None:
    r = _sim_bench("replay", str(tmp_path))
    assert r.returncode == 2 and "no FITS frames" in r.stderr


def _serve_frames(args: list[str], n_frames: int, timeout_s: float) -> tuple[list[Any], int, str]:
    """Run ``sim-bench serve ARGS`` until ``n_frames`` frames arrive; (frames, rc, output)."""
    ep = loopback()
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, TOPIC_FRAME)
    sub.connect(ep)
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bench.cli", "serve", "--frames-endpoint", ep,
         "--offsets-endpoint", "none", "--control-endpoint", "none", *args],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    got: list[Any] = []
    try:
        t_end = time.monotonic() + timeout_s
        while len(got) < n_frames and time.monotonic() < t_end:
            if sub.poll(200):
                got.append(decode_frame(sub.recv_multipart()))
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        sub.close(0)
        ctx.term()
    return got, proc.returncode, out


def test_serve_takes_generates_overrides_for_a_retrained_camera() -> None:
    """The live camera of a bench retrained with generate's overrides (1/2 Nyquist, H = 14)."""
    args = ["--rate", "10", "--duration-s", "30", "--seed", "3", "--magnitude", "14",
            "--sampling", "1/2", "--diversity-range-nm", "150", "150"]  # fmt: skip
    got, rc, out = _serve_frames(args, 2, 30)
    assert rc == 0 and len(got) == 2, out
    h, pix = got[-1]
    # the pixel scale generate --sampling 1/2 writes (31.2 mas), in 49 px frames
    assert h.band == "H" and h.pixscale_arcsec == pytest.approx(0.0312, abs=1e-4)
    assert pix.shape == (49, 49)
    assert "H = 14.00, 0.0312 arcsec/px, 49 px frames, diversity 150.0 nm RMS" in out


@pytest.mark.slow
def test_real_s4_bench_publishes_frames(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    args = ["--rate", "5", "--duration-s", "40", "--truth-log", str(truth), "--seed", "3",
            "--background-every-s", "100", "--background-frames", "3"]  # fmt: skip
    got, rc, out = _serve_frames(args, 8, 60)
    assert rc == 0, out
    assert len(got) == 8, out
    assert [h.kind for h, _ in got[:3]] == [FrameKind.BACKGROUND] * 3
    h, pix = got[-1]
    assert h.kind is FrameKind.OBJECT and h.band == "H" and h.focus_nm is not None
    assert 0.04 < h.pixscale_arcsec < 0.06 and pix.max() > pix.min()
    assert "bench stopped" in out
