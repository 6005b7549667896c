"""Replaying a FITS directory: order, header fields, truth, dtypes, looping, pacing."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from test_e2e_support import loopback

from service.fitsfiles import FileHeader
from service.fitswrite import write_frame_file
from service.outgoing import directory_frames, wire_dtype
from service.protocol import TOPIC_FRAME, FrameKind, decode_frame
from sim_bench.replay import ReplayConfig, replay


def _write_set(d: Path) -> None:
    rng = np.random.default_rng(0)
    # the background sorts last by name but must be published first
    write_frame_file(
        d / "z_dark.fits",
        rng.integers(900, 1100, (3, 8, 10)).astype(np.uint16),
        FileHeader(imagetyp="DARK", exptime_s=0.5, band="K", pixscale_arcsec=0.05),
    )
    write_frame_file(
        d / "a_step.fits",
        rng.integers(1000, 2000, (4, 8, 10)).astype(np.uint16),
        FileHeader(imagetyp="OBJECT", exptime_s=0.5, band="K", pixscale_arcsec=0.05),
        {"FOCUSNM": np.array([-300.0, -290.0, -280.0, -270.0])},
    )
    write_frame_file(
        d / "b_single.fits",
        rng.normal(0, 1, (8, 10)).astype(np.float32),
        FileHeader(imagetyp="OBJECT", exptime_s=0.5, band="K", pixscale_arcsec=0.05, focus_nm=40.0),
    )
    write_frame_file(
        d / "c_unknown.fits",
        rng.normal(0, 1, (2, 8, 10)),
        FileHeader(imagetyp="OBJECT", exptime_s=0.5, band="K", pixscale_arcsec=0.05),
    )
    (d / "notes.txt").write_text("ignored")


def test_wire_dtypes() -> None:
    assert wire_dtype(np.uint16) == "<u2"
    assert wire_dtype(">u2") == "<u2"  # FITS is big-endian; the wire is little-endian
    assert wire_dtype(np.float32) == "<f4"
    assert wire_dtype(np.int32) == "<i4"
    assert wire_dtype(np.uint8) == "<u2"
    assert wire_dtype(np.float64) == "<f8"
    with pytest.raises(ValueError, match="complex"):
        wire_dtype(np.complex64)


def test_directory_order_and_truth(tmp_path: Path) -> None:
    _write_set(tmp_path)
    frames = directory_frames(tmp_path)
    assert [f.kind for f in frames] == [FrameKind.BACKGROUND] * 3 + [FrameKind.OBJECT] * 7
    assert [f.focus_nm for f in frames] == [None] * 3 + [-300.0, -290.0, -280.0, -270.0, 40.0] + [
        None,
        None,
    ]
    assert frames[3].origin == "a_step.fits[0]"


def _collect(endpoint: str, n: int, ctx: zmq.Context[Any], timeout_s: float) -> list[Any]:
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, TOPIC_FRAME)
    sub.connect(endpoint)
    out: list[Any] = []
    t_end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        if sub.poll(50):
            out.append((time.monotonic(), *decode_frame(sub.recv_multipart())))
    sub.close(0)
    return out


def test_replay_over_zmq_with_loop_and_rate(tmp_path: Path) -> None:
    _write_set(tmp_path)
    frames = directory_frames(tmp_path)
    endpoint = loopback()
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(endpoint)
    stop = threading.Event()
    cfg = ReplayConfig(rate_hz=40.0, loop=True, endpoint=endpoint, startup_delay_s=0.3)
    th = threading.Thread(
        target=replay,
        kwargs={"frames": frames, "config": cfg, "send": pub.send_multipart, "stop": stop},
        daemon=True,
    )
    th.start()
    got = _collect(endpoint, 20, ctx, 5.0)
    stop.set()
    th.join(2)
    pub.close(0)
    ctx.term()
    assert not th.is_alive()
    assert len(got) == 20
    # nothing lost to the slow joiner: the first frame is seq 0, a background
    assert got[0][1].seq == 0 and got[0][1].kind is FrameKind.BACKGROUND
    assert [g[1].seq for g in got] == list(range(20))
    # looping: frame 10 is the first background again, with the same pixels
    assert got[10][1].kind is FrameKind.BACKGROUND
    np.testing.assert_array_equal(got[10][2], got[0][2])
    h = got[3][1]
    assert (h.band, h.pixscale_arcsec, h.exptime_s, h.dtype) == ("K", 0.05, 0.5, "<u2")
    assert h.focus_nm == -300.0 and h.source == "sim-bench-replay"
    assert got[7][1].dtype == "<f4" and got[7][1].focus_nm == 40.0
    assert got[8][1].dtype == "<f8" and got[8][1].focus_nm is None
    np.testing.assert_array_equal(got[3][2], frames[3].pixels)
    rate = (len(got) - 1) / (got[-1][0] - got[0][0])
    assert rate < 45.0  # paced at 40 Hz: never faster (a loaded machine may be slower)


def test_replay_without_loop_stops_after_the_directory(tmp_path: Path) -> None:
    _write_set(tmp_path)
    frames = directory_frames(tmp_path)
    sent: list[list[bytes]] = []
    cfg = ReplayConfig(rate_hz=1000.0, startup_delay_s=0.0)
    n = replay(frames, config=cfg, send=sent.append, stop=threading.Event())
    assert n == len(sent) == 10


def test_cli_names_the_rate_flag_and_warns_about_an_interrupted_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim_bench.cli import main

    _write_set(tmp_path)
    assert main(["replay", str(tmp_path), "--rate", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sim-bench: error: --rate:")
    (tmp_path / "dataset.json").write_text('{"format": 1, "kind": "dataset", "complete": false}')
    endpoint = f"ipc://{tmp_path}/replay.sock"
    argv = ["replay", str(tmp_path), "--rate", "1000", "--endpoint", endpoint]
    assert main([*argv, "--startup-delay-s", "0"]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "dataset.json" in warnings[0] and "interrupted" in warnings[0]


def test_replay_never_sends_nan_pixels_or_an_infinite_focus(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Fuzz F2, F10: refused when the files are read, before the socket is bound."""
    from sim_bench.cli import main

    hdr = FileHeader(imagetyp="OBJECT", exptime_s=0.5, band="K", pixscale_arcsec=0.05)
    frames = np.ones((4, 8, 10), np.float32)
    frames[2, 1, 1] = np.nan
    (tmp_path / "nan").mkdir()
    write_frame_file(tmp_path / "nan" / "a.fits", frames, hdr)
    (tmp_path / "inf").mkdir()
    write_frame_file(
        tmp_path / "inf" / "a.fits", np.ones((2, 8, 10), np.uint16), hdr, {"FOCUSNM": [0, np.inf]}
    )
    for name, want in (
        ("nan", "a.fits: frame 2 has NaN or inf pixels"),
        ("inf", "a.fits: frame 1 has FOCUSNM inf (not a focus; NaN marks an unknown one)"),
    ):
        argv = ["replay", str(tmp_path / name), "--startup-delay-s", "0"]
        argv += ["--endpoint", "inproc://never-bound"]
        assert main(argv) == 2
        where = tmp_path / name
        assert capsys.readouterr().err.strip() == f"sim-bench: error: {where}/{want}"
