"""End to end: the live bench and the real daemon process on loopback, the loop closed.

The fast variants run the bench in this process with the oracle stream (its
frames encode the focus exactly, see test_e2e_support.py) and the real
``focusloop serve`` in a child process with the oracle ONNX model, so the
whole path (wire protocol, background, preprocessing, estimator, loop,
offsets back to the bench, truth log) is exercised in a few seconds. The slow
variant runs ``make demo``'s orchestrator with the simulated S4 bench and the
shipped model.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from test_e2e_support import OracleStream, write_oracle_model

from service.client import ControlClient, ControlClientConfig
from service.control_protocol import Command, ControlRequest
from service.model_meta import default_model_path
from service.protocol import TOPIC_OFFSET, decode_offset
from sim_bench.children import Children, wait_for
from sim_bench.demo_config import Endpoints, daemon_argv, daemon_toml
from sim_bench.demo_scores import loop_scores
from sim_bench.drift import DriftConfig, DriftKind, make_drift
from sim_bench.live import LiveBench, LiveConfig
from sim_bench.live_sockets import open_sockets
from sim_bench.truthlog import TruthLog, read_truth_log


def _run_loop(
    tmp_path: Path, *, offset_limit_nm: float, open_s: float, closed_s: float
) -> tuple[Any, float, list[Any], dict[str, Any]]:
    ep = Endpoints.free()
    model = write_oracle_model(tmp_path / "oracle.onnx")
    cfg_path = tmp_path / "daemon.toml"
    cfg_path.write_text(
        daemon_toml(
            endpoints=ep,
            state_path=tmp_path / "state.json",
            model=model,
            gain=0.5,
            frames_per_update=5,
            step_limit_nm=100.0,
            offset_limit_nm=offset_limit_nm,
            accept_bands=("H",),
            pixscale_rtol=0.1,
        )
    )
    truth_path = tmp_path / "truth.csv"
    ctx = zmq.Context()
    live_cfg = LiveConfig(
        rate_hz=50.0,
        frames_endpoint=ep.frames,
        offsets_endpoint=ep.publish,
        control_endpoint=ep.bench_control,
        time_compression=60.0,
        startup_delay_s=0.2,
    )
    # the layer at 89.3 km (about +375 nm) descending 0.4 km/h, x60: +3.6 nm/s
    drift = make_drift(
        DriftConfig(kind=DriftKind.RAMP, start_km=89.3, rate_km_per_hour=-0.4),
        rng=np.random.default_rng(0),
    )
    offsets_seen: list[Any] = []
    daemon_ctl = ControlClient(ControlClientConfig(endpoint=ep.control, timeout_s=1.0))
    bench_ctl = ControlClient(ControlClientConfig(endpoint=ep.bench_control, timeout_s=1.0))
    stop = threading.Event()
    with Children() as kids, truth_path.open("w", newline="") as truth_file:
        daemon = kids.start("daemon", daemon_argv(cfg_path), tmp_path / "daemon.log")
        wait_for("daemon", daemon_ctl.status, timeout_s=60.0, alive=daemon.alive)
        sockets = open_sockets(ctx, live_cfg)
        watch = ctx.socket(zmq.SUB)
        watch.setsockopt(zmq.SUBSCRIBE, TOPIC_OFFSET)
        watch.connect(ep.publish)
        bench = LiveBench(
            config=live_cfg,
            stream=OracleStream(np.random.default_rng(1)),
            drift=drift,
            sockets=sockets,
            truth=TruthLog(truth_file),
        )
        th = threading.Thread(target=bench.run, args=(stop,), daemon=True)
        th.start()
        try:
            # slow joiner: ask for the background only once frames reach the daemon
            wait_for(
                "frames at the daemon",
                lambda: daemon_ctl.status()["frames_received"] > 0 or None,
                timeout_s=20.0,
            )
            daemon_ctl.background(10)
            bench_ctl.request(ControlRequest(cmd=Command.BACKGROUND, frames=10))
            t_end_open = time.time() + open_s
            while time.time() < t_end_open:
                time.sleep(0.05)
            daemon_ctl.close_loop()
            t_close = time.time()
            t_end = t_close + closed_s
            while time.time() < t_end:
                if watch.poll(50):
                    offsets_seen.append(decode_offset(watch.recv_multipart()))
            status = daemon_ctl.status()
        finally:
            stop.set()
            th.join(5)
            daemon_ctl.close()
            bench_ctl.close()
            watch.close(0)
            sockets.close()
            ctx.term()
        assert daemon.alive(), daemon.log_tail()
        log = daemon.log_tail(200_000)
    events = [json.loads(line).get("event") for line in log.splitlines() if line.startswith("{")]
    assert "background_built" in events
    return read_truth_log(truth_path), t_close, offsets_seen, status


def test_closed_loop_drives_the_true_residual_to_zero(tmp_path: Path) -> None:
    rows, t_close, offsets, status = _run_loop(
        tmp_path, offset_limit_nm=1100.0, open_s=2.0, closed_s=6.0
    )
    assert status["state"] == "closed"
    scores = loop_scores(rows, t_close=t_close, settle_s=2.0)
    # open loop: the residual is the sodium focus, ~+380 nm; closed: a few nm of lag and noise
    assert scores.open_phase_rms_nm > 300.0
    assert scores.n_closed > 50
    assert scores.closed_loop_rms_nm <= scores.open_loop_rms_nm / 5.0
    assert scores.max_abs_offset_nm <= 1100.0
    assert offsets and all(abs(o.offset_nm) <= 1100.0 for o in offsets)
    assert all(abs(o.delta_nm) <= 100.0 + 1e-9 for o in offsets)
    # the first closed updates were step-limited: 380 nm cannot be taken at once
    assert any("step_limit" in o.guards for o in offsets)


def test_offset_never_exceeds_its_limit(tmp_path: Path) -> None:
    rows, t_close, offsets, _ = _run_loop(tmp_path, offset_limit_nm=250.0, open_s=1.0, closed_s=4.0)
    assert rows.t.size > 100
    assert np.max(np.abs(rows.offset_nm)) <= 250.0
    assert all(abs(o.offset_nm) <= 250.0 for o in offsets)
    assert any("offset_limit" in o.guards for o in offsets)
    late = rows.t > t_close + 2.0
    # pinned at the limit: the residual is what the limit leaves, sodium focus - 250 nm
    np.testing.assert_allclose(rows.offset_nm[late], 250.0)
    assert np.all(rows.residual_focus_nm[late] > 100.0)


def _model_is_placeholder() -> bool:
    import onnxruntime as ort

    from service.model_meta import read_metadata

    path = default_model_path()
    if not path.is_file():
        return True
    meta = read_metadata(ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]))
    return "placeholder" in meta.name or "untrained" in meta.name


@pytest.mark.slow
def test_demo_closes_the_loop_on_the_simulated_bench(tmp_path: Path) -> None:
    if _model_is_placeholder():
        pytest.skip("the shipped model is the untrained placeholder: the loop cannot converge")
    from sim_bench.demo import run_demo
    from sim_bench.demo_config import DemoConfig

    scores = run_demo(
        DemoConfig(duration_s=120.0, open_s=25.0, settle_s=30.0, out_dir=tmp_path, watch=False)
    )
    assert scores is not None
    assert scores.closed_loop_rms_nm <= scores.open_loop_rms_nm / 5.0
    assert scores.max_abs_offset_nm <= 1100.0
    assert (tmp_path / "closed_loop.png").stat().st_size > 10_000
