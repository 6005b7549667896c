"""Helpers for the daemon's integration tests: a real daemon process and a fake bench.

:class:`DaemonProcess` starts ``python -m service.cli serve --config FILE`` on
free loopback ports; :class:`Bench` plays the camera (PUB of frames), a client
(SUB of estimates and offsets) and an operator (REQ control), all with real
ZeroMQ sockets.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zmq

from service import control_protocol as CP
from service import protocol as P
from service.config import render_toml
from service.loopback import free_ports
from service.window import preprocess

REPO = Path(__file__).resolve().parents[1]


def star_frame(
    flux_adu: float,
    *,
    shape: tuple[int, int] = (32, 32),
    bias_adu: float = 200.0,
    sigma_px: float = 1.5,
    center: tuple[float, float] | None = None,
) -> npt.NDArray[np.float32]:
    """A frame with a Gaussian star of total ``flux_adu`` on a flat bias, float32 ADU."""
    ny, nx = shape
    cy, cx = center if center is not None else (ny / 2, nx / 2)
    yy, xx = np.mgrid[0:ny, 0:nx]
    g = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma_px**2))
    return (bias_adu + flux_adu * g / g.sum()).astype(np.float32)


def window_sum(frame: npt.NDArray[Any], window_px: int) -> float:
    """What the daemon's window will sum to (the shared preprocess, no background)."""
    return float(preprocess(frame, window_px=window_px).sum(dtype=np.float64))


def header(seq: int, **over: Any) -> dict[str, Any]:
    """A valid wire header for a 32x32 float32 K-band object frame, with overrides."""
    h: dict[str, Any] = {
        "v": 1,
        "seq": seq,
        "t": time.time(),
        "exptime": 0.01,
        "shape": [32, 32],
        "dtype": "<f4",
        "kind": "object",
        "band": "K",
        "pixscale": 0.05,
        "source": "test",
    }
    h.update(over)
    return h


def write_config(path: Path, sections: dict[str, dict[str, Any]]) -> Path:
    """Write a TOML file from nested dicts (str, bool, int, float, lists of str/num)."""

    path.write_text(render_toml(sections))
    return path


@dataclass
class Endpoints:
    """Free loopback endpoints for one daemon."""

    frames: str
    publish: str
    control: str
    metrics_port: int

    @classmethod
    def free(cls) -> Endpoints:
        """Four distinct ports that were free a moment ago."""
        *ports, metrics_port = free_ports(4)
        frames, publish, control = (f"tcp://127.0.0.1:{port}" for port in ports)
        return cls(frames, publish, control, metrics_port)

    def sections(self) -> dict[str, dict[str, Any]]:
        return {
            "endpoints": {
                "frames": self.frames,
                "publish": self.publish,
                "control": self.control,
            },
            "metrics": {"host": "127.0.0.1", "port": self.metrics_port},
        }


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: float = 30) -> Any:
    """Run ``python -m service.cli ARGS`` to completion."""
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


@dataclass
class DaemonProcess:
    """A running ``focusloop serve``; stdout (JSON log) goes to a file."""

    config: Path
    log_path: Path
    env: dict[str, str] = field(default_factory=dict)
    proc: subprocess.Popen[bytes] | None = None

    def start(self) -> DaemonProcess:
        self._log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--config", str(self.config)],
            cwd=REPO,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, **self.env},
        )
        return self

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def terminate(self, timeout: float = 5.0) -> tuple[int, float]:
        """SIGTERM; returns (exit code, seconds until it exited)."""
        assert self.proc is not None
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=timeout)
        self._log.close()
        return rc, time.monotonic() - t0

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)
        if hasattr(self, "_log"):
            self._log.close()


