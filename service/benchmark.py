"""End-to-end benchmark of a running daemon: paced frames in, ``focus.estimate`` out.

The benchmark is a frame source (it binds the frames PUB endpoint the
daemon connects to) and a client of the daemon's results PUB. It publishes
synthetic star frames shaped like the model's input (or recorded FITS frames)
on an absolute monotonic schedule, so pacing errors never accumulate into
drift, matches every ``focus.estimate`` to its frame by ``frame_seq`` and
reports achieved rates, lost frames and latency quantiles. It then times the
same model directly with onnxruntime in this process, so the daemon's
throughput can be compared with the raw inference throughput on the same
machine.

With ``rate_hz = 0`` the benchmark runs closed-loop instead: at most
``inflight`` frames are outstanding, a new one is sent as each estimate
arrives. That measures the daemon's capacity without a busy publisher
stealing the CPU the daemon needs.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zmq
from pydantic import BaseModel, ConfigDict, Field

from service.loopback import free_endpoints
from service.model_meta import ModelMetadata
from service.protocol import (
    DEFAULT_FRAME_ENDPOINT,
    DEFAULT_PUB_ENDPOINT,
    TOPIC_ESTIMATE,
    WIRE_DTYPES,
    EstimateMsg,
    FrameHeader,
    FrameKind,
    ProtocolError,
    decode_published,
    encode_frame,
)

Clock = Callable[[], float]


class BenchError(RuntimeError):
    """The benchmark could not run (no daemon answering, no frames...); one line."""


class BenchConfig(BaseModel):
    """What to send, how fast and for how long.

    Attributes
    ----------
    rate_hz
        Target frame rate, frames/s; 0 runs closed-loop (see module docstring).
    duration_s
        Length of the measured run, s.
    frames_endpoint
        Endpoint the benchmark binds its frame PUB on (the daemon connects).
    results_endpoint
        The daemon's results PUB endpoint (the benchmark connects).
    inflight
        Closed-loop mode only: most frames sent but not yet estimated. The
        default, 256, is 8 batches of 32: enough to keep a batch in the
        daemon's model, the next one being decoded and the estimates of the
        last one on their way back, with frames to spare in transit.
    warmup_s
        Frames sent after the first estimate arrives and before measuring, s.
    connect_timeout_s
        Longest wait for the first estimate, s.
    drain_s
        Longest wait for outstanding estimates after the last frame, s.
    ort_batch
        Batch size of the raw onnxruntime throughput measurement.
    ort_threads
        onnxruntime intra-op threads for the raw measurement (the daemon's
        ``model.intra_op_threads``, 1 by default, for a like-for-like ratio).
    ort_time_s
        Time spent on each raw onnxruntime measurement, s.
    seed
        Seed of the synthetic frames' noise.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    rate_hz: float = Field(default=1000.0, ge=0.0, le=1e6)
    duration_s: float = Field(default=60.0, gt=0.0)
    frames_endpoint: str = Field(default=DEFAULT_FRAME_ENDPOINT, min_length=1)
    results_endpoint: str = Field(default=DEFAULT_PUB_ENDPOINT, min_length=1)
    inflight: int = Field(default=256, ge=1, le=100_000)
    warmup_s: float = Field(default=1.0, ge=0.0)
    connect_timeout_s: float = Field(default=15.0, gt=0.0)
    drain_s: float = Field(default=2.0, ge=0.0)
    ort_batch: int = Field(default=32, ge=1, le=4096)
    ort_threads: int = Field(default=1, ge=0)
    ort_time_s: float = Field(default=2.0, gt=0.0)
    seed: int = 0


@dataclass(frozen=True)
class FrameTemplate:
    """One frame to send (its header fields other than ``seq`` and ``t``)."""

    pixels: npt.NDArray[Any]
    kind: FrameKind
    band: str
    pixscale_arcsec: float
    exptime_s: float
    focus_nm: float | None = None


# --------------------------------------------------------------------------- frames


