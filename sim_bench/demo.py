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

import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Final

from pydantic import ValidationError

from service.clitools import OneLineParser, validation_message
from sim_bench.arguments import add_scenario_overrides, scenario_from_args
from sim_bench.children import Child, Children, wait_for
from sim_bench.demo_config import (
    DemoConfig,
    Endpoints,
    bench_argv,
    bench_overrides,
    daemon_argv,
    daemon_toml,
)
from sim_bench.demo_scores import LoopScores, closed_loop_figure, loop_scores
from sim_bench.planning import DatasetError
from sim_bench.truthlog import read_truth_log

# ----------------------------------------------------------------------------- the run


class _TerminatedError(Exception):
    """SIGTERM received: stop like Ctrl-C."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise _TerminatedError


def _say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


@dataclass
class _Progress:
    """What a run has reached; kept when it is interrupted (times: s since the epoch)."""

    t_close_s: float | None = None  # when the loop was closed (None: not yet)
    model_id: str = ""  # the daemon's model, from its first status


def _fresh_run_dir(cfg: DemoConfig, ep: Endpoints) -> tuple[Path, Path]:
    """Write the daemon's configuration and clear the last run's files; (config, truth log)."""
    out = cfg.out_dir
    # built (and checked) before anything is written
    text = daemon_toml(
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
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / "daemon.toml"
    config_path.write_text(text)
    (out / "daemon-state.json").unlink(missing_ok=True)  # start from a zero offset
    truth_path = out / "truth.csv"
    # a run's files are its own: a stale truth log would be scored and drawn as
    # this run's if it stopped before the bench started
    for stale in (truth_path, out / "daemon.log", out / "bench.log", out / "watch.png"):
        stale.unlink(missing_ok=True)
    return config_path, truth_path


class _Controls:
    """The daemon's and the bench's control clients (1 s timeouts)."""

    def __init__(self, ep: Endpoints) -> None:
        from service.client import ControlClient, ControlClientConfig

        self.daemon = ControlClient(ControlClientConfig(endpoint=ep.control, timeout_s=1.0))
        self.bench = ControlClient(ControlClientConfig(endpoint=ep.bench_control, timeout_s=1.0))

    def bench_status(self) -> dict[str, Any]:
        from service.control_protocol import Command, ControlRequest

        return self.bench.request(ControlRequest(cmd=Command.STATUS))

    def bench_background(self, frames: int) -> None:
        from service.control_protocol import Command, ControlRequest

        self.bench.request(ControlRequest(cmd=Command.BACKGROUND, frames=frames))

    def close(self) -> None:
        self.daemon.close()
        self.bench.close()


def _start_children(
    kids: Children,
    cfg: DemoConfig,
    ep: Endpoints,
    ctl: _Controls,
    paths: tuple[Path, Path],
    *,
    watch: bool,
    progress: _Progress,
) -> tuple[Child, Child]:
    """Start the daemon, then the bench, then the live view; (daemon, bench) once they answer."""
    config_path, truth_path = paths
    out = cfg.out_dir
    daemon = kids.start("daemon", daemon_argv(config_path), out / "daemon.log")
    status = wait_for("daemon status", ctl.daemon.status, timeout_s=60.0, alive=daemon.alive)
    model = status.get("model", {})
    progress.model_id = str(model.get("id", ""))
    _say(
        f"daemon ready: model {model.get('id')} ({model.get('band')} band); frames in "
        f"on {ep.frames}, estimates and offsets out on {ep.publish}, control on "
        f"{ep.control} (focusloop status --endpoint {ep.control})"
    )
    bench = kids.start("bench", bench_argv(cfg, ep, truth_path), out / "bench.log")
    wait_for("bench status", ctl.bench_status, timeout_s=120.0, alive=bench.alive)
    camera = " ".join([cfg.scenario, *bench_overrides(cfg)])
    _say(f"bench publishing {camera} frames at {cfg.rate_hz:g} Hz")
    if watch:
        kids.start(
            "watch",
            [sys.executable, "-m", "service.cli", "watch", "--endpoint", ep.publish,
             "--control-endpoint", ep.control, "--plot", str(out / "watch.png")],
            None,
        )  # fmt: skip
    else:
        why = "--no-watch" if cfg.watch is False else "output is not a terminal"
        _say(f"live view off ({why}); a status line every 10 s")
    return daemon, bench


def _take_background(cfg: DemoConfig, ctl: _Controls, bench: Child) -> None:
    """Have the daemon build its master background from the bench's background frames."""
    # slow joiner: the daemon's SUB may miss the first frames; ask for the
    # background only once frames reach it, or the master would never complete
    wait_for(
        "frames at the daemon",
        lambda: ctl.daemon.status()["frames_received"] > 0 or None,
        timeout_s=60.0,
        alive=bench.alive,
    )
    ctl.daemon.background(cfg.background_frames)
    ctl.bench_background(cfg.background_frames)
    _say(f"building the master background from {cfg.background_frames} frames")
    wait_for(
        "bench backgrounds",
        lambda: True if ctl.bench_status()["pending_backgrounds"] == 0 else None,
        timeout_s=60.0 + 2 * cfg.background_frames / cfg.rate_hz,
        alive=bench.alive,
    )