class Bench:
    """Camera, client and operator on real ZeroMQ sockets."""

    def __init__(self, ep: Endpoints) -> None:
        self.ep = ep
        self.ctx = zmq.Context()
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.SNDHWM, 100_000)
        self.pub.bind(ep.frames)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.setsockopt(zmq.RCVHWM, 100_000)
        self.sub.connect(ep.publish)
        self.req = self._new_req()
        self.seq = 0

    def _new_req(self) -> zmq.Socket[bytes]:
        s = self.ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVTIMEO, 3000)
        s.connect(self.ep.control)
        return s

    def close(self) -> None:
        self.ctx.destroy(linger=0)

    # ------------------------------------------------------------ frames

    def restart_publisher(self) -> None:
        """Close the frame PUB and bind a new one on the same endpoint (camera restart)."""
        self.pub.close(linger=0)
        time.sleep(0.1)
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.bind(self.ep.frames)

    def send_parts(self, parts: list[bytes]) -> None:
        self.pub.send_multipart(parts)

    def send(self, pixels: npt.NDArray[Any], *, seq: int | None = None, **over: Any) -> int:
        """Send one frame (header overrides allowed); returns its seq."""
        if seq is None:
            seq = self.seq
        self.seq = seq + 1
        arr = np.ascontiguousarray(pixels, dtype=np.dtype(over.get("dtype", "<f4")))
        h = header(seq, shape=list(arr.shape), **over)
        self.pub.send_multipart([P.TOPIC_FRAME, P.pack(h), arr.tobytes()])
        return seq

    # ------------------------------------------------------------ output

    def recv(self, timeout_s: float = 3.0) -> P.EstimateMsg | P.OffsetMsg:
        if not self.sub.poll(int(timeout_s * 1000)):
            raise TimeoutError("no message from the daemon")
        return P.decode_published(self.sub.recv_multipart())

    def drain(self) -> list[P.EstimateMsg | P.OffsetMsg]:
        out = []
        while self.sub.poll(0):
            out.append(P.decode_published(self.sub.recv_multipart()))
        return out

    def estimate_for(self, seq: int, timeout_s: float = 3.0) -> P.EstimateMsg:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(max(0.01, deadline - time.monotonic()))
            if isinstance(msg, P.EstimateMsg) and msg.frame_seq == seq:
                return msg
        raise TimeoutError(f"no estimate for frame {seq}")

    def next_offset(self, timeout_s: float = 3.0) -> P.OffsetMsg:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(max(0.01, deadline - time.monotonic()))
            if isinstance(msg, P.OffsetMsg):
                return msg
        raise TimeoutError("no focus.offset")

    # ------------------------------------------------------------ control

    def request_raw(self, body: bytes | list[bytes]) -> dict[str, Any]:
        try:
            if isinstance(body, list):
                self.req.send_multipart(body)
            else:
                self.req.send(body)
            return CP.decode_reply(self.req.recv())
        except zmq.Again:
            self.req.close(linger=0)
            self.req = self._new_req()
            raise TimeoutError("no control reply") from None

    def cmd(self, cmd: str, **keys: Any) -> dict[str, Any]:
        return self.request_raw(P.pack({"cmd": cmd, **keys}))

    def wait_ready(self, proc: DaemonProcess, timeout_s: float = 20.0) -> dict[str, Any]:
        """Poll ``status`` until the daemon answers; then make sure our SUB is joined."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert proc.proc is not None
            if proc.proc.poll() is not None:
                raise RuntimeError(f"daemon exited early:\n{proc.log_text()[-2000:]}")
            try:
                st = self.cmd("status")
                break
            except TimeoutError:
                continue
        else:
            raise TimeoutError("daemon did not answer status")
        # slow joiner: frames of the wrong band give rejected estimates until both
        # subscriptions are up (they count as rejected frames of the first window)
        while time.monotonic() < deadline:
            seq = self.send(star_frame(5000.0), band="H")
            try:
                self.estimate_for(seq, timeout_s=0.2)
                return st
            except TimeoutError:
                continue
        raise TimeoutError("no estimate from the daemon")

    def flush_window(self, good: npt.NDArray[Any]) -> P.OffsetMsg:
        """Send good frames one by one until an update closes the current window."""
        self.drain()
        for _ in range(1000):
            seq = self.send(good)
            self.estimate_for(seq)
            # the update of a window is published right after its last frame's estimate
            try:
                msg = self.recv(0.1)
            except TimeoutError:
                continue
            if isinstance(msg, P.OffsetMsg):
                return msg
        raise TimeoutError("window never closed")

    # ------------------------------------------------------------ metrics

    def metric(self, name: str, **labels: str) -> float:
        """One sample of the daemon's /metrics (0 if absent)."""
        url = f"http://127.0.0.1:{self.ep.metrics_port}/metrics"
        text = urllib.request.urlopen(url, timeout=3).read().decode()
        lab = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
        pat = re.escape(name) + (r"\{" + re.escape(lab) + r"\}" if lab else r"") + r" (\S+)"
        for line in text.splitlines():
            m = re.fullmatch(pat, line)
            if m:
                return float(m.group(1))
        return 0.0


def inproc_daemon(
    cfg: Any,
    session: Any,
    meta: Any,
    context: zmq.Context[Any],
    path: Path,
    *,
    restored: Any = None,
    mono: Callable[[], float] = time.monotonic,
) -> Any:
    """A :class:`service.daemon.Daemon` on ``cfg``'s endpoints with a fake ``session``.

    Fresh metrics, a log into a string buffer, no systemd, no background:
    for in-process tests that drive the daemon's methods or its ``run`` loop.
    """
    import io

    from prometheus_client import CollectorRegistry

    from service.background import BackgroundStore
    from service.config import LogLevel
    from service.daemon import Clocks, Daemon
    from service.estimator import LoadedModel
    from service.logs import make_logger
    from service.metrics import Metrics
    from service.notify import SystemdNotifier

    model = LoadedModel(session=session, meta=meta, sha256="ab" * 32, path=path)
    return Daemon(
        cfg,
        model,
        context=context,
        metrics=Metrics(CollectorRegistry()),
        log=make_logger(LogLevel.INFO, io.StringIO()),
        notifier=SystemdNotifier({}, time.monotonic),
        background=BackgroundStore(),
        restored=restored,
        clocks=Clocks(mono=mono),
    )
