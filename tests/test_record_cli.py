"""``focusloop record`` as a process: record a replay, stop by count or by SIGINT, replay it."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zmq
from test_e2e_support import loopback

from service.fitsfiles import FileHeader
from service.fitsread import list_frame_files, split_directory
from service.fitswrite import write_frame_file
from service.outgoing import directory_frames
from sim_bench.replay import ReplayConfig, replay

REPO = Path(__file__).resolve().parents[1]


def _source(d: Path) -> None:
    rng = np.random.default_rng(0)
    hdr = dict(exptime_s=0.1, band="K", pixscale_arcsec=0.05)
    write_frame_file(
        d / "0_bg.fits",
        rng.integers(0, 100, (3, 12, 12)).astype(np.uint16),
        FileHeader(imagetyp="SKY", **hdr),  # type: ignore[arg-type]
    )
    write_frame_file(
        d / "1_obj.fits",
        rng.integers(0, 5000, (9, 12, 12)).astype(np.uint16),
        FileHeader(imagetyp="OBJECT", **hdr),  # type: ignore[arg-type]
        {"FOCUSNM": np.linspace(-100, 100, 9)},
    )


def _publish_in_thread(src: Path, endpoint: str, loop: bool) -> tuple[threading.Event, zmq.Context]:
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(endpoint)
    stop = threading.Event()
    cfg = ReplayConfig(rate_hz=50.0, loop=loop, endpoint=endpoint, startup_delay_s=1.0)

    def run() -> None:
        replay(directory_frames(src), config=cfg, send=pub.send_multipart, stop=stop)
        pub.close(linger=1000)

    threading.Thread(target=run, daemon=True).start()
    return stop, ctx


def _record(out: Path, endpoint: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "record", "--out", str(out), "--endpoint",
         endpoint, "--frames-per-file", "4", *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_record_a_replay_and_replay_the_recording(tmp_path: Path) -> None:
    src, out = tmp_path / "src", tmp_path / "rec"
    src.mkdir()
    _source(src)
    endpoint = loopback()
    proc = _record(out, endpoint, "--max-frames", "12")
    assert proc.stderr is not None
    first = proc.stderr.readline()  # printed once the SUB socket is connecting
    assert first.startswith("recording")
    stop, ctx = _publish_in_thread(src, endpoint, loop=False)
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        stop.set()
        time.sleep(0.1)
        ctx.term()
    assert proc.returncode == 0, err
    assert "recorded 12 frames" in err
    bgs, objs = split_directory(out)
    assert [f.n_frames for f in bgs] == [3] and [f.n_frames for f in objs] == [4, 4, 1]
    original, recorded = directory_frames(src), directory_frames(out)
    assert len(recorded) == 12
    for a, b in zip(original, recorded, strict=True):
        assert a.kind == b.kind and a.focus_nm == b.focus_nm
        np.testing.assert_array_equal(a.pixels, b.pixels)
    np.testing.assert_array_equal(np.concatenate([f.table["SEQ"] for f in objs]), range(3, 12))


def test_sigint_flushes_the_partial_file(tmp_path: Path) -> None:
    src, out = tmp_path / "src", tmp_path / "rec"
    src.mkdir()
    _source(src)
    endpoint = loopback()
    proc = _record(out, endpoint)
    assert proc.stderr is not None and proc.stderr.readline().startswith("recording")
    stop, ctx = _publish_in_thread(src, endpoint, loop=True)
    try:
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and len(list_frame_files(out) if out.exists() else []) < 2:
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        stop.set()
        time.sleep(0.1)
        ctx.term()
    assert proc.returncode == 0, err
    n = sum(f.n_frames for f in split_directory(out)[0] + split_directory(out)[1])
    assert f"recorded {n} frames" in err
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporaries left


def test_bad_out(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "record", "--out", str(f)],
        cwd=REPO, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2 and "--out" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_an_invalid_frame_is_counted_as_invalid_not_lost(tmp_path: Path) -> None:
    """The diff review: a NaN frame's seq never reached the tracker, so it was lost too."""
    from service.protocol import FrameHeader, FrameKind, encode_frame

    endpoint = loopback()
    proc = _record(tmp_path / "rec", endpoint, "--max-frames", "2")
    assert proc.stderr is not None and proc.stderr.readline().startswith("recording")
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(endpoint)
    try:
        time.sleep(1.0)  # the recorder's subscription joins
        for seq in (0, 1, 2):
            pixels = np.full((12, 12), 100.0, np.float32)
            if seq == 1:
                pixels[3, 3] = np.nan
            header = FrameHeader(
                seq=seq, t=1.8e9 + seq, exptime_s=0.1, shape=(12, 12), dtype="<f4",
                kind=FrameKind.OBJECT, band="K", pixscale_arcsec=0.05,
            )  # fmt: skip
            pub.send_multipart(encode_frame(header, pixels))
        _, err = proc.communicate(timeout=30)
    finally:
        pub.close(linger=0)
        ctx.term()
    assert proc.returncode == 0, err
    assert "recorded 2 frames" in err and "(0 lost by seq gaps; invalid: nonfinite: 1)" in err
