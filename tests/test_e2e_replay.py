"""End to end: a focus ramp replayed with ``sim-bench replay`` through the real daemon.

The fast variant replays an oracle-coded ramp (test_e2e_support.py) into
``focusloop serve`` running the oracle model; the slow one generates the
paper's T1 ramp (K band, 0.05 arcsec) with ``sim-bench ramp`` and replays it
into the daemon running the shipped S4 model (H band, ~0.047 arcsec), the
model applied to K-band data as in the paper: ``model.accept_bands`` includes
K and ``model.pixscale_rtol`` = 0.1 admits the 7% pixel-scale difference.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from test_e2e_support import BAND, PIXSCALE_ARCSEC, OracleStream, write_oracle_model

from service.client import ControlClient, ControlClientConfig
from service.fitsfiles import FileHeader
from service.fitsread import split_directory
from service.fitswrite import write_frame_file
from service.outgoing import directory_frames
from service.protocol import TOPIC_ESTIMATE, EstimateMsg, decode_published
from sim_bench.children import Children, wait_for
from sim_bench.demo_config import Endpoints, daemon_argv, daemon_toml

REPO = Path(__file__).resolve().parents[1]


def _oracle_ramp(d: Path, steps: np.ndarray, shots: int) -> None:
    stream = OracleStream(np.random.default_rng(3), noise_adu=20.0)
    hdr: dict[str, Any] = dict(exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC)
    bg = np.stack([stream.background() for _ in range(20)])
    write_frame_file(d / "00_background.fits", bg, FileHeader(imagetyp="BACKGROUND", **hdr))
    for i, f in enumerate(steps):
        cube = np.stack([stream.next_exposure(float(f))[0] for _ in range(shots)])
        hdr_i = FileHeader(imagetyp="OBJECT", focus_nm=float(f), **hdr)
        write_frame_file(d / f"step_{i:03d}.fits", cube, hdr_i)


def replay_through_daemon(
    tmp_path: Path,
    ramp: Path,
    *,
    model: Path | None,
    rate_hz: float,
    timeout_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replay ``ramp`` into a daemon; returns (true focus, estimate, seq) of accepted frames."""
    frames = directory_frames(ramp)
    truth = [f.focus_nm for f in frames]
    n_bg = sum(f.n_frames for f in split_directory(ramp)[0])
    n_obj = len(frames) - n_bg
    ep = Endpoints.free()
    cfg_path = tmp_path / "daemon.toml"
    cfg_path.write_text(
        daemon_toml(
            endpoints=ep,
            state_path=tmp_path / "state.json",
            model=model,
            gain=0.3,
            frames_per_update=30,
            step_limit_nm=100.0,
            offset_limit_nm=1100.0,
            accept_bands=("H", "K", "Ks"),
            pixscale_rtol=0.1,
        )
    )
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, TOPIC_ESTIMATE)
    sub.connect(ep.publish)
    ctl = ControlClient(ControlClientConfig(endpoint=ep.control, timeout_s=1.0))
    got: dict[int, EstimateMsg] = {}
    try:
        with Children() as kids:
            daemon = kids.start("daemon", daemon_argv(cfg_path), tmp_path / "daemon.log")
            wait_for("daemon", ctl.status, timeout_s=60.0, alive=daemon.alive)
            if n_bg:
                ctl.background(n_bg)
            replay = kids.start(
                "replay",
                [sys.executable, "-m", "sim_bench.cli", "replay", str(ramp), "--rate",
                 str(rate_hz), "--endpoint", ep.frames, "--startup-delay-s", "1.5"],
                tmp_path / "replay.log",
            )  # fmt: skip
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end and len(got) < n_obj:
                if sub.poll(100):
                    msg = decode_published(sub.recv_multipart())
                    if isinstance(msg, EstimateMsg):
                        got[msg.frame_seq] = msg
                elif not replay.alive() and not sub.poll(1000):
                    break
            assert replay.proc.wait(timeout=30) == 0, replay.log_tail()
            assert daemon.alive(), daemon.log_tail()
    finally:
        ctl.close()
        sub.close(0)
        ctx.term()
    ok = [m for m in got.values() if m.accepted and m.estimate_nm is not None]
    reasons = sorted({str(m.reason) for m in got.values() if not m.accepted})
    assert len(ok) >= 0.95 * n_obj, f"{len(ok)} of {n_obj} accepted; rejected for {reasons}"
    true = np.array([truth[m.frame_seq] for m in ok], dtype=np.float64)
    est = np.array([m.estimate_nm for m in ok], dtype=np.float64)
    return true, est, np.array([m.frame_seq for m in ok], dtype=np.int64)


def test_replayed_oracle_ramp_is_followed(tmp_path: Path) -> None:
    ramp = tmp_path / "ramp"
    ramp.mkdir()
    steps = np.arange(-300.0, 301.0, 50.0)
    _oracle_ramp(ramp, steps, shots=10)
    model = write_oracle_model(tmp_path / "oracle.onnx")
    true, est, seq = replay_through_daemon(
        tmp_path, ramp, model=model, rate_hz=200.0, timeout_s=60.0
    )
    assert np.corrcoef(true, est)[0, 1] > 0.99
    slope = np.polyfit(true, est, 1)[0]
    assert 0.95 < slope < 1.05
    # the master background was built from the replayed background file first
    assert "background_built" in (tmp_path / "daemon.log").read_text()
    # offline estimation (same preprocessing, same master) gives the daemon's numbers:
    # object row i of the CSV is frame seq 20 + i (the 20 backgrounds go first)
    out = tmp_path / "offline.csv"
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "estimate", str(ramp), "--model", str(model),
         "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    offline = np.loadtxt(out, delimiter=",", skiprows=1, usecols=(2, 4))
    np.testing.assert_allclose(est, offline[seq - 20, 0], atol=0.01)
    np.testing.assert_array_equal(true, offline[seq - 20, 1])


def _shipped_model_name() -> str:
    import onnxruntime as ort

    from service.model_meta import default_model_path, read_metadata

    sess = ort.InferenceSession(str(default_model_path()), providers=["CPUExecutionProvider"])
    return read_metadata(sess).name


@pytest.mark.slow
def test_replayed_t1_ramp_is_followed_by_the_s4_model(tmp_path: Path) -> None:
    name = _shipped_model_name()
    if "placeholder" in name or "untrained" in name:
        pytest.skip(f"the shipped model is {name!r}: it cannot follow a ramp")
    ramp = tmp_path / "t1"
    subprocess.run(
        [sys.executable, "-m", "sim_bench.cli", "ramp", "--preset", "T1", "--out", str(ramp),
         "--quiet"],
        cwd=REPO, check=True, timeout=3000,
    )  # fmt: skip
    true, est, _ = replay_through_daemon(tmp_path, ramp, model=None, rate_hz=100.0, timeout_s=600.0)
    # the paper's on-bench scoring: one value per focus step (the mean of its shots)
    steps = np.unique(true)
    step_mean = np.array([est[true == s].mean() for s in steps])
    assert np.corrcoef(steps, step_mean)[0, 1] > 0.9
    slope = np.polyfit(steps, step_mean, 1)[0]
    assert 0.5 < slope < 1.5