def synthetic_templates(
    meta: ModelMetadata, rng: np.random.Generator, *, n: int = 16, exptime_s: float = 0.01
) -> list[FrameTemplate]:
    """``n`` noisy star frames the size of the model window, in uint16 ADU.

    An elliptical Gaussian star (the diversity astigmatism makes real
    spots elongated) of about 2e5 ADU total on a 1000 ADU bias with Gaussian
    read noise, centred within a pixel of the middle so the window search has
    work to do. The physics does not matter here, only that the daemon treats
    them like real frames (none saturated, none below the flux floor).
    """
    ny, nx = meta.input_shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(np.float64)
    out = []
    for _ in range(n):
        cy, cx = ny / 2 + rng.uniform(-1, 1), nx / 2 + rng.uniform(-1, 1)
        sy, sx = rng.uniform(1.5, 3.0), rng.uniform(1.5, 3.0)
        star = np.exp(-0.5 * (((yy - cy) / sy) ** 2 + ((xx - cx) / sx) ** 2))
        star *= 2e5 / star.sum()
        img = 1000.0 + star + rng.normal(0.0, 5.0, size=star.shape)
        out.append(
            FrameTemplate(
                pixels=np.clip(np.rint(img), 0, 65535).astype("<u2"),
                kind=FrameKind.OBJECT,
                band=meta.band,
                pixscale_arcsec=meta.pixscale_arcsec,
                exptime_s=exptime_s,
            )
        )
    return out


def fits_templates(directory: Path, *, max_frames: int = 2000) -> list[FrameTemplate]:
    """Object frames of a recorded ramp or data set (``fits-frames.md``), in file order."""
    from service.fitsfiles import FitsLayoutError, split_directory

    try:
        _, objects = split_directory(directory)
    except FitsLayoutError as exc:
        raise BenchError(f"--data {directory}: {exc}") from None
    out: list[FrameTemplate] = []
    for f in objects:
        for i in range(f.n_frames):
            if len(out) >= max_frames:
                return out
            arr = f.data[i]
            # the wire takes little-endian dtypes only; FITS gives big-endian
            wire = arr.dtype.newbyteorder("<")
            if wire.str not in WIRE_DTYPES:
                wire = np.dtype("<f4")
            out.append(
                FrameTemplate(
                    pixels=arr.astype(wire),
                    kind=FrameKind.OBJECT,
                    band=f.header.band,
                    pixscale_arcsec=f.header.pixscale_arcsec,
                    exptime_s=f.header.exptime_s,
                    focus_nm=f.focus_nm(i),
                )
            )
    if not out:
        raise BenchError(f"--data {directory}: no OBJECT frames")
    return out


def frame_parts(tpl: FrameTemplate, seq: int, t: float) -> list[bytes]:
    """The wire message of ``tpl`` with sequence number ``seq`` and time ``t``."""
    header = FrameHeader(
        seq=seq,
        t=t,
        exptime_s=tpl.exptime_s,
        shape=(int(tpl.pixels.shape[0]), int(tpl.pixels.shape[1])),
        dtype=tpl.pixels.dtype.str,
        kind=tpl.kind,
        band=tpl.band,
        pixscale_arcsec=tpl.pixscale_arcsec,
        focus_nm=tpl.focus_nm,
        source="focusloop-bench",
    )
    return encode_frame(header, tpl.pixels)


# --------------------------------------------------------------------------- receive


class EstimateCollector:
    """Receives ``focus.estimate`` in a thread and records when each ``frame_seq`` came.

    Parameters
    ----------
    sock
        A SUB socket already connected to the daemon's results endpoint.
    clock
        Monotonic clock shared with the publisher (send-to-receive latency).
    on_estimate
        Called (in the receiver thread) after each recorded estimate.
    """

    def __init__(
        self,
        sock: zmq.Socket[Any],
        *,
        clock: Clock = time.monotonic,
        on_estimate: Callable[[], None] | None = None,
    ) -> None:
        self._sock = sock
        self._clock = clock
        self._on_estimate = on_estimate
        self.recv_s: dict[int, float] = {}
        self.latency_s: dict[int, float] = {}
        self.reason: dict[int, str | None] = {}
        self.invalid = 0
        self.first = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-collector", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._sock.poll(20):
                self.receive_ready()

    def receive_ready(self) -> int:
        """Record every message already waiting; returns how many estimates came.

        The thread calls it; so does the closed-loop run, in its own thread,
        after :meth:`stop` (a ZeroMQ socket belongs to one thread at a time).
        """
        n = 0
        while True:
            try:
                parts = self._sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return n
            now = self._clock()
            try:
                msg = decode_published(parts)
            except ProtocolError:
                self.invalid += 1
                continue
            if not isinstance(msg, EstimateMsg):
                continue
            self.recv_s[msg.frame_seq] = now
            self.latency_s[msg.frame_seq] = msg.latency_s
            self.reason[msg.frame_seq] = None if msg.accepted else (msg.reason or "?")
            self.first.set()
            n += 1
            if self._on_estimate is not None:
                self._on_estimate()


