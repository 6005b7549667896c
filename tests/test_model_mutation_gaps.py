"""Tests for the gaps found by the 2026-12-15 mutation audit of model_export, round 2.

Each test pins a behaviour that a one-line change to the code added or
changed that day could break while every earlier test still passed.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import write_tiny_model
from test_model_end_to_end import noisy_response, run

from model_export.data import load_dataset
from model_export.evaluate import evaluate
from model_export.metrics import RISE_SIGMA, monotonic_range
from model_export.synthetic import SyntheticConfig, write_dataset

__all__ = ["run"]  # the trained model's fixture, reused


def test_a_rise_counts_against_the_combined_error_of_both_steps() -> None:
    """The difference of two independent step means has the standard error
    hypot(se_a, se_b), not the larger of the two: a rise of 2.5 standard errors
    between two steps of equal error is within RISE_SIGMA (2) times their
    combined error (2.83) and must end the valid range, or a model's range is
    claimed over steps where its response may be flat."""
    steps = np.array([-200.0, 0.0, 200.0, 400.0])
    se = np.full(4, 10.0)
    means = np.array([-200.0, 0.0, 200.0, 200.0 + 2.5 * 10.0])
    assert RISE_SIGMA * np.hypot(10.0, 10.0) > 25.0 > RISE_SIGMA * 10.0
    assert monotonic_range(steps, means, se) == (-200.0, 200.0)
    # a rise beyond the combined error still counts
    means[-1] = 200.0 + 3.0 * 10.0
    assert monotonic_range(steps, means, se) == (-200.0, 400.0)


def test_recorded_test_count_is_the_last_stages_test_split(tmp_path: Path) -> None:
    """evaluate's n_recorded_test counts the exposures in the model's recorded
    test split, which is the final stage's: a curriculum's earlier stage split
    other batches, and counting its test keys would misreport which scored
    exposures the recorded test metrics stand for."""
    cfg = SyntheticConfig(frame_px=20, photons=2e4, read_noise_e=5.0)
    data = write_dataset(tmp_path / "d", cfg, n_batches=4, per_batch=3, seed=7)
    ds = load_dataset(data, window_px=16)
    keys = np.unique(ds.keys(), axis=0).tolist()
    recipe: dict[str, object] = {
        "data": [
            {"train_keys": [], "val_keys": [], "test_keys": [keys[0], keys[1], keys[2]]},
            {"train_keys": [], "val_keys": [], "test_keys": [keys[3]]},
        ]
    }
    model = write_tiny_model(
        tmp_path / "m.onnx",
        band=ds.band,
        pixscale_arcsec=ds.pixscale_arcsec,
        recipe=recipe,
    )
    ev, _meta, _ds = evaluate(model.path, data, threads=1)
    assert ev.scores.n == 12 and ev.n_excluded == 0
    assert ev.n_recorded_test == 3


def test_evaluate_excludes_every_stages_training_batches(tmp_path: Path) -> None:
    """A curriculum's earlier stage may have trained on batches the final stage
    never held (its own data set): evaluate must exclude the training and
    validation keys of every stage, or scoring that stage's set would score
    the data the model was fitted on."""
    cfg = SyntheticConfig(frame_px=20, photons=2e4, read_noise_e=5.0)
    data = write_dataset(tmp_path / "d", cfg, n_batches=4, per_batch=3, seed=7)
    ds = load_dataset(data, window_px=16)
    keys = np.unique(ds.keys(), axis=0).tolist()
    recipe: dict[str, object] = {
        "data": [
            {"train_keys": [keys[0]], "val_keys": [keys[1]], "test_keys": []},
            {"train_keys": [[999, 0]], "val_keys": [[999, 1]], "test_keys": [[999, 2]]},
        ]
    }
    model = write_tiny_model(
        tmp_path / "m.onnx", band=ds.band, pixscale_arcsec=ds.pixscale_arcsec, recipe=recipe
    )
    ev, _meta, _ds = evaluate(model.path, data, threads=1)
    assert ev.n_excluded == 6 and ev.scores.n == 6


def test_export_data_must_hold_every_recorded_test_batch(tmp_path: Path) -> None:
    """export --data records the metrics of "the test split": a copy that holds
    only some of the recorded test batches must be refused, not scored as if
    it were the whole split, whatever number of them is missing."""
    from model_export.data import DataError
    from model_export.valid_range import test_split

    cfg = SyntheticConfig(frame_px=36, photons=2e4, read_noise_e=5.0)
    data = write_dataset(tmp_path / "d", cfg, n_batches=4, per_batch=2, seed=7)
    ds = load_dataset(data, window_px=32)
    keys = np.unique(ds.keys(), axis=0).tolist()
    entry = {
        "source": ds.source,
        "seeds": sorted(set(ds.seed.tolist())),
        "test_keys": [keys[0], keys[1]],
    }
    info = {"window_px": 32, "band": ds.band, "pixscale_arcsec": ds.pixscale_arcsec}
    ckpt = {"info": {**info, "data": [entry]}}
    assert len(test_split(ckpt, data)) == 4
    partial = tmp_path / "partial"
    shutil.copytree(data, partial)
    (partial / f"batch{keys[1][1]:04d}.fits").unlink()
    with pytest.raises(DataError, match="holds 1 of the checkpoint's 2 test batches"):
        test_split(ckpt, partial)


def test_evaluate_says_only_of_a_mixed_set_which_part_is_the_recorded_test_split(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """evaluate's summary line says how many scored exposures are in the recorded
    test split "and the others in batches it never saw" only where both kinds
    are there: said of a set that is all recorded test split, it would claim
    unseen batches that do not exist."""
    from model_export.cli import main

    cfg = SyntheticConfig(frame_px=20, photons=2e4, read_noise_e=5.0)
    data = write_dataset(tmp_path / "d", cfg, n_batches=3, per_batch=2, seed=7)
    ds = load_dataset(data, window_px=16)
    keys = np.unique(ds.keys(), axis=0).tolist()
    for name, test_keys, says in (
        ("all", keys, False),
        ("some", keys[:1], True),
    ):
        recipe: dict[str, object] = {
            "data": [{"train_keys": [], "val_keys": [], "test_keys": test_keys}]
        }
        model = write_tiny_model(
            tmp_path / f"{name}.onnx",
            band=ds.band,
            pixscale_arcsec=ds.pixscale_arcsec,
            recipe=recipe,
        )
        args = ["evaluate", "--model", str(model.path), "--data", str(data)]
        assert main([*args, "--out", str(tmp_path / name)]) == 0
        out = capsys.readouterr().out
        assert ("in the model's recorded test split, the others" in out) is says, out
        if says:
            assert "n=6 (2 in the model's recorded test split" in out


def test_a_test_atmosphere_of_any_earlier_stage_stays_a_test_batch() -> None:
    """A key that any earlier stage held out for testing keeps its test split in
    the next stage even where another stage's entry lists it for training: a
    test atmosphere trained on later would make the final test metrics those
    of training data."""
    from model_export.data import Dataset
    from model_export.stage import inherited_splits

    ds = Dataset(
        windows=np.zeros((2, 1, 16, 16), dtype=np.float32),
        focus_nm=np.zeros(2),
        astig_nm=np.zeros(2),
        batch=np.array([0, 1], dtype=np.int64),
        seed=np.array([7, 8], dtype=np.int64),
        band="K",
        pixscale_arcsec=0.05,
    )
    lineage = [
        {"train_keys": [[7, 0]], "val_keys": [[8, 1]], "test_keys": []},
        {"train_keys": [], "val_keys": [], "test_keys": [[7, 0]]},
    ]
    assert inherited_splits(ds, lineage) == {0: "test", 1: "val"}


def test_fixed_splits_of_batches_the_data_set_lacks_are_ignored() -> None:
    """split_batches' ``fixed`` may name batches an earlier stage split that this
    data set does not hold: they must not enter any split (a split naming a
    batch that is not there) nor shift the draw of the batches that are."""
    from model_export.data import SplitConfig, split_batches

    cfg = SplitConfig(seed=3)
    ids = np.arange(10)
    assert split_batches(ids, cfg, {99: "test", 98: "train"}) == split_batches(ids, cfg)


def test_evaluate_prints_which_rise_its_monotonic_range_counted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The monotonic range evaluate prints depends on its rule (a rise beyond 2
    standard errors, or any rise for one averaged window per step); the line
    must say which, or two ranges measured differently read as comparable."""
    import model_export.evaluate as ev
    from model_export.cli import main
    from model_export.synthetic import write_ramp

    cfg = SyntheticConfig(frame_px=20, photons=2e4, read_noise_e=5.0)
    ramp = write_ramp(tmp_path / "r", cfg, steps_nm=[-400, -200, 0, 200, 400], shots=3, seed=9)
    ds = load_dataset(ramp, window_px=16)
    per_shot = noisy_response(ds.focus_nm)
    monkeypatch.setattr(ev, "predict_onnx", lambda _s, w: per_shot[: len(w), None])
    model = write_tiny_model(tmp_path / "m.onnx", band=ds.band, pixscale_arcsec=ds.pixscale_arcsec)
    args = ["evaluate", "--model", str(model.path), "--data", str(ramp)]
    assert main([*args, "--out", str(tmp_path / "rep")]) == 0
    assert f"monotonic over -400 .. 200 nm ({ev.RULE_SE})" in capsys.readouterr().out


def test_export_says_which_end_of_the_valid_range_is_the_ramps_own(
    run: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """An end of the measured valid range that is the ramp's own first or last
    step is where the ramp stopped, not where the response turned: export must
    say so, or the operator reads a ramp's extent as the model's limit."""
    import model_export.valid_range as vr
    from model_export.cli import main

    ramp = load_dataset(run["ramp"], window_px=32)
    response = noisy_response(ramp.focus_nm)
    monkeypatch.setattr(vr, "predict", lambda _model, _windows: response[:, None])
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--data", str(run["data"])]
    assert main([*args, "--ramp", str(run["ramp"]), "--out", str(tmp_path / "m.onnx")]) == 0
    out = capsys.readouterr().out
    assert (
        f"valid (monotonic) range: -400 .. 200 nm (ramp {run['ramp']}; -400 nm the ramp's own "
        "end: it may extend beyond)"
    ) in out
