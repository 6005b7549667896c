"""The benchmark's pacing, matching and report, against an in-process echo daemon."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq

from service import bench_load as load
from service import bench_stats as stats
from service import benchmark as bm
from service.clitools import run_cli
from service.loopback import free_endpoint, free_endpoints
from service.model_meta import ModelMetadata
from service.protocol import (
    TOPIC_FRAME,
    EstimateMsg,
    FrameKind,
    decode_frame,
    encode_estimate,
)
from service.window import find_star, subtract_background

WINDOW_PX = 16
META = ModelMetadata(
    name="tiny",
    band="K",
    pixscale_arcsec=0.05,
    input_shape=(WINDOW_PX, WINDOW_PX),
    scenario="S4",
    valid_range_nm=(-500.0, 500.0),
)

REPORT_KEYS = {
    "frames_published",
    "frames_estimated",
    "frames_lost",
    "frames_accepted",
    "rejected_by_reason",
    "published_fps",
    "estimated_fps",
    "latency_daemon",
    "latency_send_to_receive",
    "onnxruntime",
    "throughput_ratio",
    "model",
}


@pytest.fixture
def model_path(tiny_model: Any) -> Path:
    """The conftest's tiny model (16 px window, K band, 0.05 arcsec/px, like META)."""
    assert tiny_model.meta.input_shape == META.input_shape
    return Path(tiny_model.path)


class EchoDaemon:
    """Connects to the frame endpoint and answers each object frame with an estimate.

    Odd ``seq`` are "rejected" with reason ``low_flux`` so the report's
    rejection count can be checked.
    """

    def __init__(self, frames_endpoint: str) -> None:
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, TOPIC_FRAME)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.connect(frames_endpoint)
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        port = self.pub.bind_to_random_port("tcp://127.0.0.1")
        self.results_endpoint = f"tcp://127.0.0.1:{port}"
        self.seqs: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            if not self.sub.poll(20):
                continue
            t_rx = time.monotonic()
            header, _ = decode_frame(self.sub.recv_multipart())
            self.seqs.append(header.seq)
            if header.kind is not FrameKind.OBJECT:
                continue
            ok = header.seq % 2 == 0
            msg = EstimateMsg(
                frame_seq=header.seq,
                t=time.time(),
                accepted=ok,
                reason=None if ok else "low_flux",
                estimate_nm=1.0 if ok else None,
                raw_estimate_nm=1.0,
                latency_s=time.monotonic() - t_rx,
            )
            self.pub.send_multipart(encode_estimate(msg))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sub.close(linger=0)
        self.pub.close(linger=0)
        self.ctx.term()


@pytest.fixture
def echo() -> Iterator[tuple[str, EchoDaemon]]:
    frames_endpoint = free_endpoint()
    daemon = EchoDaemon(frames_endpoint)
    yield frames_endpoint, daemon
    daemon.stop()


