"""Offline estimation follows the daemon's rules for the model's output (style audit, finding 4)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from test_e2e_support import BAND, PIXSCALE_ARCSEC, OracleStream, oracle_metadata

from service.fitsfiles import FileHeader
from service.fitswrite import write_frame_file
from service.offline import OnnxEstimator, estimate_files, score_rows, write_csv


class FakeSession:
    """A model that returns ``outputs`` (nm) for the windows of each call, in order."""

    def __init__(self, outputs: list[float]) -> None:
        self._outputs = outputs

    def run(self, output_names: list[str] | None, input_feed: dict[str, Any]) -> list[Any]:
        (windows,) = input_feed.values()
        n = int(windows.shape[0])
        out, self._outputs = self._outputs[:n], self._outputs[n:]
        return [np.asarray(out, dtype=np.float32).reshape(n, 1)]


def oracle_file(path: Path, focus_nm: list[float]) -> Path:
    stream = OracleStream(np.random.default_rng(1), noise_adu=0.0)
    cube: npt.NDArray[Any] = np.stack([stream.next_exposure(f)[0] for f in focus_nm])
    hdr = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC)
    return write_frame_file(path, cube, hdr, {"FOCUSNM": np.asarray(focus_nm)})


def test_a_nan_model_output_is_rejected_as_the_daemon_does(tmp_path: Path) -> None:
    """A NaN or inf output: no number in the CSV, not scored, ``warn`` told (nonfinite_estimate)."""
    path = oracle_file(tmp_path / "f.fits", [-100.0, 0.0, 100.0, 200.0])
    meta = oracle_metadata(valid_range_nm=(-500.0, 500.0))
    said: list[str] = []
    est = OnnxEstimator(FakeSession([np.nan, 1.0, np.inf, 201.0]), meta)
    rows = estimate_files([path], est, warn=said.append)
    assert [r.estimate_nm for r in rows] == [None, 1.0, None, 201.0]
    assert [r.raw_estimate_nm for r in rows] == [None, 1.0, None, 201.0]
    assert len(said) == 1 and "2 of 4 frames" in said[0] and "(nonfinite_estimate)" in said[0]
    out = tmp_path / "e.csv"
    write_csv(rows, out)
    with out.open() as f:
        table = list(csv.DictReader(f))
    assert [(r["estimate_nm"], r["raw_estimate_nm"]) for r in table] == [
        ("", ""),
        ("1.000", "1.000"),
        ("", ""),
        ("201.000", "201.000"),
    ]
    scores = score_rows(rows)
    assert scores is not None and scores[0].n == 2 and np.isfinite(scores[0].rmse_nm)


def test_the_offline_clip_is_the_daemons_range_guard(tmp_path: Path) -> None:
    """Beyond the valid range the estimate is clipped, the raw estimate kept."""
    path = oracle_file(tmp_path / "f.fits", [0.0, 0.0])
    est = OnnxEstimator(
        FakeSession([-900.0, 700.0]), oracle_metadata(valid_range_nm=(-500.0, 500.0))
    )
    rows = estimate_files([path], est)
    assert [(r.estimate_nm, r.raw_estimate_nm) for r in rows] == [(-500.0, -900.0), (500.0, 700.0)]


def test_the_cli_says_how_many_rows_are_empty(
    tmp_path: Path, monkeypatch: Any, capsys: Any
) -> None:
    """The diff review: 'wrote 4 estimates' where two rows had no estimate."""
    import service.commands.estimate as command
    from service.clitools import run_cli
    from service.estimator import LoadedModel

    path = oracle_file(tmp_path / "f.fits", [-100.0, 0.0, 100.0, 200.0])
    meta = oracle_metadata(valid_range_nm=(-500.0, 500.0))
    fake = LoadedModel(
        session=FakeSession([np.nan, 1.0, np.inf, 201.0]), meta=meta, sha256="0" * 64, path=path
    )
    monkeypatch.setattr(command, "_load_model", lambda _path: fake)
    out = tmp_path / "e.csv"
    argv = ["estimate", str(path), "--out", str(out), "--model", str(path)]
    assert run_cli("focusloop", "", ["service.commands.estimate"], argv) == 0
    printed = capsys.readouterr().out
    assert f"wrote 4 rows to {out}, 2 of them empty (non-finite model output)" in printed
    assert "(2 estimates with known focus)" in printed
