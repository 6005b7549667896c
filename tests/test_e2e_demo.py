"""The demo orchestrator's parts: daemon config, process groups, scoring, the figure, the CLI."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from service.config import load_config
from sim_bench.children import Children
from sim_bench.demo import main
from sim_bench.demo_config import DemoConfig, Endpoints, bench_argv, daemon_toml
from sim_bench.demo_scores import closed_loop_figure, loop_scores
from sim_bench.truthlog import TruthRows


def test_daemon_toml_is_a_valid_daemon_config(tmp_path: Path) -> None:
    ep = Endpoints.free()
    assert len({ep.frames, ep.publish, ep.control, ep.bench_control}) == 4
    model = tmp_path / "m.onnx"
    path = tmp_path / "d.toml"
    path.write_text(
        daemon_toml(
            endpoints=ep,
            state_path=tmp_path / "s.json",
            model=model,
            gain=0.4,
            frames_per_update=7,
            step_limit_nm=80.0,
            offset_limit_nm=900.0,
            accept_bands=("H", "K"),
            pixscale_rtol=0.12,
        )
    )
    cfg = load_config(path)
    assert cfg.endpoints.frames == ep.frames and cfg.endpoints.control == ep.control
    assert cfg.loop.gain == 0.4 and cfg.loop.frames_per_update == 7
    assert cfg.loop.offset_limit_nm == 900.0 and cfg.loop.step_limit_nm == 80.0
    assert cfg.model.path == model.resolve() and cfg.model.accept_bands == ("H", "K")
    assert cfg.metrics.port == 0 and cfg.state.path == (tmp_path / "s.json").resolve()
    assert str(cfg.loop.initial_state) == "open"


def test_bench_argv_parses_with_the_serve_command(tmp_path: Path) -> None:
    import argparse

    from sim_bench.commands import serve

    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers())
    argv = bench_argv(DemoConfig(), Endpoints.free(), tmp_path / "t.csv")
    args = parser.parse_args(argv[3:])
    assert args.time_compression == 60.0 and args.drift == "ramp" and args.rate == 5.0
    argv = bench_argv(DemoConfig(drift_start_km=88.2), Endpoints.free(), tmp_path / "t.csv")
    assert parser.parse_args(argv[3:]).drift_start_km == 88.2


def test_children_stop_kills_the_whole_process_group(tmp_path: Path) -> None:
    pids = tmp_path / "pids"
    script = f"sleep 60 & echo $! > {pids}; wait"
    with Children() as kids:
        child = kids.start("sh", ["/bin/sh", "-c", script], tmp_path / "sh.log")
        t_end = time.monotonic() + 5
        while not (pids.exists() and pids.read_text().strip()) and time.monotonic() < t_end:
            time.sleep(0.05)
        grandchild = int(pids.read_text())
    assert not child.alive()
    time.sleep(0.2)
    assert not _running(grandchild)


def _running(pid: int) -> bool:
    # a killed orphan may linger as a zombie until init reaps it: that is not running
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    status = Path(f"/proc/{pid}/status")
    return not status.exists() or "State:\tZ" not in status.read_text()


def _rows(t_close: float) -> TruthRows:
    t = np.arange(0.0, 60.0, 0.2)
    sodium = 300.0 + 2.0 * t
    offset = np.where(t < t_close, 0.0, sodium - 5.0 * np.exp(-(t - t_close)))
    return TruthRows(
        t=t + 1.8e9,
        sodium_focus_nm=sodium,
        offset_nm=offset,
        residual_focus_nm=sodium - offset,
        seq=np.arange(t.size),
    )


def test_loop_scores_and_figure(tmp_path: Path) -> None:
    rows = _rows(20.0)
    s = loop_scores(rows, t_close=1.8e9 + 20.0, settle_s=10.0)
    scored = rows.t >= 1.8e9 + 30.0
    assert s.n_closed == int(scored.sum())
    assert s.open_loop_rms_nm == pytest.approx(np.sqrt(np.mean(rows.sodium_focus_nm[scored] ** 2)))
    assert s.closed_loop_rms_nm < 0.01 and s.ratio < 1e-4
    assert s.open_phase_rms_nm > 300.0
    assert s.max_abs_offset_nm == pytest.approx(rows.offset_nm.max())
    out = closed_loop_figure(
        rows, t_close=1.8e9 + 20.0, path=tmp_path / "c.png", title="t", scores=s
    )
    assert mpimg.imread(out).shape[1] > 800


def test_demo_cli_rejects_bad_values(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["--duration-s", "-1", "--out", str(tmp_path)]) == 2
    assert "--duration-s" in capsys.readouterr().err
    assert main(["--model", str(tmp_path / "none.onnx"), "--out", str(tmp_path)]) == 2
    assert "--model" in capsys.readouterr().err
    assert main(["--drift-start-km", "70", "--out", str(tmp_path)]) == 2
    assert "--drift-start-km" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # refused before any child or file
    assert main(["--open-s", "100", "--duration-s", "90", "--out", str(tmp_path)]) == 2
    assert "loop never closes" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_loop_scores_give_the_settled_loop_and_the_signed_largest_offset() -> None:
    # a long acquisition, as on the S8 bench: the slew dominates the "after settling"
    # RMS, the last 30 s show the loop as it settled
    t = np.arange(0.0, 90.0, 0.2)
    sodium = np.full(t.size, -994.0)
    offset = np.where(t < 20.0, 0.0, -994.0 * (1 - np.exp(-(t - 20.0) / 10.0)))
    rows = TruthRows(t=t, sodium_focus_nm=sodium, offset_nm=offset,
                     residual_focus_nm=sodium - offset, seq=np.arange(t.size))  # fmt: skip
    s = loop_scores(rows, t_close=20.0, settle_s=15.0)
    last = t >= t[-1] - 30.0
    assert s.final_rms_nm == pytest.approx(np.sqrt(np.mean((sodium - offset)[last] ** 2)))
    assert s.final_rms_nm < 0.2 * s.closed_loop_rms_nm
    assert s.largest_offset_nm == pytest.approx(offset.min()) and s.largest_offset_nm < 0
    assert s.final_window_s == pytest.approx(30.0, abs=0.2)
    # a run scored for 15 s: its "last 30 s" are those 15 s, and it says so
    short = loop_scores(rows, t_close=60.0, settle_s=15.0)
    assert short.final_window_s == pytest.approx(t[-1] - 75.0)
    assert short.final_rms_nm == pytest.approx(np.sqrt(np.mean((sodium - offset)[t >= 75.0] ** 2)))


@pytest.mark.slow
def test_demo_runs_end_to_end_and_leaves_no_children(tmp_path: Path) -> None:
    import subprocess

    out = tmp_path / "demo"
    r = subprocess.run(
        [sys.executable, "-m", "sim_bench.demo", "--duration-s", "30", "--open-s", "5",
         "--no-watch", "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert "loop closed" in r.stderr and "wrote" in r.stderr
    assert (out / "closed_loop.png").stat().st_size > 10_000
    assert (out / "truth.csv").read_text().count("\n") > 20
    assert "background_built" in (out / "daemon.log").read_text()
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert left.stdout.strip() == "", f"children left running: {left.stdout}"
