"""Flags of the sim-bench commands that reach their code.

From the 2026-12-15 mutation audit of sim_bench (round 2):

- B6: ``bench``'s config override keeps ``discard_steps`` in ``steps_per_batch``.
- CB3: ``bound --residual-unknown`` reaches the observer (the report's ``kind``).
- CG1, CR1: ``generate --overwrite`` and ``ramp --overwrite`` replace a different run.
- CP3: ``replay --loop`` (and ``--rate``, ``--startup-delay-s``) reach ``ReplayConfig``.
- CP5: replaying onto an endpoint already bound is one ``--endpoint`` line, exit 2.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from conftest import one_line_error

import service.clitools as clitools_mod
import sim_bench.replay as replay_mod
from service.fitsfiles import FileHeader
from service.fitswrite import write_frame_file
from sim_bench.cli import main
from sim_bench.commands.bench import override
from sim_bench.scenarios import scenario

# --- B6: bench's override ---------------------------------------------------------------------


def test_bench_override_keeps_the_discarded_steps() -> None:
    """``n_steps`` are the kept steps: the warm-up steps come on top, or the config is invalid.

    Without them the bench's 10-step warm-up config has -20 kept steps and
    ``sim-bench bench`` crashes before timing anything.
    """
    base = scenario("S4")
    short = override(base, 10, 80)
    assert short.discard_steps == base.discard_steps == 30
    assert short.steps_per_batch == 40
    assert short.exposures_per_batch == 1
    assert short.pupil_px == 80
    long = override(base, 200, 160)
    assert long.steps_per_batch - long.discard_steps == 200
    assert long.exposures_per_batch == 200 // base.camera.steps_per_exposure
    assert long.pupil_px == 160
    assert type(long) is type(base) and long.camera == base.camera


# --- CB3: bound --residual-unknown ------------------------------------------------------------


def test_bound_residual_unknown_reaches_the_observer(
    capsys: pytest.CaptureFixture[str], in_process: None
) -> None:
    """Without the wiring the flag's comparison estimator silently is the bound again."""
    argv = ["bound", "--scenario", "S8", "--exposures", "2", "--workers", "1", "--quiet"]
    argv += ["--coarse-step-nm", "50", "--fine-step-nm", "10"]
    assert main([*argv, "--residual-unknown"]) == 0
    untold = json.loads(capsys.readouterr().out)
    assert untold["kind"] == "model observer, residual unknown"
    assert untold["summary"]["n_exposures"] == 2
    assert main(argv) == 0
    told = json.loads(capsys.readouterr().out)
    assert told["kind"] == "ideal-observer bound"
    # same exposures, another observer: the estimates differ
    assert told["summary"]["rmse_nm"] != untold["summary"]["rmse_nm"]


# --- CG1, CR1: --overwrite ---------------------------------------------------------------------


def test_generate_overwrite_replaces_a_different_data_set(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], in_process: None
) -> None:
    """The refusal tells the user to add --overwrite: it must then replace the data set."""
    out = tmp_path / "ds"
    argv = ["generate", "--scenario", "S1", "--exposures", "1", "--workers", "1", "--quiet"]
    argv += ["--out", str(out)]
    assert main(argv) == 0
    manifest = out / "dataset.json"
    assert json.loads(manifest.read_text())["scenario"]["camera"]["magnitude"] == 13.0
    capsys.readouterr()
    assert main([*argv, "--magnitude", "14"]) == 2
    assert "--overwrite" in one_line_error(capsys)
    assert main([*argv, "--magnitude", "14", "--overwrite"]) == 0
    written = json.loads(manifest.read_text())
    assert written["complete"] and written["scenario"]["camera"]["magnitude"] == 14.0
    # and the directory now resumes as that data set (no refusal without --overwrite)
    assert main([*argv, "--magnitude", "14"]) == 0


def test_ramp_overwrite_replaces_a_different_ramp(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], in_process: None
) -> None:
    """Same for ``ramp``: a new --seed with --overwrite rewrites the ramp."""
    out = tmp_path / "ramp"
    argv = ["ramp", "--preset", "T1", "--step-nm", "600", "--workers", "1", "--quiet"]
    argv += ["--out", str(out)]
    assert main(argv) == 0
    manifest = out / "ramp.json"
    first = json.loads(manifest.read_text())
    assert first["seed"] == 0
    capsys.readouterr()
    assert main([*argv, "--seed", "1"]) == 2
    assert "--overwrite" in one_line_error(capsys)
    assert main([*argv, "--seed", "1", "--overwrite"]) == 0
    written = json.loads(manifest.read_text())
    assert written["complete"] and written["seed"] == 1
    assert [s["seed"] for s in written["steps"]] != [s["seed"] for s in first["steps"]]
    assert main([*argv, "--seed", "1"]) == 0


# --- CP3, CP5: replay -------------------------------------------------------------------------


def _write_frames(d: Path) -> None:
    rng = np.random.default_rng(0)
    write_frame_file(
        d / "a_step.fits",
        rng.integers(1000, 2000, (3, 8, 10)).astype(np.uint16),
        FileHeader(imagetyp="OBJECT", exptime_s=0.5, band="K", pixscale_arcsec=0.05),
    )


def test_replay_loop_flag_reaches_the_replay_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--loop`` must make the replay repeat; the looping itself is tested in replay()."""
    _write_frames(tmp_path)
    seen: list[replay_mod.ReplayConfig] = []

    def fake_replay(frames: Any, *, config: replay_mod.ReplayConfig, **kw: Any) -> int:
        seen.append(config)
        return 0

    monkeypatch.setattr(replay_mod, "replay", fake_replay)
    # no SIGINT/SIGTERM handlers left behind in the test process
    monkeypatch.setattr(clitools_mod, "stop_on_signals", threading.Event)
    endpoint = f"ipc://{tmp_path}/r.sock"
    argv = ["replay", str(tmp_path), "--endpoint", endpoint, "--rate", "50"]
    assert main([*argv, "--loop", "--startup-delay-s", "0.25"]) == 0
    assert main([*argv, "--startup-delay-s", "0"]) == 0
    looped, once = seen
    assert looped.loop is True and once.loop is False
    assert looped.rate_hz == once.rate_hz == 50.0
    assert looped.startup_delay_s == 0.25 and once.startup_delay_s == 0.0
    assert looped.endpoint == once.endpoint == endpoint


@pytest.mark.parametrize("scheme", ["tcp", "ipc"])
def test_replay_onto_a_bound_endpoint_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], scheme: str
) -> None:
    """An endpoint in use is the user's error: one ``--endpoint`` line, exit 2, no traceback.

    On ipc libzmq would rebind silently (it unlinks the old socket file) and
    take the socket over from the process that holds it: ``service.endpoints``
    refuses that as a TCP port in use is refused.
    """
    _write_frames(tmp_path)
    ctx = zmq.Context()
    taken = ctx.socket(zmq.PUB)
    try:
        if scheme == "tcp":
            port = taken.bind_to_random_port("tcp://127.0.0.1")
            endpoint = f"tcp://127.0.0.1:{port}"
        else:
            endpoint = f"ipc://{tmp_path / 'frames.sock'}"
            taken.bind(endpoint)
        argv = ["replay", str(tmp_path), "--endpoint", endpoint, "--startup-delay-s", "0"]
        assert main(argv) == 2
        line = one_line_error(capsys)
        assert line.startswith("sim-bench: error: --endpoint:") and endpoint in line
        assert "Address already in use" in line
    finally:
        taken.close(0)
        ctx.term()
