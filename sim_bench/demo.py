"""``make demo``: the simulated bench, the daemon and the live view, with the loop closed.

``python -m sim_bench.demo [--duration-s S] [--out DIR] ...`` starts

1. the daemon (``focusloop serve``) with a generated configuration on free
   loopback ports, its state file in the run directory, the default model;
2. the live bench (``sim-bench serve``) whose sodium layer drifts, with time
   compression so that the drift is visible within a minute, logging the true
   residual focus;
3. the live view (``focusloop watch``) when the terminal is interactive;

then asks the daemon and the bench for a master background, leaves the loop
open for ``--open-s`` seconds (the reference: the residual follows the
sodium drift) and closes it. At the end (``--duration-s``, or Ctrl-C) it stops
every child (SIGTERM to each child's process group, wait, SIGKILL if needed:
no orphans), prints the open- and closed-loop residual RMS from the truth log
and writes the figure ``closed_loop.png`` (true residual focus versus time).

Each child runs in its own session, so a Ctrl-C in the terminal reaches only
this orchestrator, which then stops the children in order.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import IO, Any, Final, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from service.clitools import validation_message
from service.config import render_toml
from service.figures import save_figure_atomic
from service.loopback import free_endpoints
from sim_bench.arguments import add_scenario_overrides, scenario_from_args
from sim_bench.live import TruthRows, read_truth_log
from sim_bench.planning import DatasetError

T = TypeVar("T")


class DemoConfig(BaseModel):
    """Settings of one demo run (times in s, altitudes in km, focus in nm RMS)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    duration_s: float = Field(default=90.0, gt=0.0, description="Total run time, s")
    open_s: float = Field(default=20.0, ge=0.0, description="Open-loop period before closing")
    settle_s: float = Field(default=15.0, ge=0.0, description="Ignored after closing when scoring")
    out_dir: Path = Field(default=Path("runs/demo"), description="Run directory")
    figure: Path | None = Field(default=None, description="Figure path (default out_dir/...)")
    scenario: str = Field(default="S4", description="Bench scenario")
    magnitude: float | None = Field(default=None, description="Star magnitude override")
    sampling: str | None = Field(default=None, description="Sampling override, e.g. '1/2'")
    diversity_range_nm: tuple[float, float] | None = Field(
        default=None, description="Diversity drawn once from LO..HI, nm RMS (override)"
    )
    model: Path | None = Field(default=None, description="ONNX model (default: the shipped one)")
    rate_hz: float = Field(default=5.0, gt=0.0, le=1000.0, description="Bench frame rate")
    frames_per_update: int = Field(default=10, ge=1, description="Daemon frames per update")
    gain: float = Field(default=0.5, gt=0.0, le=1.0, description="Integrator gain")
    step_limit_nm: float = Field(default=100.0, gt=0.0, description="Largest step per update")
    offset_limit_nm: float = Field(default=1100.0, gt=0.0, description="Largest offset")
    drift: str = Field(default="ramp", pattern="^(constant|ramp|random-walk)$")
    drift_start_km: float = Field(default=89.4, ge=85.0, le=95.0, description="Sodium at start")
    drift_rate_km_per_hour: float = Field(default=-0.4, description="Ramp rate, km/h")
    drift_sigma_km_per_sqrt_hour: float = Field(default=0.5, ge=0.0, description="Walk, km/sqrt h")
    time_compression: float = Field(default=60.0, gt=0.0, description="Drift clock / wall clock")
    background_frames: int = Field(default=20, ge=1, le=10_000, description="Master from N frames")
    accept_bands: tuple[str, ...] = Field(default=("H", "K", "Ks"), description="Bands accepted")
    pixscale_rtol: float = Field(default=0.10, ge=0.0, lt=1.0, description="Pixel-scale tolerance")
    seed: int = Field(default=1, ge=0, description="Bench random seed")
    watch: bool | None = Field(default=None, description="Run the live view (None: if a tty)")

    @model_validator(mode="after")
    def _closes(self) -> DemoConfig:
        # a run that ends before the loop closes shows nothing of what the demo is for
        if self.open_s >= self.duration_s:
            raise ValueError(
                f"open_s ({self.open_s:g} s) must be shorter than duration_s "
                f"({self.duration_s:g} s), or the loop never closes"
            )
        return self

    @property
    def figure_path(self) -> Path:
        return self.figure if self.figure is not None else self.out_dir / "closed_loop.png"


