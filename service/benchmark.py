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

The frames and their pacing, and the receipt of the estimates, are in
:mod:`service.bench_load`; the figures of a run in :mod:`service.bench_stats`.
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
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import zmq
from pydantic import BaseModel, ConfigDict, Field

from service.bench_load import (
    BenchError,
    Clock,
    EstimateCollector,
    frame_parts,
    publish_paced,
)
from service.bench_stats import summarise
from service.endpoints import bind
from service.loopback import free_endpoints
from service.outgoing import OutgoingFrame
from service.protocol import DEFAULT_FRAME_ENDPOINT, DEFAULT_PUB_ENDPOINT, TOPIC_ESTIMATE

if TYPE_CHECKING:
    from service.estimator import LoadedModel

__all__ = [
    "BenchConfig",
    "BenchError",
    "DaemonLifetime",
    "raw_onnxruntime",
    "run_bench",
    "started_daemon",
]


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

    # finite floats only: an infinite duration or timing would loop for ever (or
    # overflow round()), as config.py's sections refuse for the daemon
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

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


# --------------------------------------------------------------------------- raw onnxruntime


def raw_onnxruntime(
    model: LoadedModel,
    windows: npt.NDArray[np.float32],
    *,
    batch: int,
    threads: int,
    time_s: float,
    warmup_runs: int = 5,
    clock: Clock = time.perf_counter,
) -> dict[str, Any]:
    """Time the model directly: median per-window time at batch 1 and throughput at ``batch``.

    Parameters
    ----------
    model
        The model, loaded by :func:`service.estimator.load_model` (so with the
        daemon's session options) with ``threads`` intra-op threads and one
        inter-op thread.
    windows
        ``(n, 1, ny, nx)`` float32, preprocessed like the daemon's input.
    batch
        Batch size of the throughput timing.
    threads
        The intra-op threads ``model`` was loaded with (reported).
    time_s
        Time spent on each of the two timings, s.
    warmup_runs
        Untimed runs first (the first runs allocate), as the daemon's
        default ``model.warmup_runs``.
    clock
        Monotonic clock, s.
    """
    sess = model.session
    # the names the metadata declares, as the daemon's Estimator runs the model
    name, out = model.meta.input_name, [model.meta.output_name]
    for _ in range(warmup_runs):
        sess.run(out, {name: windows[:1]})
    one: list[float] = []
    t_end = clock() + time_s
    i = 0
    while clock() < t_end or len(one) < 20:
        x = windows[i % len(windows)][np.newaxis]
        t = clock()
        sess.run(out, {name: x})
        one.append(clock() - t)
        i += 1
    reps = -(-batch // len(windows))
    xb = np.ascontiguousarray(np.concatenate([windows] * reps)[:batch])
    sess.run(out, {name: xb})
    n_calls = 0
    t0 = clock()
    while clock() - t0 < time_s or n_calls < 3:
        sess.run(out, {name: xb})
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


# --------------------------------------------------------------------------- daemon subprocess


@dataclass(frozen=True)
class DaemonEndpoints:
    """Where a started daemon listens."""

    frames: str
    publish: str
    control: str


@dataclass
class DaemonLifetime:
    """How long a started daemon took to come up and to go down.

    Filled in by :func:`started_daemon`: ``start_s`` when the daemon first
    answers ``status``, the rest when the context exits.

    Attributes
    ----------
    start_s
        From launching the process to its first ``status`` reply, s (Python
        start-up, imports, model load and the first inference).
    sigterm_to_exit_s
        From SIGTERM to the process's exit, s: the final offset, the state
        save and the sockets' close. None when it was killed or had exited.
    exit_code
        The process's exit status (0 on a clean shutdown; -9 when killed
        after 10 s without exiting).
    """

    start_s: float | None = None
    sigterm_to_exit_s: float | None = None
    exit_code: int | None = None

    def as_json(self) -> dict[str, Any]:
        """The figures as JSON values, times rounded to 0.1 ms."""
        return {
            "start_s": None if self.start_s is None else round(self.start_s, 4),
            "sigterm_to_exit_s": (
                None if self.sigterm_to_exit_s is None else round(self.sigterm_to_exit_s, 4)
            ),
            "exit_code": self.exit_code,
        }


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
def started_daemon(
    model_path: Path, *, timeout_s: float = 60.0, lifetime: DaemonLifetime | None = None
) -> Iterator[DaemonEndpoints]:
    """Run ``python -m service.cli serve`` on free loopback ports; SIGTERM it on exit.

    Waits until the control socket answers ``status``. The daemon's output
    goes to a log file whose tail is shown if it fails to start. A given
    ``lifetime`` receives the start-up and shutdown times (the shutdown is
    the one a unit's ``systemctl stop`` waits for).
    """
    times = lifetime if lifetime is not None else DaemonLifetime()
    from service.client import ControlClient, ControlClientConfig, ControlTimeoutError
    from service.config import ENV_PREFIX

    with tempfile.TemporaryDirectory(prefix="focusloop-bench-") as tmp:
        frames, publish, control = free_endpoints(3)
        ep = DaemonEndpoints(frames=frames, publish=publish, control=control)
        cfg = Path(tmp) / "focusloop.toml"
        cfg.write_text(daemon_toml(model_path.resolve(), Path(tmp) / "state.json", ep))
        log_path = Path(tmp) / "daemon.log"
        launched = time.monotonic()
        with log_path.open("wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "service.cli", "serve", "--config", str(cfg)],
                stdout=log,
                stderr=subprocess.STDOUT,
                # the config file alone: no FOCUSLOOP_* override of the caller's applies
                env={k: v for k, v in os.environ.items() if not k.startswith(ENV_PREFIX)},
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
                        times.start_s = time.monotonic() - launched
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
                signalled = time.monotonic()
                try:
                    proc.wait(10.0)
                    times.sigterm_to_exit_s = time.monotonic() - signalled
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5.0)
            times.exit_code = proc.returncode


# --------------------------------------------------------------------------- the run


def run_bench(
    cfg: BenchConfig,
    templates: Sequence[OutgoingFrame],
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
    # switch interval it could wait that long behind the publisher. Set here,
    # not by the entry point, because the latencies measured depend on it for
    # any caller; it is process-wide, so it is restored when the run ends.
    switch_s = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    try:
        pub.setsockopt(zmq.LINGER, 0)
        pub.setsockopt(zmq.SNDHWM, 200_000)  # the benchmark itself must never drop
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVHWM, 200_000)
        sub.setsockopt(zmq.SUBSCRIBE, TOPIC_ESTIMATE)
        try:
            bind(pub, cfg.frames_endpoint)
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
    templates: Sequence[OutgoingFrame],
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
