"""``model.resample``: the daemon reads frames of another band or pixel scale (in-process)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import zmq
from conftest import TinyModel
from test_daemon_support import header, inproc_daemon, star_frame

from service import protocol as P
from service.config import DaemonConfig
from service.sampling import BAND_CENTRE_M, resampling_to_model
from service.window import preprocess

# an H frame whose pixel is half the tiny K model's pixel in lambda/D: zoom 2
H_PIXSCALE = 0.025 * BAND_CENTRE_M["H"] / BAND_CENTRE_M["K"]


def _config(tiny: TinyModel, **model: Any) -> DaemonConfig:
    return DaemonConfig.model_validate(
        {
            "endpoints": {
                "frames": "inproc://frames",
                "publish": "inproc://out",
                "control": "inproc://ctl",
            },
            "model": {"path": str(tiny.path), **model},
            "loop": {"frames_per_update": 100, "initial_state": "closed"},
        }
    )


def _run(
    tiny: TinyModel, cfg: DaemonConfig, tmp: Path, frames: list[tuple[Any, dict[str, Any]]]
) -> tuple[dict[int, P.EstimateMsg], Any]:
    """Send ``frames`` (pixels, header overrides) through one batch; the estimates by seq."""

    class Session:
        def run(self, names: Any, feed: dict[str, Any]) -> list[Any]:
            (x,) = feed.values()
            return [x.sum(axis=(1, 2, 3))[:, None] * 0.01]

    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind("inproc://frames")
    d = inproc_daemon(cfg, Session(), tiny.meta, ctx, tmp)
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect("inproc://out")
    try:
        probe = star_frame(5000.0, shape=(16, 16))
        for _ in range(200):  # the subscription reaches the PUB asynchronously
            pub.send_multipart([P.TOPIC_FRAME, P.pack(header(0, shape=[16, 16])), probe.tobytes()])
            if d.source.socket.poll(10):
                break
        d.source.drain(1000)
        for seq, (px, over) in enumerate(frames, start=1):
            h = header(seq, shape=list(px.shape), **over)
            pub.send_multipart([P.TOPIC_FRAME, P.pack(h), px.astype("<f4").tobytes()])
        batch: list[Any] = []
        for _ in range(100):
            if d.source.socket.poll(20):
                batch += d.source.drain(100)
            if len(batch) >= len(frames):
                break
        d.process(batch)
        out: dict[int, P.EstimateMsg] = {}
        while sub.poll(100):
            m = P.decode_published(sub.recv_multipart())
            if isinstance(m, P.EstimateMsg):
                out[m.frame_seq] = m
        return out, d
    finally:
        d.shutdown()
        ctx.destroy(linger=0)


def test_frames_of_another_band_are_rebinned_and_scaled(
    tiny_model: TinyModel, tmp_path: Path
) -> None:
    cfg = _config(tiny_model, resample=True, accept_bands=["K", "H"])
    res = resampling_to_model(tiny_model.meta, frame_band="H", frame_pixscale_arcsec=H_PIXSCALE)
    assert res.zoom == pytest.approx(2.0)
    h_frame = star_frame(8000.0, shape=(40, 40), sigma_px=2.5)
    k_frame = star_frame(8000.0, shape=(16, 16))
    bright = star_frame(90000.0, shape=(40, 40), sigma_px=2.5)  # 900 nm: beyond the 600 nm range
    frames = [
        (h_frame, {"band": "H", "pixscale": H_PIXSCALE}),
        (k_frame, {}),
        (h_frame, {"band": "H", "pixscale": 0.5}),  # zoom 0.08: refused
        (h_frame[:24, :24].copy(), {"band": "H", "pixscale": H_PIXSCALE}),  # span is 32 px
        (bright, {"band": "H", "pixscale": H_PIXSCALE}),
    ]
    est, _ = _run(tiny_model, cfg, tmp_path, frames)
    want_h = 0.01 * float(preprocess(h_frame, window_px=16, resampling=res).sum()) * res.focus_scale
    assert est[1].accepted and est[1].estimate_nm == pytest.approx(want_h, rel=1e-5)
    assert est[1].raw_estimate_nm == pytest.approx(want_h, rel=1e-5)
    # the K frame is the model's own camera: no rebinning, no scaling
    want_k = 0.01 * float(preprocess(k_frame, window_px=16).sum())
    assert est[2].estimate_nm == pytest.approx(want_k, rel=1e-5)
    assert (est[3].accepted, est[3].reason) == (False, "pixscale")
    assert (est[4].accepted, est[4].reason) == (False, "shape")
    # the range guard acts in the model's units, then the scale applies to both values
    raw_model = 0.01 * float(preprocess(bright, window_px=16, resampling=res).sum())
    assert raw_model > 600.0
    assert est[5].estimate_nm == pytest.approx(600.0 * res.focus_scale, rel=1e-6)
    assert est[5].raw_estimate_nm == pytest.approx(raw_model * res.focus_scale, rel=1e-5)


def test_without_resample_other_cameras_are_refused(tiny_model: TinyModel, tmp_path: Path) -> None:
    cfg = _config(tiny_model, accept_bands=["K", "H"])
    h_frame = star_frame(8000.0, shape=(40, 40), sigma_px=2.5)
    est, _ = _run(tiny_model, cfg, tmp_path, [(h_frame, {"band": "H", "pixscale": H_PIXSCALE})])
    assert (est[1].accepted, est[1].reason) == (False, "pixscale")