# ----------------------------------------------------------------------------- processes


class Child:
    """A child process in its own session (process group), with its output in a log file."""

    def __init__(
        self, name: str, argv: Sequence[str], *, log_path: Path | None, env: dict[str, str]
    ) -> None:
        self.name = name
        self.log_path = log_path
        self._log: IO[bytes] | None = None if log_path is None else log_path.open("ab")
        out = self._log if self._log is not None else None
        self.proc = subprocess.Popen(
            list(argv),
            stdout=out,
            stderr=subprocess.STDOUT if out is not None else None,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches the orchestrator only; it stops us in order
            env=env,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, n_chars: int = 2000) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")[-n_chars:]

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM the child's process group, wait, SIGKILL if it does not stop."""
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5.0)
        if self._log is not None:
            self._log.close()
            self._log = None
        return int(self.proc.returncode)


class Children:
    """Started children, stopped in reverse order on exit (also on errors and Ctrl-C)."""

    def __init__(self) -> None:
        self.children: list[Child] = []
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def start(self, name: str, argv: Sequence[str], log_path: Path | None) -> Child:
        child = Child(name, argv, log_path=log_path, env=self.env)
        self.children.append(child)
        return child

    def stop_all(self) -> dict[str, int]:
        codes: dict[str, int] = {}
        for child in reversed(self.children):
            codes[child.name] = child.stop()
        self.children.clear()
        return codes

    def __enter__(self) -> Children:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Ctrl-C while stopping must not leave children behind
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            self.stop_all()
        finally:
            signal.signal(signal.SIGINT, old)


def wait_for(
    what: str,
    probe: Callable[[], T | None],
    *,
    timeout_s: float,
    alive: Callable[[], bool] = lambda: True,
    interval_s: float = 0.2,
) -> T:
    """Call ``probe`` until it returns a value; raise ``RuntimeError`` on timeout or death."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not alive():
            raise RuntimeError(f"{what}: the process exited")
        try:
            value = probe()
        except (TimeoutError, OSError):
            value = None
        if value is not None:
            return value
        time.sleep(interval_s)
    raise RuntimeError(f"{what}: no answer within {timeout_s:.0f} s")


# ----------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class Endpoints:
    """The four loopback endpoints of a demo."""

    frames: str
    publish: str
    control: str
    bench_control: str

    @classmethod
    def free(cls) -> Endpoints:
        return cls(*free_endpoints(4))


def daemon_toml(
    *,
    endpoints: Endpoints,
    state_path: Path,
    model: Path | None,
    gain: float,
    frames_per_update: int,
    step_limit_nm: float,
    offset_limit_nm: float,
    accept_bands: Sequence[str],
    pixscale_rtol: float,
) -> str:
    """The daemon's TOML configuration for a bench on loopback (keys of ``service.config``)."""
    model_sec: dict[str, Any] = {"accept_bands": list(accept_bands), "pixscale_rtol": pixscale_rtol}
    if model is not None:
        model_sec["path"] = model.resolve()
    sections: dict[str, dict[str, Any]] = {
        "endpoints": {
            "frames": endpoints.frames,
            "publish": endpoints.publish,
            "control": endpoints.control,
        },
        # port 0: any free port, so that demos and tests never collide on 9108
        "metrics": {"enabled": True, "host": "127.0.0.1", "port": 0},
        "model": model_sec,
        "loop": {
            "gain": gain,
            "frames_per_update": frames_per_update,
            "step_limit_nm": step_limit_nm,
            "offset_limit_nm": offset_limit_nm,
            "initial_state": "open",
        },
        "state": {"path": state_path.resolve()},
    }
    return render_toml(sections)


def daemon_argv(config_path: Path) -> list[str]:
    return [sys.executable, "-m", "service.cli", "serve", "--config", str(config_path)]