# --------------------------------------------------------------------------- send


def publish_paced(
    sock: zmq.Socket[Any],
    templates: Sequence[FrameTemplate],
    *,
    seq0: int,
    n_frames: int,
    rate_hz: float,
    clock: Clock = time.monotonic,
    wall: Clock = time.time,
    sleep: Callable[[float], None] = time.sleep,
    permits: threading.Semaphore | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[npt.NDArray[np.float64], int]:
    """Send ``n_frames`` frames with seq ``seq0 ...``; return their send times and late count.

    Frame i is due at ``t0 + i / rate_hz`` (absolute schedule on the monotonic
    clock: a late frame does not delay the ones after it). A frame sent more
    than one period after its due time counts as late. With ``rate_hz = 0``
    each send first takes one of ``permits`` (released per estimate), giving
    up after 50 ms so that a lost frame cannot stall the run.
    """
    send_s = np.empty(n_frames, dtype=np.float64)
    period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
    late = 0
    t0 = clock()
    for i in range(n_frames):
        if rate_hz > 0:
            due = t0 + i * period_s
            wait = due - clock()
            if wait > 0:
                sleep(wait)
            elif -wait > period_s:
                late += 1
        elif permits is not None:
            permits.acquire(timeout=0.05)
        parts = frame_parts(templates[i % len(templates)], seq0 + i, wall())
        send_s[i] = clock()
        sock.send_multipart(parts, copy=False)
        if progress is not None and i % 1000 == 0:
            progress(i)
    return send_s, late


# --------------------------------------------------------------------------- stats


def quantiles_ms(values_s: npt.ArrayLike) -> dict[str, float | None]:
    """p50/p90/p99/max of durations given in s, reported in ms (None when empty)."""
    v = np.asarray(values_s, dtype=np.float64)
    if v.size == 0:
        return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "max_ms": None}
    p50, p90, p99 = np.percentile(v, [50, 90, 99]) * 1e3  # s -> ms for the report
    return {
        "p50_ms": float(p50),
        "p90_ms": float(p90),
        "p99_ms": float(p99),
        "max_ms": float(v.max() * 1e3),
    }


def summarise(
    *,
    seq0: int,
    send_s: npt.NDArray[np.float64],
    collector: EstimateCollector,
    late: int,
) -> dict[str, Any]:
    """Rates, losses and latencies of the measured frames ``seq0 .. seq0 + len(send_s) - 1``."""
    n = int(send_s.size)
    seqs = [s for s in range(seq0, seq0 + n) if s in collector.recv_s]
    recv = np.array([collector.recv_s[s] for s in seqs], dtype=np.float64)
    sent_at = np.array([send_s[s - seq0] for s in seqs], dtype=np.float64)
    daemon = np.array([collector.latency_s[s] for s in seqs], dtype=np.float64)
    reasons: dict[str, int] = {}
    for s in seqs:
        r = collector.reason[s]
        if r is not None:
            reasons[r] = reasons.get(r, 0) + 1
    span_pub = float(send_s[-1] - send_s[0]) if n > 1 else 0.0
    span_est = float(recv.max() - send_s[0]) if recv.size else 0.0
    return {
        "frames_published": n,
        "frames_estimated": len(seqs),
        "frames_lost": n - len(seqs),
        "frames_accepted": len(seqs) - sum(reasons.values()),
        "rejected_by_reason": reasons,
        "late_sends": late,
        "published_fps": (n - 1) / span_pub if span_pub > 0 else None,
        "estimated_fps": len(seqs) / span_est if span_est > 0 else None,
        "latency_daemon": quantiles_ms(daemon),
        "latency_send_to_receive": quantiles_ms(recv - sent_at),
    }


