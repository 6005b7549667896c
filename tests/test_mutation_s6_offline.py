"""Mutation probe (session 6): offline estimation's non-finite-output warning, counted right."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from test_e2e_support import oracle_metadata
from test_service_style_offline import FakeSession, oracle_file

from service.offline import OnnxEstimator, estimate_files


def test_the_warning_counts_the_non_finite_outputs_not_the_finite_ones(tmp_path: Path) -> None:
    path = oracle_file(tmp_path / "f.fits", [-100.0, 0.0, 100.0, 200.0])
    said: list[str] = []
    est = OnnxEstimator(FakeSession([np.nan, 1.0, 2.0, 3.0]), oracle_metadata())
    rows = estimate_files([path], est, warn=said.append)
    assert [r.estimate_nm is None for r in rows] == [True, False, False, False]
    assert len(said) == 1 and "for 1 of 4 frames" in said[0]


def test_a_non_finite_focus_step_average_is_warned_of_once_per_step(tmp_path: Path) -> None:
    """With ``average_cubes`` each step is one estimate; a NaN one is warned of, and says so."""
    path = oracle_file(tmp_path / "f.fits", [-100.0, -100.0, 100.0, 100.0])
    said: list[str] = []
    est = OnnxEstimator(FakeSession([np.nan, 50.0]), oracle_metadata())
    rows = estimate_files([path], est, average_cubes=True, warn=said.append)
    assert [(r.estimate_nm, r.focus_nm) for r in rows] == [(None, -100.0), (50.0, 100.0)]
    assert len(said) == 1
    assert "1 of 1 focus-step average" in said[0] and "(nonfinite_estimate)" in said[0]


def _cli_output(tmp_path: Path, monkeypatch: Any, capsys: Any, outputs: list[float]) -> str:
    """What ``focusloop estimate`` prints for a 4-frame file and a model returning ``outputs``."""
    import service.commands.estimate as command
    from service.clitools import run_cli
    from service.estimator import LoadedModel

    path = oracle_file(tmp_path / "f.fits", [-100.0, 0.0, 100.0, 200.0])
    meta = oracle_metadata(valid_range_nm=(-500.0, 500.0))
    fake = LoadedModel(session=FakeSession(outputs), meta=meta, sha256="0" * 64, path=path)
    monkeypatch.setattr(command, "_load_model", lambda _path: fake)
    argv = ["estimate", str(path), "--out", str(tmp_path / "e.csv"), "--model", str(path)]
    assert run_cli("focusloop", "", ["service.commands.estimate"], argv) == 0
    return str(capsys.readouterr().out)


def test_the_cli_counts_the_empty_rows(tmp_path: Path, monkeypatch: Any, capsys: Any) -> None:
    printed = _cli_output(tmp_path, monkeypatch, capsys, [np.inf, 1.0, 2.0, 3.0])
    assert "rows to " in printed and ", 1 of them empty (non-finite model output)" in printed


def test_the_cli_says_nothing_of_empty_rows_when_there_are_none(
    tmp_path: Path, monkeypatch: Any, capsys: Any
) -> None:
    printed = _cli_output(tmp_path, monkeypatch, capsys, [0.0, 1.0, 2.0, 3.0])
    assert "wrote 4 rows to " in printed and "empty" not in printed


def test_raw_runs_the_model_in_batches_and_keeps_every_window_in_order() -> None:
    """Five windows in batches of two: three calls, five outputs, the model's order."""
    meta = oracle_metadata()
    windows = np.zeros((5, 1, meta.window_px, meta.window_px), np.float32)
    est = OnnxEstimator(FakeSession([1.0, 2.0, np.nan, 4.0, 5.0]), meta, batch_size=2)
    raw = est.raw(windows)
    np.testing.assert_array_equal(raw, [1.0, 2.0, np.nan, 4.0, 5.0])