def bench_argv(cfg: DemoConfig, endpoints: Endpoints, truth_log: Path) -> list[str]:
    return [
        sys.executable, "-m", "sim_bench.cli", "serve",
        "--scenario", cfg.scenario,
        "--rate", str(cfg.rate_hz),
        "--frames-endpoint", endpoints.frames,
        "--offsets-endpoint", endpoints.publish,
        "--control-endpoint", endpoints.bench_control,
        "--drift", cfg.drift,
        "--drift-start-km", str(cfg.drift_start_km),
        "--drift-rate-km-per-hour", str(cfg.drift_rate_km_per_hour),
        "--drift-sigma-km-per-sqrt-hour", str(cfg.drift_sigma_km_per_sqrt_hour),
        "--time-compression", str(cfg.time_compression),
        "--truth-log", str(truth_log),
        "--seed", str(cfg.seed),
        *bench_overrides(cfg),
    ]  # fmt: skip


def bench_overrides(cfg: DemoConfig) -> list[str]:
    """The camera overrides of ``cfg`` as ``sim-bench serve`` flags (none: the scenario's)."""
    out: list[str] = []
    if cfg.magnitude is not None:
        out += ["--magnitude", repr(cfg.magnitude)]
    if cfg.sampling is not None:
        out += ["--sampling", cfg.sampling]
    if cfg.diversity_range_nm is not None:
        out += ["--diversity-range-nm", *(repr(v) for v in cfg.diversity_range_nm)]
    return out


# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class LoopScores:
    """True residual focus statistics from a truth log (nm RMS)."""

    open_loop_rms_nm: float
    closed_loop_rms_nm: float
    open_phase_rms_nm: float
    n_closed: int
    max_abs_offset_nm: float
    # the residual over the run's last FINAL_WINDOW_S: after a large acquisition
    # (the S8 bench starts ~1000 nm out) the settled loop, which the slew hides
    final_rms_nm: float = math.nan
    largest_offset_nm: float = 0.0  # the offset of largest magnitude, signed

    @property
    def ratio(self) -> float:
        """Closed-loop residual RMS over the open-loop (uncorrected) focus RMS."""
        return (
            self.closed_loop_rms_nm / self.open_loop_rms_nm if self.open_loop_rms_nm else math.nan
        )


# The last part of a run scored on its own, s (wall clock of the truth log).
FINAL_WINDOW_S: Final = 30.0


def _rms(x: np.ndarray[Any, Any]) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def loop_scores(rows: TruthRows, *, t_close: float, settle_s: float) -> LoopScores:
    """Score a run: after ``t_close + settle_s``, the residual against the sodium focus.

    The open-loop RMS is that of the sodium focus over the scored interval,
    i.e. the residual the bench would have shown with no correction.
    """
    scored = rows.t >= t_close + settle_s
    final = scored & (rows.t >= (rows.t[-1] if rows.t.size else 0.0) - FINAL_WINDOW_S)
    k = int(np.argmax(np.abs(rows.offset_nm))) if rows.t.size else -1
    return LoopScores(
        open_loop_rms_nm=_rms(rows.sodium_focus_nm[scored]),
        closed_loop_rms_nm=_rms(rows.residual_focus_nm[scored]),
        open_phase_rms_nm=_rms(rows.residual_focus_nm[rows.t < t_close]),
        n_closed=int(scored.sum()),
        max_abs_offset_nm=float(abs(rows.offset_nm[k])) if k >= 0 else 0.0,
        final_rms_nm=_rms(rows.residual_focus_nm[final]),
        largest_offset_nm=float(rows.offset_nm[k]) if k >= 0 else 0.0,
    )