# --------------------------------------------------------------------------- raw onnxruntime


def raw_onnxruntime(
    model_path: Path,
    windows: npt.NDArray[np.float32],
    *,
    batch: int,
    threads: int,
    time_s: float,
    clock: Clock = time.perf_counter,
) -> dict[str, Any]:
    """Time the model directly: median per-window time at batch 1 and throughput at ``batch``.

    ``windows`` is ``(n, 1, ny, nx)`` float32, preprocessed like the daemon's
    input. Session options match the daemon's (sequential execution,
    ``threads`` intra-op threads, one inter-op thread).
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    sess = ort.InferenceSession(str(model_path), so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    for _ in range(5):  # first runs allocate; not part of the timing
        sess.run(None, {name: windows[:1]})
    one: list[float] = []
    t_end = clock() + time_s
    i = 0
    while clock() < t_end or len(one) < 20:
        x = windows[i % len(windows)][np.newaxis]
        t = clock()
        sess.run(None, {name: x})
        one.append(clock() - t)
        i += 1
    reps = -(-batch // len(windows))
    xb = np.ascontiguousarray(np.concatenate([windows] * reps)[:batch])
    sess.run(None, {name: xb})
    n_calls = 0
    t0 = clock()
    while clock() - t0 < time_s or n_calls < 3:
        sess.run(None, {name: xb})
        n_calls += 1
    elapsed = clock() - t0
    med = float(np.median(one))
    return {
        "threads": threads,
        "batch1_median_ms": med * 1e3,  # s -> ms for the report
        # the mean includes time lost to other processes; the median mostly does not
        "batch1_mean_ms": float(np.mean(one)) * 1e3,
        "batch1_fps": 1.0 / med,
        "batch_size": batch,
        "batch_fps": batch * n_calls / elapsed,
    }


def lower_priority(increment: int) -> None:
    """Lower this process's CPU priority (``nice``) by ``increment``; cannot be undone.

    On a machine with few cores the closed-loop load generator competes with
    the daemon it measures; at a lower priority it only takes what the daemon
    leaves, as a camera on another machine would.
    """
    os.nice(increment)


def round_summaries(
    results: Sequence[dict[str, Any]], raws: Sequence[dict[str, Any]]
) -> list[dict[str, Any]]:
    """One line per measured run: its rates, losses and ratio to the raw timings around it.

    ``raws`` has one more entry than ``results``: the raw onnxruntime timing
    before the first run, then one after each run. A run's ratio is its
    estimated frames/s over the mean batch throughput of the timings just
    before and just after it, so a drift of the machine's speed during a
    session affects both sides alike.
    """
    if len(raws) != len(results) + 1:
        raise ValueError(f"want {len(results) + 1} raw timings, got {len(raws)}")
    out = []
    for i, res in enumerate(results):
        before, after = raws[i]["batch_fps"], raws[i + 1]["batch_fps"]
        ref = 0.5 * (before + after)
        est = res["estimated_fps"]
        out.append(
            {
                "estimated_fps": est,
                "frames_lost": res["frames_lost"],
                "raw_batch_fps_before": before,
                "raw_batch_fps_after": after,
                "throughput_ratio": est / ref if est and ref > 0 else None,
                "latency_daemon_p99_ms": res["latency_daemon"]["p99_ms"],
            }
        )
    return out


def median_round(rounds: Sequence[dict[str, Any]]) -> int:
    """Index of the round whose throughput ratio is the median (the lower one if even)."""
    ratios = [r["throughput_ratio"] if r["throughput_ratio"] is not None else -1.0 for r in rounds]
    order = sorted(range(len(ratios)), key=ratios.__getitem__)
    return order[(len(order) - 1) // 2]


# --------------------------------------------------------------------------- daemon subprocess


@dataclass(frozen=True)
class DaemonEndpoints:
    """Where a started daemon listens."""

    frames: str
    publish: str
    control: str


def daemon_toml(model_path: Path, state_path: Path, ep: DaemonEndpoints) -> str:
    """A minimal ``focusloop serve`` config on the given loopback endpoints."""
    from service.config import render_toml

    return render_toml(
        {
            "endpoints": {"frames": ep.frames, "publish": ep.publish, "control": ep.control},
            "metrics": {"port": 0},
            "model": {"path": model_path},
            "state": {"path": state_path},
            "logging": {"level": "warning"},
        }
    )


@contextlib.contextmanager
def started_daemon(model_path: Path, *, timeout_s: float = 60.0) -> Iterator[DaemonEndpoints]:
    """Run ``python -m service.cli serve`` on free loopback ports; SIGTERM it on exit.

    Waits until the control socket answers ``status``. The daemon's output
    goes to a log file whose tail is shown if it fails to start.
    """
    from service.client import ControlClient, ControlClientConfig, ControlTimeoutError

    with tempfile.TemporaryDirectory(prefix="focusloop-bench-") as tmp:
        frames, publish, control = free_endpoints(3)
        ep = DaemonEndpoints(frames=frames, publish=publish, control=control)
        cfg = Path(tmp) / "focusloop.toml"
        cfg.write_text(daemon_toml(model_path.resolve(), Path(tmp) / "state.json", ep))
        log_path = Path(tmp) / "daemon.log"
        with log_path.open("wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "service.cli", "serve", "--config", str(cfg)],
                stdout=log,
                stderr=subprocess.STDOUT,
                env={k: v for k, v in os.environ.items() if not k.startswith("FOCUSLOOP_")},
            )
        try:
            client = ControlClient(ControlClientConfig(endpoint=ep.control, timeout_s=0.5))
            deadline = time.monotonic() + timeout_s
            with client:
                while True:
                    if proc.poll() is not None:
                        tail = log_path.read_text(errors="replace").strip().splitlines()[-5:]
                        raise BenchError(
                            f"daemon exited with {proc.returncode}: " + " | ".join(tail)
                        )
                    try:
                        client.status()
                        break
                    except ControlTimeoutError:
                        if time.monotonic() > deadline:
                            raise BenchError(
                                f"daemon did not answer status within {timeout_s:g} s"
                            ) from None
            yield ep
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5.0)


# --------------------------------------------------------------------------- the run


def run_bench(
    cfg: BenchConfig,
    templates: Sequence[FrameTemplate],
    *,
    context: zmq.Context[Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Publish, collect and summarise one run against a daemon that is already up.

    Frames before the measured run (connection and warm-up) carry the
    sequence numbers before ``seq0`` so that the daemon sees no gap.
    """
    if not templates:
        raise BenchError("no frames to send")
    ctx = context if context is not None else zmq.Context.instance()
    say = progress or (lambda _msg: None)
    pub = ctx.socket(zmq.PUB)
    sub = ctx.socket(zmq.SUB)
    # The receiver thread timestamps estimates; with the default 5 ms GIL
    # switch interval it could wait that long behind the publisher.
    switch_s = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    try:
        pub.setsockopt(zmq.LINGER, 0)
        pub.setsockopt(zmq.SNDHWM, 200_000)  # the benchmark itself must never drop
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVHWM, 200_000)
        sub.setsockopt(zmq.SUBSCRIBE, TOPIC_ESTIMATE)
        try:
            pub.bind(cfg.frames_endpoint)
        except zmq.ZMQError as exc:
            raise BenchError(
                f"--frames-endpoint {cfg.frames_endpoint}: cannot bind ({exc})"
            ) from None
        try:
            sub.connect(cfg.results_endpoint)
        except zmq.ZMQError as exc:
            raise BenchError(f"--results-endpoint {cfg.results_endpoint}: {exc}") from None
        permits = threading.Semaphore(cfg.inflight)
        collector = EstimateCollector(sub, on_estimate=permits.release)
        collector.start()
        try:
            # ZeroMQ PUB/SUB joins late: send slowly until the first estimate
            # proves both directions are connected.
            say("waiting for the daemon's first estimate")
            seq = 0
            deadline = time.monotonic() + cfg.connect_timeout_s
            while not collector.first.is_set():
                if time.monotonic() > deadline:
                    raise BenchError(
                        f"no focus.estimate from {cfg.results_endpoint} within "
                        f"{cfg.connect_timeout_s:g} s of frames on {cfg.frames_endpoint}"
                    )
                pub.send_multipart(frame_parts(templates[seq % len(templates)], seq, time.time()))
                seq += 1
                collector.first.wait(0.02)
            rate = cfg.rate_hz if cfg.rate_hz > 0 else 0.0
            n_warm = round(cfg.warmup_s * (rate or 1000.0))
            if n_warm:
                publish_paced(
                    pub, templates, seq0=seq, n_frames=n_warm, rate_hz=rate, permits=permits
                )
                seq += n_warm
            time.sleep(0.2)  # the warm-up's last estimates arrive before measuring
            n = max(2, round(cfg.duration_s * cfg.rate_hz)) if rate else 10**9
            say(f"measuring for {cfg.duration_s:g} s")
            if rate:
                send_s, late = publish_paced(
                    pub,
                    templates,
                    seq0=seq,
                    n_frames=n,
                    rate_hz=rate,
                    progress=lambda i: say(f"sent {i}/{n}") if i and i % (10 * 1000) == 0 else None,
                )
                _drain(collector, seq, send_s.size, cfg.drain_s)
            else:
                # one thread from here on: two threads handing permits to each
                # other would cost the machine the CPU the daemon is measured on
                collector.stop()
                send_s = _closed_loop(
                    pub, sub, collector, templates, seq, cfg.duration_s, cfg.inflight, say
                )
                late = 0
                _drain_here(collector, sub, seq + send_s.size - 1, cfg.drain_s)
        finally:
            collector.stop()
        result = summarise(seq0=seq, send_s=send_s, collector=collector, late=late)
        result["invalid_messages"] = collector.invalid
        return result
    finally:
        sys.setswitchinterval(switch_s)
        pub.close(linger=0)
        sub.close(linger=0)