def _open_then_closed(
    cfg: DemoConfig,
    ctl: _Controls,
    children: tuple[Child, Child],
    *,
    t_end: float,
    watch: bool,
    progress: _Progress,
) -> None:
    """Leave the loop open for ``cfg.open_s``, close it, and run until ``t_end`` (epoch s)."""
    t_open_end = time.time() + cfg.open_s
    next_note = time.time()
    while time.time() < t_end:
        for child in children:
            if not child.alive():
                raise RuntimeError(f"{child.name} exited:\n{child.log_tail()}")
        now = time.time()
        if progress.t_close_s is None and now >= t_open_end:
            ctl.daemon.close_loop()
            progress.t_close_s = now
            if not watch:  # the live view shows CLOSED; a line would tear its screen
                _say("loop closed")
        if now >= next_note and not watch:  # the live view shows the same
            st = ctl.daemon.status()
            _say(
                f"state {st['state']}, offset {st['offset_nm']:+.1f} nm, "
                f"{st['frames_received']} frames received, {st['frames_rejected']} rejected"
            )
            next_note = now + 10.0
        time.sleep(0.2)


def _report(cfg: DemoConfig, truth_path: Path, progress: _Progress) -> LoopScores | None:
    """Score the run from its truth log, print the scores, draw the figure."""
    if not truth_path.exists():
        return None
    rows = read_truth_log(truth_path)
    if rows.t.size < 2:
        return None
    t_close_s = progress.t_close_s
    scores = None
    if t_close_s is not None:
        scores = loop_scores(rows, t_close=t_close_s, settle_s=cfg.settle_s)
    if scores is not None and scores.n_closed == 0:
        _say(f"stopped within {cfg.settle_s:g} s of closing the loop: nothing to score")
        scores = None
    if scores is not None:
        _say(
            f"true residual focus after settling: {scores.closed_loop_rms_nm:.1f} nm RMS "
            f"closed loop vs {scores.open_loop_rms_nm:.1f} nm RMS open loop "
            f"(ratio {scores.ratio:.3f}; {scores.n_closed} frames; largest offset "
            f"{scores.largest_offset_nm:+.1f} nm); over the last {scores.final_window_s:.0f} s: "
            f"{scores.final_rms_nm:.1f} nm RMS"
        )
    fig = cfg.figure_path
    fig.parent.mkdir(parents=True, exist_ok=True)
    model_name = (cfg.model or Path("focus_default.onnx")).name
    if progress.model_id:
        model_name += f" ({progress.model_id})"
    # a constant drift has no time scale to compress
    drift = (
        f"{cfg.drift} drift"
        if cfg.drift == "constant"
        else f"{cfg.drift} drift x{cfg.time_compression:g}"
    )
    camera = " ".join([cfg.scenario, *bench_overrides(cfg)])
    closed_loop_figure(
        rows,
        t_close=t_close_s,
        path=fig,
        title=f"focusloop demo: {camera} bench, {model_name}, {drift}",
        scores=scores,
    )
    _say(f"wrote {fig}")
    return scores


def run_demo(cfg: DemoConfig) -> LoopScores | None:
    """Run the demo; returns the scores (None if it was stopped before the loop closed)."""
    from service.client import ControlRefusedError

    ep = Endpoints.free()
    try:
        paths = _fresh_run_dir(cfg, ep)
    except ValueError as exc:  # a setting the daemon would refuse, before any child starts
        raise RuntimeError(str(exc)) from None
    watch = sys.stdout.isatty() if cfg.watch is None else cfg.watch
    progress = _Progress()
    old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    # Ctrl-C raises KeyboardInterrupt even where SIGINT came in ignored (a background job)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    ctl = _Controls(ep)
    try:
        with Children() as kids:
            _say(f"run directory {cfg.out_dir}; daemon log daemon.log, bench log bench.log")
            _say(
                f"running {cfg.duration_s:g} s: the loop open for {cfg.open_s:g} s after the "
                "background, then closed; Ctrl-C stops everything"
            )
            children = _start_children(kids, cfg, ep, ctl, paths, watch=watch, progress=progress)
            t_end = time.time() + cfg.duration_s  # the run's time counts from the bench's start
            _take_background(cfg, ctl, children[1])
            _open_then_closed(cfg, ctl, children, t_end=t_end, watch=watch, progress=progress)
            _say("stopping")
    except (KeyboardInterrupt, _TerminatedError):
        _say("interrupted: children stopped")
    except ControlRefusedError as exc:
        raise RuntimeError(f"the daemon refused a command: {exc}") from None
    finally:
        ctl.close()
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
    return _report(cfg, paths[1], progress)