def closed_loop_figure(
    rows: TruthRows,
    *,
    t_close: float | None,
    path: Path,
    title: str,
    scores: LoopScores | None = None,
) -> Path:
    """True residual focus versus time, open and closed loop, as a PNG (atomic write)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = float(rows.t[0]) if rows.t.size else 0.0
    t = rows.t - t0
    fig, (ax1, ax2) = plt.subplots(
        2, 1, figsize=(8, 6), sharex=True, constrained_layout=True, height_ratios=(1, 1)
    )
    ax1.plot(t, rows.sodium_focus_nm, color="tab:gray", label="sodium focus (open-loop residual)")
    ax1.plot(t, rows.offset_nm, color="tab:red", label="applied offset")
    ax1.set_ylabel("focus (nm RMS)")
    ax1.legend(loc="best", fontsize="small")
    ax2.plot(t, rows.residual_focus_nm, color="tab:blue", lw=0.8, label="true residual focus")
    ax2.axhline(0.0, color="k", lw=0.5)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("residual focus (nm RMS)")
    for ax in (ax1, ax2):
        if t_close is not None:
            ax.axvspan(float(t[0]) if t.size else 0.0, t_close - t0, color="0.92", zorder=0)
            ax.axvline(t_close - t0, color="k", ls="--", lw=0.8)
    if t_close is not None:
        top = ax1.get_ylim()[1]
        ax1.text(t_close - t0, top, " loop closed", va="top", fontsize="small")
        ax1.text(0.0, top, " open loop", va="top", fontsize="small")
    if scores is not None:
        ax2.set_title(
            f"after settling: residual {scores.closed_loop_rms_nm:.1f} nm RMS vs "
            f"{scores.open_loop_rms_nm:.1f} nm RMS open loop",
            fontsize="small",
        )
    ax2.legend(loc="best", fontsize="small")
    fig.suptitle(title)
    return save_figure_atomic(fig, path, dpi=120)


# ----------------------------------------------------------------------------- the run


class _TerminatedError(Exception):
    """SIGTERM received: stop like Ctrl-C."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise _TerminatedError