def test_synthetic_frames_look_like_the_model_wants() -> None:
    tpls = load.synthetic_templates(META, np.random.default_rng(1), n=4)
    for t in tpls:
        assert t.pixels.shape == META.input_shape and t.pixels.dtype.str == "<u2"
        assert t.band == "K" and t.pixscale_arcsec == 0.05
        assert int(t.pixels.max()) < 60_000  # not saturated
        sub = subtract_background(t.pixels)
        assert sub.sum() > 1e5  # well above any flux floor
        cy, cx = find_star(sub)
        assert abs(cy - WINDOW_PX // 2) <= 2 and abs(cx - WINDOW_PX // 2) <= 2
    assert not np.array_equal(tpls[0].pixels, tpls[1].pixels)


class FakeClock:
    """Monotonic clock whose sleep oversleeps by a fixed amount, like a loaded kernel."""

    def __init__(self, oversleep_s: float) -> None:
        self.now = 100.0
        self.oversleep_s = oversleep_s

    def __call__(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.now += dt + self.oversleep_s


class FakePub:
    def __init__(self) -> None:
        self.sent: list[list[Any]] = []

    def send_multipart(self, parts: list[Any], copy: bool = True) -> None:
        self.sent.append(parts)


def test_pacing_follows_an_absolute_schedule_without_drift() -> None:
    clock = FakeClock(oversleep_s=0.3e-3)
    pub = FakePub()
    tpls = load.synthetic_templates(META, np.random.default_rng(0), n=2)
    send_s, late = load.publish_paced(
        pub,  # type: ignore[arg-type]
        tpls,
        seq0=7,
        n_frames=500,
        rate_hz=1000.0,
        clock=clock,
        sleep=clock.sleep,
    )
    due = 100.0 + np.arange(500) * 1e-3
    # each send is late by at most one oversleep, never by an accumulated sum
    assert np.all(send_s - due >= 0) and np.all(send_s - due <= 0.31e-3)
    assert late == 0
    seqs = [decode_frame(p)[0].seq for p in pub.sent]
    assert seqs == list(range(7, 507))


def test_pacing_counts_late_frames_without_slowing_down() -> None:
    clock = FakeClock(oversleep_s=0.0)
    pub = FakePub()
    tpls = load.synthetic_templates(META, np.random.default_rng(0), n=1)

    def stall_once(dt: float) -> None:
        clock.sleep(dt)
        if len(pub.sent) == 10:
            clock.now += 5e-3  # a 5 ms hiccup after frame 10

    send_s, late = load.publish_paced(
        pub,  # type: ignore[arg-type]
        tpls,
        seq0=0,
        n_frames=100,
        rate_hz=1000.0,
        clock=clock,
        sleep=stall_once,
    )
    # the schedule catches up: the last frame is still due at t0 + 99 ms
    assert send_s[-1] - send_s[0] == pytest.approx(99e-3, abs=1e-6)
    assert 1 <= late <= 5


def test_quantiles_ms() -> None:
    q = stats.quantiles_ms(np.linspace(0.0, 1e-3, 1001))
    assert q["p50_ms"] == pytest.approx(0.5) and q["p99_ms"] == pytest.approx(0.99)
    assert q["max_ms"] == pytest.approx(1.0)
    assert stats.quantiles_ms([])["p50_ms"] is None


def test_run_bench_matches_estimates_by_seq(echo: tuple[str, EchoDaemon]) -> None:
    frames_endpoint, daemon = echo
    cfg = bm.BenchConfig(
        rate_hz=400.0,
        duration_s=0.5,
        frames_endpoint=frames_endpoint,
        results_endpoint=daemon.results_endpoint,
        warmup_s=0.1,
        connect_timeout_s=5.0,
    )
    tpls = load.synthetic_templates(META, np.random.default_rng(0), n=4)
    res = bm.run_bench(cfg, tpls)
    n = res["frames_published"]
    assert n == 200
    # a loopback echo loses nothing; odd seqs were "rejected"
    assert res["frames_estimated"] == n and res["frames_lost"] == 0
    assert res["rejected_by_reason"] == {"low_flux": n // 2}
    assert res["frames_accepted"] == n - n // 2
    # frames before the SUB joined are gone (slow joiner); from then on the daemon
    # saw one gap-free sequence through connection, warm-up and measurement
    first = daemon.seqs[0]
    assert daemon.seqs == list(range(first, first + len(daemon.seqs)))
    for key in ("latency_daemon", "latency_send_to_receive"):
        q = res[key]
        assert q["p50_ms"] is not None and 0 <= q["p50_ms"] <= q["p90_ms"] <= q["p99_ms"]


def test_run_bench_without_daemon_is_a_bench_error() -> None:
    frames_endpoint, results_endpoint = free_endpoints(2)
    cfg = bm.BenchConfig(
        frames_endpoint=frames_endpoint,
        results_endpoint=results_endpoint,
        connect_timeout_s=0.3,
    )
    with pytest.raises(bm.BenchError, match=r"no focus\.estimate"):
        bm.run_bench(cfg, load.synthetic_templates(META, np.random.default_rng(0), n=1))


def test_raw_onnxruntime_timing(model_path: Path) -> None:
    rng = np.random.default_rng(0)
    windows = rng.normal(size=(5, 1, WINDOW_PX, WINDOW_PX)).astype(np.float32)
    from service.estimator import load_model

    model = load_model(model_path, sha256_pin=None, intra_op_threads=1, inter_op_threads=1)
    raw = bm.raw_onnxruntime(model, windows, batch=8, threads=1, time_s=0.1)
    assert raw["batch_size"] == 8 and raw["threads"] == 1
    assert raw["batch1_median_ms"] > 0 and raw["batch_fps"] > 0
    assert raw["batch1_fps"] == pytest.approx(1e3 / raw["batch1_median_ms"])


def bench_cli(*argv: str) -> int:
    return run_cli("focusloop", "", ["service.commands.bench"], ["bench", *argv])


def test_bench_cli_prints_json_report(
    echo: tuple[str, EchoDaemon], model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frames_endpoint, daemon = echo
    rc = bench_cli(
        "--rate", "300", "--duration-s", "0.3", "--model", str(model_path),
        "--frames-endpoint", frames_endpoint, "--results-endpoint", daemon.results_endpoint,
        "--ort-time-s", "0.05",
    )  # fmt: skip
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report.keys() >= REPORT_KEYS
    assert report["model"]["input_shape"] == [WINDOW_PX, WINDOW_PX]
    assert report["frames_published"] == report["frames_estimated"] + report["frames_lost"]
    assert report["daemon_lifetime"] is None  # no daemon of its own to time


@pytest.mark.parametrize(("exit_code", "shutdown_s"), [(1, None), (0, 0.25)])
def test_bench_warns_of_a_started_daemon_that_exits_badly(
    exit_code: int,
    shutdown_s: float | None,
    echo: tuple[str, EchoDaemon],
    model_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A non-zero exit is warned of; a clean one (the mutation round) is not."""
    frames_endpoint, daemon = echo

    @contextlib.contextmanager
    def fake_daemon(_model: Path, *, lifetime: bm.DaemonLifetime) -> Iterator[bm.DaemonEndpoints]:
        lifetime.start_s = 1.5
        yield bm.DaemonEndpoints(
            frames=frames_endpoint, publish=daemon.results_endpoint, control="tcp://127.0.0.1:1"
        )
        lifetime.sigterm_to_exit_s, lifetime.exit_code = shutdown_s, exit_code

    monkeypatch.setattr(bm, "started_daemon", fake_daemon)
    rc = bench_cli(
        "--start-daemon", "--rate", "300", "--duration-s", "0.3", "--model", str(model_path),
        "--ort-time-s", "0.05",
    )  # fmt: skip
    assert rc == 0
    out, err = capsys.readouterr()
    life = json.loads(out)["daemon_lifetime"]
    assert life == {"start_s": 1.5, "sigterm_to_exit_s": shutdown_s, "exit_code": exit_code}
    warned = "focusloop: warning: the started daemon exited with 1" in err
    assert warned is (exit_code == 1) and ("warning" in err) is (exit_code == 1)


def _closed_loop_report(
    echo: tuple[str, EchoDaemon],
    model_path: Path,
    capsys: pytest.CaptureFixture[str],
    *extra: str,
) -> dict[str, Any]:
    if "--nice" not in extra:
        extra = (*extra, "--nice", "0")  # never renice the test process itself
    frames_endpoint, daemon = echo
    rc = bench_cli(
        "--rate", "0", "--duration-s", "0.3", "--model", str(model_path), "--inflight", "4",
        "--frames-endpoint", frames_endpoint, "--results-endpoint", daemon.results_endpoint,
        "--ort-time-s", "0.05", *extra,
    )  # fmt: skip
    assert rc == 0
    report: dict[str, Any] = json.loads(capsys.readouterr().out)
    return report


def test_bench_cli_closed_loop(
    echo: tuple[str, EchoDaemon], model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = _closed_loop_report(echo, model_path, capsys)
    assert report["mode"].startswith("closed-loop") and report["frames_published"] > 0
    assert report["throughput_ratio"] is not None


def test_bench_cli_rounds_bracket_each_run_with_raw_timings(
    echo: tuple[str, EchoDaemon], model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = _closed_loop_report(echo, model_path, capsys, "--rounds", "3")
    rounds = report["rounds"]
    assert len(rounds) == 3 and all(r["estimated_fps"] > 0 for r in rounds)
    # consecutive rounds share the raw timing between them
    assert [r["raw_batch_fps_after"] for r in rounds[:-1]] == [
        r["raw_batch_fps_before"] for r in rounds[1:]
    ]
    ratios = sorted(r["throughput_ratio"] for r in rounds)
    assert report["throughput_ratio"] == ratios[1]


def test_round_summaries_and_the_median_round() -> None:
    def res(fps: float) -> dict[str, Any]:
        return {"estimated_fps": fps, "frames_lost": 0, "latency_daemon": {"p99_ms": 1.0}}

    raws = [{"batch_fps": v} for v in (1000.0, 3000.0, 1000.0, 1000.0)]
    rounds = stats.round_summaries([res(1000.0), res(1500.0), res(0.0)], raws)
    assert [r["throughput_ratio"] for r in rounds] == [0.5, 0.75, None]
    assert stats.median_round(rounds) == 0  # None sorts lowest; median of (None, 0.5, 0.75)
    assert stats.median_round(rounds[:2]) == 0  # even count: the lower of the two middle ones
    with pytest.raises(ValueError, match="raw timings"):
        stats.round_summaries([res(1.0)], raws)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--rate", "-1"], "--rate"),
        (["--duration-s", "0"], "--duration-s"),
        (["--model", "/nonexistent.onnx"], "--model"),
        (["--data", "/nonexistent-dir"], "--data"),
    ],
)
def test_bench_cli_bad_input(
    argv: list[str], needle: str, model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if "--model" not in argv:
        argv = [*argv, "--model", str(model_path)]
    assert bench_cli(*argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_bench_against_a_started_daemon(
    model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = bench_cli(
        "--start-daemon", "--rate", "200", "--duration-s", "1", "--model", str(model_path),
        "--ort-time-s", "0.05",
    )  # fmt: skip
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report.keys() >= REPORT_KEYS and report["started_daemon"] is True
    assert report["frames_published"] > 0
    life = report["daemon_lifetime"]
    # a clean SIGTERM shutdown: exit 0, well inside the bench's 10 s kill
    assert life["exit_code"] == 0
    assert 0 < life["sigterm_to_exit_s"] < 10 and life["start_s"] > 0


def write_ramp(directory: Path) -> None:
    from service.fitsfiles import FileHeader
    from service.fitswrite import write_frame_file

    rng = np.random.default_rng(3)
    stars = np.stack([t.pixels for t in load.synthetic_templates(META, rng, n=3)])
    for i, focus in enumerate((-100.0, 100.0)):
        header = FileHeader(imagetyp="OBJECT", exptime_s=0.02, band="K", pixscale_arcsec=0.05)
        table = {"FOCUSNM": np.full(3, focus)}
        write_frame_file(directory / f"step{i}.fits", stars, header, table)
    bg = FileHeader(imagetyp="DARK", exptime_s=0.02, band="K", pixscale_arcsec=0.05)
    write_frame_file(directory / "dark.fits", np.full((2, 16, 16), 1000, np.uint16), bg)


def test_fits_templates_take_object_frames_in_order(tmp_path: Path) -> None:
    write_ramp(tmp_path)
    tpls = load.fits_templates(tmp_path)
    assert len(tpls) == 6  # the dark is not sent
    assert [t.focus_nm for t in tpls] == [-100.0] * 3 + [100.0] * 3
    assert all(t.pixels.dtype.str == "<u2" and t.exptime_s == 0.02 for t in tpls)
    # the wire message round-trips with the file's truth
    header, pixels = decode_frame(load.frame_parts(tpls[4], 9, 0.0))
    assert header.focus_nm == 100.0 and np.array_equal(pixels, tpls[4].pixels)


def test_fits_templates_send_each_file_dtype_as_the_replay_does(tmp_path: Path) -> None:
    # 64-bit integers go as float64 (exact), 8-bit ones widen to uint16: the
    # mapping of service.outgoing.wire_dtype, which the replay uses too
    from astropy.io import fits

    from service.fitsfiles import FileHeader
    from service.fitswrite import write_frame_file

    header = FileHeader(imagetyp="OBJECT", exptime_s=0.02, band="K", pixscale_arcsec=0.05)
    pixels = np.arange(2 * 16 * 16, dtype=np.int32).reshape(2, 16, 16) % 200
    write_frame_file(tmp_path / "a.fits", pixels, header, {"FOCUSNM": np.full(2, 5.0)})
    for name, dtype in (("b.fits", np.int64), ("c.fits", np.uint8)):
        with fits.open(tmp_path / "a.fits") as hdul:
            hdul[0].data = hdul[0].data.astype(dtype)  # BITPIX 64 and 8
            hdul.writeto(tmp_path / name)
    tpls = load.fits_templates(tmp_path)
    assert [t.pixels.dtype.str for t in tpls] == ["<i4"] * 2 + ["<f8"] * 2 + ["<u2"] * 2
    for i, t in enumerate(tpls):
        _, sent = decode_frame(load.frame_parts(t, 1, 0.0))
        assert np.array_equal(sent, pixels[i % 2])


def test_bench_cli_replays_fits_frames(
    echo: tuple[str, EchoDaemon],
    model_path: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    write_ramp(tmp_path)
    frames_endpoint, daemon = echo
    rc = bench_cli(
        "--rate", "200", "--duration-s", "0.2", "--model", str(model_path), "--data", str(tmp_path),
        "--frames-endpoint", frames_endpoint, "--results-endpoint", daemon.results_endpoint,
        "--ort-time-s", "0.05",
    )  # fmt: skip
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["source"].startswith("data:") and report["frames_published"] == 40


def test_bench_cli_endpoint_in_use_is_one_line(
    model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ctx = zmq.Context()
    taken = ctx.socket(zmq.PUB)
    port = taken.bind_to_random_port("tcp://127.0.0.1")
    try:
        assert bench_cli("--model", str(model_path), "--frames-endpoint",
                         f"tcp://127.0.0.1:{port}") == 2  # fmt: skip
        # progress lines ("bench: ...") may come first; the error is one line
        lines = capsys.readouterr().err.strip().splitlines()
        err = [ln for ln in lines if not ln.startswith("bench: ")]
        assert len(err) == 1 and "--frames-endpoint" in err[0]
    finally:
        taken.close(linger=0)
        ctx.term()


def test_closed_loop_lowers_the_bench_priority_once(
    echo: tuple[str, EchoDaemon],
    model_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[int] = []
    monkeypatch.setattr(bm, "lower_priority", calls.append)
    report = _closed_loop_report(echo, model_path, capsys, "--nice", "7", "--rounds", "2")
    assert calls == [7] and report["bench_nice"] == 7
    assert bench_cli("--nice", "25", "--model", str(model_path)) == 2
    assert "--nice" in capsys.readouterr().err


# Mutation probe (2026-12-25): the daemon-lifetime figures and the exit warning.


def test_the_lifetime_is_rounded_to_a_tenth_of_a_millisecond() -> None:
    life = bm.DaemonLifetime(start_s=1.23456789, sigterm_to_exit_s=0.333333, exit_code=0)
    assert life.as_json() == {"start_s": 1.2346, "sigterm_to_exit_s": 0.3333, "exit_code": 0}


def test_no_warning_without_a_started_daemon(
    echo: tuple[str, EchoDaemon], model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """No daemon of its own: nothing exited, whatever ``DaemonLifetime`` holds (None)."""
    frames_endpoint, daemon = echo
    rc = bench_cli(
        "--rate", "300", "--duration-s", "0.2", "--model", str(model_path),
        "--frames-endpoint", frames_endpoint, "--results-endpoint", daemon.results_endpoint,
        "--ort-time-s", "0.05",
    )  # fmt: skip
    assert rc == 0
    assert "warning" not in capsys.readouterr().err


def test_a_daemon_that_died_reports_its_own_exit_status(
    model_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Killed before the SIGTERM: its exit status (-9), and no shutdown time to report."""
    procs: list[subprocess.Popen[Any]] = []
    real_popen = subprocess.Popen

    def popen(*args: Any, **kwargs: Any) -> subprocess.Popen[Any]:
        procs.append(real_popen(*args, **kwargs))
        return procs[-1]

    monkeypatch.setattr(bm.subprocess, "Popen", popen)
    life = bm.DaemonLifetime()
    with bm.started_daemon(model_path, lifetime=life):
        (proc,) = procs
        proc.send_signal(signal.SIGKILL)
        proc.wait(10.0)
    assert life.exit_code == -signal.SIGKILL and life.sigterm_to_exit_s is None
    assert life.start_s is not None and life.start_s > 0