def _default(name: str) -> Any:
    """``DemoConfig``'s default of field ``name`` (the flags' defaults are the model's)."""
    return DemoConfig.model_fields[name].default


def _bounds(name: str) -> str:
    """``lo-hi`` of field ``name``'s ``ge``/``le`` constraints, for its flag's help."""
    meta = DemoConfig.model_fields[name].metadata
    lo = next(m.ge for m in meta if hasattr(m, "ge"))
    hi = next(m.le for m in meta if hasattr(m, "le"))
    return f"{lo:g}-{hi:g}"


# DemoConfig field -> (flag, argparse dest) of the flags that set it as given
_FLAGS: Final = {
    "duration_s": ("--duration-s", "duration_s"),
    "open_s": ("--open-s", "open_s"),
    "scenario": ("--scenario", "scenario"),
    "magnitude": ("--magnitude", "magnitude"),
    "sampling": ("--sampling", "sampling"),
    "rate_hz": ("--rate", "rate"),
    "frames_per_update": ("--frames-per-update", "frames_per_update"),
    "gain": ("--gain", "gain"),
    "drift": ("--drift", "drift"),
    "time_compression": ("--time-compression", "time_compression"),
    "drift_start_km": ("--drift-start-km", "drift_start_km"),
    "seed": ("--seed", "seed"),
    "watch": ("--watch", "watch"),
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sim_bench.demo``."""
    d = _default
    p = OneLineParser(prog="python -m sim_bench.demo", description=__doc__.split("\n")[0])
    p.add_argument("--duration-s", type=float, help=f"run time, s (default {d('duration_s'):g})")
    p.add_argument(
        "--open-s", type=float,
        help=f"open-loop period after the background, s (default {d('open_s'):g})",
    )  # fmt: skip
    p.add_argument("--out", default=None, help=f"run directory (default {d('out_dir')})")
    p.add_argument("--figure", default=None, help="figure path (default OUT/closed_loop.png)")
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped model)")
    p.add_argument("--scenario", help=f"bench scenario (default {d('scenario')})")
    # the live bench's camera overrides, as sim-bench serve (and generate) take them
    add_scenario_overrides(p, sodium=False)
    p.add_argument("--rate", type=float, help=f"bench frame rate, Hz (default {d('rate_hz'):g})")
    p.add_argument(
        "--frames-per-update", type=int,
        help=f"daemon frames per update (default {d('frames_per_update')})",
    )  # fmt: skip
    p.add_argument("--gain", type=float, help=f"integrator gain (default {d('gain'):g})")
    p.add_argument(
        "--drift", choices=("constant", "ramp", "random-walk"),
        help=f"sodium drift: constant, ramp ({d('drift_rate_km_per_hour'):g} km/h) or random walk "
        f"(default {d('drift')})",
    )  # fmt: skip
    p.add_argument(
        "--time-compression", type=float,
        help=f"drift clock / wall clock (default {d('time_compression'):g}: an hour's drift in a "
        "minute)",
    )  # fmt: skip
    p.add_argument(
        "--drift-start-km",
        type=float,
        help=f"sodium altitude at start, km ({_bounds('drift_start_km')}, "
        f"default {d('drift_start_km'):g})",
    )
    p.add_argument("--seed", type=int, help=f"bench seed (default {d('seed')})")
    view = p.add_mutually_exclusive_group()
    view.add_argument(
        "--watch", dest="watch", action="store_true", default=None,
        help="run the live view (default: when the output is a terminal)",
    )  # fmt: skip
    view.add_argument("--no-watch", dest="watch", action="store_false", help="no live view")
    args = p.parse_args(argv)
    given: dict[str, Any] = {
        field: getattr(args, dest)
        for field, (_, dest) in _FLAGS.items()
        if getattr(args, dest) is not None
    }
    if args.out is not None:
        given["out_dir"] = Path(args.out)
    if args.figure is not None:
        given["figure"] = Path(args.figure)
    if args.model is not None:
        given["model"] = Path(args.model)
    if args.diversity_range_nm is not None:
        given["diversity_range_nm"] = tuple(args.diversity_range_nm)
    flags = {field: flag for field, (flag, _) in _FLAGS.items()}
    try:
        cfg = DemoConfig(**given)
    except ValidationError as exc:
        print(f"demo: error: {validation_message(exc, flags)}", file=sys.stderr)
        return 2
    if args.scenario is None:
        args.scenario = cfg.scenario  # scenario_from_args reads the flag's value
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