def _say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_demo(cfg: DemoConfig) -> LoopScores | None:
    """Run the demo; returns the scores (None if it was stopped before the loop closed)."""
    from service.client import ControlClient, ControlClientConfig, ControlRefusedError
    from service.protocol import Command, ControlRequest

    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    ep = Endpoints.free()
    config_path = out / "daemon.toml"
    config_path.write_text(
        daemon_toml(
            endpoints=ep,
            state_path=out / "daemon-state.json",
            model=cfg.model,
            gain=cfg.gain,
            frames_per_update=cfg.frames_per_update,
            step_limit_nm=cfg.step_limit_nm,
            offset_limit_nm=cfg.offset_limit_nm,
            accept_bands=cfg.accept_bands,
            pixscale_rtol=cfg.pixscale_rtol,
        )
    )
    (out / "daemon-state.json").unlink(missing_ok=True)  # start from a zero offset
    truth_path = out / "truth.csv"
    # a run's files are its own: a stale truth log would be scored and drawn as
    # this run's if it stopped before the bench started
    for stale in (truth_path, out / "daemon.log", out / "bench.log", out / "watch.png"):
        stale.unlink(missing_ok=True)
    watch = sys.stdout.isatty() if cfg.watch is None else cfg.watch
    t_close: float | None = None
    model_id = ""
    t_start = time.time()
    old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    # Ctrl-C raises KeyboardInterrupt even where SIGINT came in ignored (a background job)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    daemon_ctl = ControlClient(ControlClientConfig(endpoint=ep.control, timeout_s=1.0))
    bench_ctl = ControlClient(ControlClientConfig(endpoint=ep.bench_control, timeout_s=1.0))
    try:
        with Children() as kids:
            _say(f"run directory {out}; daemon log daemon.log, bench log bench.log")
            _say(
                f"running {cfg.duration_s:g} s: the loop open for {cfg.open_s:g} s after the "
                "background, then closed; Ctrl-C stops everything"
            )
            daemon = kids.start("daemon", daemon_argv(config_path), out / "daemon.log")
            status = wait_for(
                "daemon status", daemon_ctl.status, timeout_s=60.0, alive=daemon.alive
            )
            model = status.get("model", {})
            model_id = str(model.get("id", ""))
            _say(
                f"daemon ready: model {model.get('id')} ({model.get('band')} band); frames in "
                f"on {ep.frames}, estimates and offsets out on {ep.publish}, control on "
                f"{ep.control} (focusloop status --endpoint {ep.control})"
            )
            bench = kids.start("bench", bench_argv(cfg, ep, truth_path), out / "bench.log")
            wait_for(
                "bench status",
                lambda: bench_ctl.request(ControlRequest(cmd=Command.STATUS)),
                timeout_s=120.0,
                alive=bench.alive,
            )
            t_start = time.time()
            camera = " ".join([cfg.scenario, *bench_overrides(cfg)])
            _say(f"bench publishing {camera} frames at {cfg.rate_hz:g} Hz")
            if not watch:
                why = "--no-watch" if cfg.watch is False else "output is not a terminal"
                _say(f"live view off ({why}); a status line every 10 s")
            if watch:
                kids.start(
                    "watch",
                    [sys.executable, "-m", "service.cli", "watch", "--endpoint", ep.publish,
                     "--control-endpoint", ep.control, "--plot", str(out / "watch.png")],
                    None,
                )  # fmt: skip
            # slow joiner: the daemon's SUB may miss the first frames; ask for the
            # background only once frames reach it, or the master would never complete
            wait_for(
                "frames at the daemon",
                lambda: daemon_ctl.status()["frames_received"] > 0 or None,
                timeout_s=60.0,
                alive=bench.alive,
            )
            daemon_ctl.background(cfg.background_frames)
            bench_ctl.request(ControlRequest(cmd=Command.BACKGROUND, frames=cfg.background_frames))
            _say(f"building the master background from {cfg.background_frames} frames")
            wait_for(
                "bench backgrounds",
                lambda: (
                    True
                    if bench_ctl.request(ControlRequest(cmd=Command.STATUS))["pending_backgrounds"]
                    == 0
                    else None
                ),
                timeout_s=60.0 + 2 * cfg.background_frames / cfg.rate_hz,
                alive=bench.alive,
            )
            t_end = t_start + cfg.duration_s
            t_open_end = time.time() + cfg.open_s
            next_note = time.time()
            while time.time() < t_end:
                for child in (daemon, bench):
                    if not child.alive():
                        raise RuntimeError(f"{child.name} exited:\n{child.log_tail()}")
                now = time.time()
                if t_close is None and now >= t_open_end:
                    daemon_ctl.close_loop()
                    t_close = now
                    if not watch:  # the live view shows CLOSED; a line would tear its screen
                        _say("loop closed")
                if now >= next_note and not watch:  # the live view shows the same
                    st = daemon_ctl.status()
                    _say(
                        f"state {st['state']}, offset {st['offset_nm']:+.1f} nm, "
                        f"{st['frames_received']} frames received, {st['frames_rejected']} rejected"
                    )
                    next_note = now + 10.0
                time.sleep(0.2)
            _say("stopping")
    except (KeyboardInterrupt, _TerminatedError):
        _say("interrupted: children stopped")
    except ControlRefusedError as exc:
        raise RuntimeError(f"the daemon refused a command: {exc}") from None
    finally:
        daemon_ctl.close()
        bench_ctl.close()
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
    if not truth_path.exists():
        return None
    rows = read_truth_log(truth_path)
    if rows.t.size < 2:
        return None
    scores = None
    if t_close is not None:
        scores = loop_scores(rows, t_close=t_close, settle_s=cfg.settle_s)
    if scores is not None and scores.n_closed == 0:
        _say(f"stopped within {cfg.settle_s:g} s of closing the loop: nothing to score")
        scores = None
    if scores is not None:
        _say(
            f"true residual focus after settling: {scores.closed_loop_rms_nm:.1f} nm RMS "
            f"closed loop vs {scores.open_loop_rms_nm:.1f} nm RMS open loop "
            f"(ratio {scores.ratio:.3f}; {scores.n_closed} frames; largest offset "
            f"{scores.largest_offset_nm:+.1f} nm); over the last {FINAL_WINDOW_S:g} s: "
            f"{scores.final_rms_nm:.1f} nm RMS"
        )
    fig = cfg.figure_path
    fig.parent.mkdir(parents=True, exist_ok=True)
    model_name = (cfg.model or Path("focus_default.onnx")).name
    if model_id:
        model_name += f" ({model_id})"
    closed_loop_figure(
        rows,
        t_close=t_close,
        path=fig,
        title=f"focusloop demo: {' '.join([cfg.scenario, *bench_overrides(cfg)])} bench, "
        f"{model_name}, "
        # a constant drift has no time scale to compress
        + (
            f"{cfg.drift} drift"
            if cfg.drift == "constant"
            else f"{cfg.drift} drift x{cfg.time_compression:g}"
        ),
        scores=scores,
    )
    _say(f"wrote {fig}")
    return scores


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sim_bench.demo``."""
    p = argparse.ArgumentParser(prog="python -m sim_bench.demo", description=__doc__.split("\n")[0])
    p.add_argument("--duration-s", type=float, default=90.0, help="run time, s (default 90)")
    p.add_argument(
        "--open-s", type=float, default=20.0,
        help="open-loop period after the background, s (default 20)",
    )  # fmt: skip
    p.add_argument("--out", default="runs/demo", help="run directory (default runs/demo)")
    p.add_argument("--figure", default=None, help="figure path (default OUT/closed_loop.png)")
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped model)")
    p.add_argument("--scenario", default="S4", help="bench scenario (default S4)")
    # the live bench's camera overrides, as sim-bench serve (and generate) take them
    add_scenario_overrides(p, sodium=False)
    p.add_argument("--rate", type=float, default=5.0, help="bench frame rate, Hz (default 5)")
    p.add_argument(
        "--frames-per-update", type=int, default=10, help="daemon frames per update (default 10)"
    )
    p.add_argument("--gain", type=float, default=0.5, help="integrator gain (default 0.5)")
    p.add_argument(
        "--drift", choices=("constant", "ramp", "random-walk"), default="ramp",
        help="sodium drift: constant, ramp (-0.4 km/h) or random walk (default ramp)",
    )  # fmt: skip
    p.add_argument(
        "--time-compression", type=float, default=60.0,
        help="drift clock / wall clock (default 60: an hour's drift in a minute)",
    )  # fmt: skip
    p.add_argument(
        "--drift-start-km",
        type=float,
        default=89.4,
        help="sodium altitude at start, km (85-95, default 89.4)",
    )
    p.add_argument("--seed", type=int, default=1, help="bench seed (default 1)")
    view = p.add_mutually_exclusive_group()
    view.add_argument(
        "--watch", dest="watch", action="store_true", default=None,
        help="run the live view (default: when the output is a terminal)",
    )  # fmt: skip
    view.add_argument("--no-watch", dest="watch", action="store_false", help="no live view")
    args = p.parse_args(argv)
    flags = {"duration_s": "--duration-s", "open_s": "--open-s", "rate_hz": "--rate",
             "frames_per_update": "--frames-per-update", "gain": "--gain",
             "time_compression": "--time-compression", "seed": "--seed",
             "drift_start_km": "--drift-start-km"}  # fmt: skip
    diversity = None if args.diversity_range_nm is None else tuple(args.diversity_range_nm)
    try:
        cfg = DemoConfig(
            duration_s=args.duration_s,
            open_s=args.open_s,
            out_dir=Path(args.out),
            figure=None if args.figure is None else Path(args.figure),
            model=None if args.model is None else Path(args.model),
            scenario=args.scenario,
            magnitude=args.magnitude,
            sampling=args.sampling,
            diversity_range_nm=diversity,
            rate_hz=args.rate,
            frames_per_update=args.frames_per_update,
            gain=args.gain,
            drift=args.drift,
            time_compression=args.time_compression,
            drift_start_km=args.drift_start_km,
            seed=args.seed,
            watch=args.watch,
        )
    except ValidationError as exc:
        print(f"demo: error: {validation_message(exc, flags)}", file=sys.stderr)
        return 2
    try:
        # the bench would refuse them only once started: its one line here instead
        scenario_from_args(args)
    except DatasetError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    if cfg.model is not None and not cfg.model.is_file():
        print(f"demo: error: --model: {cfg.model} does not exist", file=sys.stderr)
        return 2
    try:
        run_demo(cfg)
    except RuntimeError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