def _closed_loop(
    pub: zmq.Socket[Any],
    sub: zmq.Socket[Any],
    collector: EstimateCollector,
    templates: Sequence[FrameTemplate],
    seq0: int,
    duration_s: float,
    inflight: int,
    say: Callable[[str], None],
) -> npt.NDArray[np.float64]:
    """Keep ``inflight`` frames outstanding for ``duration_s``; their send times.

    One thread sends and receives. If no estimate comes for 50 ms, one more
    frame is let through, so a lost frame cannot stall the run.
    """
    times: list[float] = []
    outstanding = 0
    next_note = 10_000
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        while outstanding < inflight:
            i = len(times)
            parts = frame_parts(templates[i % len(templates)], seq0 + i, time.time())
            times.append(time.monotonic())
            pub.send_multipart(parts)
            outstanding += 1
        if sub.poll(50):
            outstanding -= collector.receive_ready()
        else:
            outstanding -= 1
        outstanding = max(outstanding, 0)
        if len(times) >= next_note:
            say(f"sent {len(times)} frames, {max(end - time.monotonic(), 0):.0f} s left")
            next_note += 10_000
    return np.asarray(times, dtype=np.float64)


def _drain_here(
    collector: EstimateCollector, sub: zmq.Socket[Any], last_seq: int, drain_s: float
) -> None:
    """Receive in this thread until ``last_seq``'s estimate is in, or ``drain_s`` passes."""
    deadline = time.monotonic() + drain_s
    while time.monotonic() < deadline and last_seq not in collector.recv_s:
        if sub.poll(10):
            collector.receive_ready()
    if sub.poll(50):  # estimates come in frame order: what is not here now is lost
        collector.receive_ready()


def _drain(collector: EstimateCollector, seq0: int, n: int, drain_s: float) -> None:
    last = seq0 + n - 1
    deadline = time.monotonic() + drain_s
    while time.monotonic() < deadline:
        if last in collector.recv_s:
            # estimates come in frame order: whatever has not arrived now is lost
            time.sleep(0.05)
            return
        time.sleep(0.01)
