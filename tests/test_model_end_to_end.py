"""Tiny end-to-end run through the CLI: train, export, onnxruntime, evaluate."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from model_export.checkpoint import load_checkpoint, model_from_checkpoint
from model_export.cli import main
from model_export.data import load_dataset
from model_export.data_manifest import is_ramp
from model_export.synthetic import SyntheticConfig, write_dataset, write_ramp
from service.model_meta import read_metadata


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("e2e")
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    data = write_dataset(root / "data", cfg, n_batches=6, per_batch=8, seed=5)
    ramp = write_ramp(root / "ramp", cfg, steps_nm=[-400, -200, 0, 200, 400], shots=3, seed=9)
    rundir = root / "run"
    args = ["train", "--scenario", "S4", "--data", str(data), "--out", str(rundir)]
    args += ["--epochs", "2", "--batch-size", "8", "--width", "8", "--threads", "1"]
    assert main(args) == 0
    model = root / "model.onnx"
    args = ["export", "--checkpoint", str(rundir / "best.pt"), "--data", str(data)]
    args += ["--valid-range", "-1000", "1000", "--out", str(model)]
    assert main(args) == 0
    return {"root": root, "data": data, "ramp": ramp, "run": rundir, "model": model}


def test_export_warns_of_a_valid_range_short_of_the_sodium_range(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The daemon would load such a model and clip the drift it exists to report."""
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--data", str(run["data"])]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(tmp_path / "m.onnx")]) == 0
    warning = "model-export: warning: the model's valid range -1000..1000 nm does not cover"
    assert any(line.startswith(warning) for line in capsys.readouterr().err.splitlines())


def test_a_model_flat_on_the_ramp_is_the_checkpoints_fault_not_the_ramps(
    run: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Retraining audit 2026-12-25: a model with no valid range was blamed on --ramp."""
    import model_export.metrics as metrics

    def flat(*_: object, **__: object) -> tuple[float, float]:
        raise metrics.NotMonotonicError("the mean response does not increase between 0 and 200 nm")

    monkeypatch.setattr("model_export.valid_range.monotonic_range", flat)
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--ramp", str(run["ramp"])]
    assert main([*args, "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(
        f"model-export: error: --checkpoint: on the ramp {run['ramp']}, the mean response does "
        "not increase between 0 and 200 nm: the model has no valid range"
    )
    assert not (tmp_path / "m.onnx").exists()


def test_train_refuses_a_ramp_as_its_data(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Retraining audit 2026-12-25: a validity ramp's 31 steps were trained on as 31 batches."""
    import json
    import shutil

    from service.manifests import MANIFEST_FORMAT, RAMP_KIND, RAMP_MANIFEST

    ramp = tmp_path / "ramp"
    shutil.copytree(run["ramp"], ramp)
    manifest = {"format": MANIFEST_FORMAT, "kind": RAMP_KIND, "complete": True}
    (ramp / RAMP_MANIFEST).write_text(json.dumps(manifest))
    out = tmp_path / "run"
    assert main(["train", "--data", str(ramp), "--epochs", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"model-export: error: --data: {ramp} is a focus ramp (ramp.json)")
    assert "\n" not in err and not out.exists()
    # a ramp.json of another tool is one of the files the layout ignores: no refusal for it
    (ramp / RAMP_MANIFEST).write_text(json.dumps({"kind": "ramp"}))
    assert not is_ramp(ramp) and is_ramp(tmp_path / "nothing") is False


def test_checkpoint_records_the_batch_split(run: dict[str, Path]) -> None:
    ckpt = load_checkpoint(run["run"] / "best.pt")
    split = ckpt["info"]["data"][-1]["split"]
    assert set(split["train"]) | set(split["val"]) | set(split["test"]) == set(range(6))
    assert not set(split["test"]) & (set(split["train"]) | set(split["val"]))
    assert (run["run"] / "last.pt").is_file()
    assert len(ckpt["history"]) >= 1


def test_onnx_matches_torch_and_has_metadata(run: dict[str, Path]) -> None:
    sess = ort.InferenceSession(str(run["model"]), providers=["CPUExecutionProvider"])
    meta = read_metadata(sess)
    assert meta.input_shape == (32, 32)
    assert meta.band == "H"
    assert meta.valid_range_nm == (-1000.0, 1000.0)
    assert "test_rmse_nm" in meta.metrics
    assert meta.recipe["test_keys"]
    ds = load_dataset(run["data"], window_px=32)
    for batch in (1, 5):  # dynamic batch axis
        out = sess.run(None, {meta.input_name: ds.windows[:batch]})[0]
        assert out.shape == (batch, 1)
    model = model_from_checkpoint(load_checkpoint(run["run"] / "best.pt"))
    with torch.no_grad():
        ref = model(torch.from_numpy(ds.windows)).numpy()
    got = sess.run(None, {meta.input_name: ds.windows})[0]
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())


def test_resume_continues_after_last_epoch(
    run: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--data", str(run["data"]), "--out", str(run["run"]), "--resume"]
    args += ["--epochs", "3", "--batch-size", "8", "--width", "8", "--threads", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "resuming" in out and "epoch 3/3" in out and "epoch 1/3" not in out
    assert "nothing to do" not in out
    # again: every epoch is done, and it says so
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "nothing to do: 3 of 3 epochs are done" in out and "epoch 3/3" not in out


def test_evaluate_scores_only_unseen_batches(run: dict[str, Path]) -> None:
    out = run["root"] / "report"
    assert (
        main(
            [
                "evaluate",
                "--model",
                str(run["model"]),
                "--data",
                str(run["data"]),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    ckpt = load_checkpoint(run["run"] / "best.pt")
    n_test = 8 * len(ckpt["info"]["data"][-1]["split"]["test"])
    assert report["scores"]["n"] == n_test
    assert report["n_excluded_training"] == 48 - n_test
    assert list(out.glob("eval_*_prediction.png")) and list(out.glob("eval_*_residuals.png"))


def test_evaluate_ramp_one_estimate_per_step(run: dict[str, Path]) -> None:
    out = run["root"] / "ramp_report"
    args = ["evaluate", "--model", str(run["model"]), "--data", str(run["ramp"]), "--ramp"]
    assert main([*args, "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["scores"]["n"] == 5
    # the model's own camera: --resample changes nothing
    same = run["root"] / "ramp_report_resampled"
    assert main([*args, "--resample", "--out", str(same)]) == 0
    again = json.loads((same / "report.json").read_text())
    assert again["focus_scale"] == 1.0 and again["scores"] == report["scores"]


def test_a_report_replaced_in_its_directory_leaves_no_plot_of_the_old_one(
    run: dict[str, Path], tmp_path: Path
) -> None:
    """Retraining audit 2026-12-25: a second report into one --out kept the first's plots."""
    out = tmp_path / "report"
    args = ["evaluate", "--model", str(run["model"]), "--out", str(out)]
    assert main([*args, "--data", str(run["data"]), "--label", "first"]) == 0
    assert sorted(p.name for p in out.glob("*.png")) == [
        "eval_first_prediction.png",
        "eval_first_residuals.png",
    ]
    (out / "notes.png").write_bytes(b"the user's own")  # not a plot of a report: kept
    assert main([*args, "--data", str(run["ramp"]), "--ramp", "--label", "second"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["label"] == "second"
    assert report["plots"] == ["eval_second_prediction.png", "eval_second_residuals.png"]
    assert sorted(p.name for p in out.glob("*.png")) == [*report["plots"], "notes.png"]
    # the model's own camera: not resampled, and nothing the daemon would reject
    assert report["resampled"] is False and report["daemon_verdict"] is None
    # a report.json edited by hand names no file outside --out, nor an unusable name
    decoy = tmp_path / "decoy_prediction.png"
    decoy.write_bytes(b"keep")
    (out / "eval_x").mkdir()  # so that eval_x/../../decoy_prediction.png is the decoy
    assert (out / "eval_x/../../decoy_prediction.png").is_file()
    for label in ("x/../../decoy", "x" * 300, "a\x00b"):
        (out / "report.json").write_text(json.dumps({"label": label}))
        assert main([*args, "--data", str(run["ramp"]), "--ramp", "--label", "second"]) == 0
    assert decoy.read_bytes() == b"keep" and (out / "notes.png").is_file()
    # the same label again (its report.json its own): its plots are rewritten, not removed
    assert main([*args, "--data", str(run["ramp"]), "--ramp", "--label", "second"]) == 0
    assert all((out / name).is_file() for name in report["plots"])
    # a rebinned camera is said to be in the report
    assert main([*args, "--data", str(run["ramp"]), "--ramp", "--resample"]) == 0
    assert json.loads((out / "report.json").read_text())["resampled"] is True


def test_evaluate_first_exposures_only(
    run: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = load_checkpoint(run["run"] / "best.pt")
    first_test = min(ckpt["info"]["data"][-1]["split"]["test"])
    n_first = 8 * (first_test + 1)  # 8 exposures a batch: up to the first test batch
    out = run["root"] / "first"
    args = ["evaluate", "--model", str(run["model"]), "--data", str(run["data"])]
    assert main([*args, "--exposures", str(n_first), "--out", str(out)]) == 0
    saved = np.load(out / "predictions.npz")
    # of the first n exposures, only the first test batch's are scored
    assert set(saved["batch"].tolist()) == {first_test}
    report = json.loads((out / "report.json").read_text())
    assert report["scores"]["n"] == 8
    assert report["n_excluded_training"] == n_first - 8
    assert "warning" not in capsys.readouterr().err
    assert main([*args, "--exposures", "0", "--out", str(run["root"] / "first0")]) == 2
    assert "--exposures must be at least 1" in capsys.readouterr().err
    assert not (run["root"] / "first0").exists()
    # more than the directory holds: all are scored, and it says so
    assert main([*args, "--exposures", "1000", "--out", str(run["root"] / "first1000")]) == 0
    err = capsys.readouterr().err
    assert f"--exposures 1000, but {run['data']} holds 48: all of them were scored" in err


def test_evaluate_warns_that_a_data_set_is_no_ramp(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "set"
    shutil.copytree(run["data"], data)
    (data / "dataset.json").write_text(json.dumps({"format": 1, "kind": "dataset", "seed": 5}))
    args = ["evaluate", "--model", str(run["model"]), "--data", str(data), "--ramp"]
    assert main([*args, "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    assert "is a data set (dataset.json), not a ramp" in err
    # a ramp: no such warning
    args = ["evaluate", "--model", str(run["model"]), "--data", str(run["ramp"]), "--ramp"]
    assert main([*args, "--out", str(tmp_path / "r2")]) == 0
    assert "not a ramp" not in capsys.readouterr().err


def test_compare_pairs_evaluate_reports_of_the_same_exposures(
    run: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    one, two = run["root"] / "cmp_one", run["root"] / "cmp_two"
    args = ["evaluate", "--model", str(run["model"]), "--data", str(run["data"])]
    assert main([*args, "--out", str(one)]) == 0
    assert main([*args, "--out", str(two)]) == 0
    saved = np.load(one / "predictions.npz")
    ckpt = load_checkpoint(run["run"] / "best.pt")
    # the saved exposures are the test split's batches, named by seed and batch
    assert set(saved["batch"].tolist()) == set(ckpt["info"]["data"][-1]["split"]["test"])
    assert set(saved["seed"].tolist()) == {5}
    out = run["root"] / "cmp"
    assert main(["compare", str(one), str(two), "--resamples", "200", "--out", str(out)]) == 0
    report = json.loads((out / "compare.json").read_text())
    assert report["rmse_difference_nm"] == 0.0 and report["ci_nm"] == [0.0, 0.0]
    # both reports name the file they scored, and compare shows it
    scored = json.loads((one / "report.json").read_text())
    assert scored["model_path"] == str(run["model"].resolve()) and len(scored["model_id"]) == 12
    assert f"({scored['model_id']}) on {run['data']}" in capsys.readouterr().out
    # a ramp's report holds other exposures: refused, one line
    ramp = run["root"] / "cmp_ramp"
    assert main(["evaluate", "--model", str(run["model"]), "--data", str(run["ramp"]),
                 "--ramp", "--out", str(ramp)]) == 0  # fmt: skip
    assert main(["compare", str(one), str(ramp)]) == 2
    assert "score both models on the same data set" in capsys.readouterr().err


def test_report_is_strict_json_where_a_score_is_undefined(run: dict[str, Path]) -> None:
    # one ramp step: the truth does not vary, so R^2 and the slope are undefined
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    ramp = write_ramp(run["root"] / "one_step", cfg, steps_nm=[150], shots=3, seed=4)
    out = run["root"] / "one_step_report"
    args = ["evaluate", "--model", str(run["model"]), "--data", str(ramp), "--ramp"]
    assert main([*args, "--out", str(out)]) == 0

    def refuse(token: str) -> None:
        raise AssertionError(f"report.json holds {token}, which is not JSON")

    report = json.loads((out / "report.json").read_text(), parse_constant=refuse)
    assert report["scores"]["n"] == 1
    assert report["scores"]["r2"] is None and report["scores"]["slope"] is None
    assert isinstance(report["scores"]["rmse_nm"], float)


def test_bad_input_is_one_line_exit_2(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(
            [
                "evaluate",
                "--model",
                str(tmp_path / "x.onnx"),
                "--data",
                str(run["data"]),
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "--model" in err and len(err.splitlines()) == 1
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    assert "--data" in capsys.readouterr().err
    bad = tmp_path / "m.onnx"
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--out", str(bad)]
    assert main([*args, "--valid-range", "5", "-5"]) == 2
    assert not bad.exists() and not list(tmp_path.glob(".m.onnx*"))


def test_astigmatism_output_end_to_end(tmp_path: Path) -> None:
    """``--outputs 2``: trained on ASTIGNM, exported with both columns, scored, daemon-read."""
    from service.estimator import Estimator

    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0, astig_rms_nm=20.0)
    data = write_dataset(tmp_path / "data", cfg, n_batches=6, per_batch=8, seed=7)
    ds = load_dataset(data, window_px=32)
    assert ds.astig_nm.std() > 5.0  # the label varies around the 200 nm diversity
    rundir = tmp_path / "run"
    args = ["train", "--scenario", "S4", "--data", str(data), "--out", str(rundir), "--outputs"]
    args += ["2", "--epochs", "2", "--batch-size", "8", "--width", "8", "--threads", "1"]
    assert main(args) == 0
    model_path = tmp_path / "astig.onnx"
    args = ["export", "--checkpoint", str(rundir / "best.pt"), "--data", str(data)]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(model_path)]) == 0
    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    meta = read_metadata(sess)
    assert meta.outputs == ("focus_nm", "astig_nm")
    ckpt = load_checkpoint(rundir / "best.pt")
    net = model_from_checkpoint(ckpt).eval()
    with torch.no_grad():
        ref = net(torch.from_numpy(ds.windows[:16])).numpy()
    got = sess.run(None, {meta.input_name: ds.windows[:16]})[0]
    assert got.shape == (16, 2)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)
    # the daemon reads column 0 of a two-output model
    np.testing.assert_allclose(Estimator(sess, meta).estimate(ds.windows[:16]), got[:, 0])
    out = tmp_path / "report"
    assert (
        main(["evaluate", "--model", str(model_path), "--data", str(data), "--out", str(out)]) == 0
    )
    report = json.loads((out / "report.json").read_text())
    astig = report["astig_scores"]
    assert astig is not None and astig["n"] == report["scores"]["n"]
    assert np.isfinite(astig["rmse_nm"]) and astig["rmse_nm"] > 0


def test_stem_stride_one_reaches_the_checkpoint_and_the_graph(run: dict[str, Path]) -> None:
    """``--stem-stride 1``: a full-resolution first layer, exported and matched by onnxruntime."""
    rundir = run["root"] / "stride1"
    args = ["train", "--scenario", "S4", "--data", str(run["data"]), "--out", str(rundir)]
    args += ["--epochs", "1", "--batch-size", "8", "--width", "8", "--threads", "1"]
    assert main([*args, "--stem-stride", "1"]) == 0
    ckpt = load_checkpoint(rundir / "best.pt")
    assert ckpt["resnet_config"]["stem_stride"] == 1
    net = model_from_checkpoint(ckpt).eval()
    assert net.conv1.stride == (1, 1)
    model_path = run["root"] / "stride1.onnx"
    args = ["export", "--checkpoint", str(rundir / "best.pt"), "--data", str(run["data"])]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(model_path)]) == 0
    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    meta = read_metadata(sess)
    assert meta.recipe["resnet"]["stem_stride"] == 1
    ds = load_dataset(run["data"], window_px=32)
    with torch.no_grad():
        ref = net(torch.from_numpy(ds.windows[:8])).numpy()
    got = sess.run(None, {meta.input_name: ds.windows[:8]})[0]
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)


def test_export_time_warns_of_a_model_over_the_daemons_budget(
    run: dict[str, Path], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--time`` prints every timing, and a slow lone window gets one warning line."""
    from model_export import timing

    slow = [
        timing.Timing(batch=1, threads=1, median_s=0.6e-3, p99_s=0.9e-3),
        timing.Timing(batch=32, threads=1, median_s=15e-3, p99_s=20e-3),
    ]
    monkeypatch.setattr(timing, "time_onnx", lambda *_a, **_k: slow)
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--data", str(run["data"])]
    args += ["--valid-range", "-1100", "1100", "--out", str(run["root"] / "slow.onnx"), "--time"]
    assert main(args) == 0
    out = capsys.readouterr()
    assert "threads=1 batch=32: median 15.000 ms" in out.out
    warnings = [ln for ln in out.err.splitlines() if ln.startswith("model-export: warning:")]
    assert len(warnings) == 1 and "0.600 ms" in warnings[0]
    monkeypatch.setattr(timing, "time_onnx", lambda *_a, **_k: slow[1:])
    assert main(args) == 0
    assert "warning" not in capsys.readouterr().err


def test_export_checks_onnxruntime_on_the_whole_test_split(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import model_export.export as export_module

    # 3 batches of 520: the test split is one batch, more than a 512-window sample
    cfg = SyntheticConfig(frame_px=34, photons=3e4, read_noise_e=5.0, static_rms_nm=0.0)
    data = write_dataset(tmp_path / "data", cfg, n_batches=3, per_batch=520, seed=3)
    rundir = tmp_path / "run"
    args = ["train", "--data", str(data), "--out", str(rundir), "--epochs", "1"]
    assert main([*args, "--width", "4", "--threads", "1", "--batch-size", "260"]) == 0
    seen: list[int] = []
    real = export_module.check_export

    def spy(model: object, path: Path, windows: np.ndarray, **kw: object) -> float:
        seen.append(len(windows))
        return real(model, path, windows, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(export_module, "check_export", spy)
    out = tmp_path / "m.onnx"
    args = ["export", "--checkpoint", str(rundir / "best.pt"), "--data", str(data)]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(out)]) == 0
    assert "test split (520 exposures)" in capsys.readouterr().out
    assert seen == [520]


def test_valid_range_is_measured_on_a_ramp_of_the_model_camera(
    run: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import model_export.valid_range as vr
    from model_export.data import DataError

    ckpt = load_checkpoint(run["run"] / "best.pt")
    info = ckpt["info"]
    ramp = load_dataset(run["ramp"], window_px=32)
    # a response that folds back above +200 nm (steps -400 .. 400 by 200)
    response = np.where(ramp.focus_nm <= 200.0, ramp.focus_nm, 400.0 - ramp.focus_nm)
    monkeypatch.setattr(vr, "predict", lambda _model, _windows: response[:, None])
    model = model_from_checkpoint(ckpt)
    camera = {"band": info["band"], "pixscale_arcsec": info["pixscale_arcsec"]}
    got = vr.ramp_valid_range(model, run["ramp"], window_px=32, **camera)
    assert got.interval_nm == (-400.0, 200.0) and got.at_ramp_end == (True, False)
    with pytest.raises(DataError, match="arcsec/px"):
        vr.ramp_valid_range(model, run["ramp"], window_px=32, band="K", pixscale_arcsec=0.05)


def noisy_response(focus_nm: np.ndarray) -> np.ndarray:
    """Per-shot estimates whose mean rises by 200 nm a step up to +200 nm and by
    5 nm from +200 to +400 nm, with a scatter of 30 nm over each step's shots:
    the last rise is within the noise, so only -400 .. +200 nm is valid."""
    response = np.where(focus_nm <= 200.0, focus_nm, 205.0)
    for step in np.unique(focus_nm):
        shots = np.flatnonzero(focus_nm == step)
        response[shots] += np.linspace(-30.0, 30.0, shots.size)
    return response


def test_export_measures_the_valid_range_beyond_the_shots_noise(
    run: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import model_export.valid_range as vr

    ramp = load_dataset(run["ramp"], window_px=32)
    response = noisy_response(ramp.focus_nm)
    monkeypatch.setattr(vr, "predict", lambda _model, _windows: response[:, None])
    out = tmp_path / "m.onnx"
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--data", str(run["data"])]
    assert main([*args, "--ramp", str(run["ramp"]), "--out", str(out)]) == 0
    meta = read_metadata(ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]))
    # any rise counted would give -400 .. +400
    assert meta.valid_range_nm == (-400.0, 200.0)
    assert meta.recipe["valid_range_at_ramp_end"] == [True, False]
    assert meta.recipe["valid_range_source"] == f"ramp {run['ramp']}"
    # which ramp, wherever export ran from (a synthetic ramp has no manifest: no bench)
    assert meta.recipe["valid_range_ramp"] == {"path": str(run["ramp"].resolve()), "bench": None}


def test_evaluate_on_a_ramp_says_which_rise_counted(
    run: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import model_export.evaluate as ev

    ramp = load_dataset(run["ramp"], window_px=32)
    per_shot = noisy_response(ramp.focus_nm)
    monkeypatch.setattr(ev, "predict_onnx", lambda _s, w: per_shot[: len(w), None])
    out = run["root"] / "noisy_shots"
    args = ["evaluate", "--model", str(run["model"]), "--data", str(run["ramp"])]
    assert main([*args, "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["scores"]["n"] == 15
    assert report["monotonic_range_nm"] == [-400.0, 200.0]
    assert report["monotonic_rule"] == ev.RULE_SE
    # one averaged window per step has no standard error: any rise counts, and
    # the report says so
    per_step = np.array([-400.0, -200.0, 0.0, 200.0, 205.0])
    monkeypatch.setattr(ev, "predict_onnx", lambda _s, w: per_step[: len(w), None])
    out = run["root"] / "noisy_steps"
    assert main([*args, "--ramp", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["monotonic_range_nm"] == [-400.0, 400.0]
    assert report["monotonic_rule"] == ev.RULE_ANY


@pytest.fixture(scope="module")
def labelled(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A model trained on data whose files say SCENARIO = S4, and a copy of that
    data (same seed, so the same atmospheres and labels) that says S8."""
    from astropy.io import fits

    root = tmp_path_factory.mktemp("labelled")
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    data = write_dataset(root / "s4", cfg, n_batches=6, per_batch=8, seed=5)
    for f in data.glob("*.fits"):
        fits.setval(f, "SCENARIO", value="S4")
    other = root / "s8"
    shutil.copytree(data, other)
    for f in other.glob("*.fits"):
        fits.setval(f, "SCENARIO", value="S8")
    rundir = root / "run"
    args = ["train", "--scenario", "S4", "--data", str(data), "--out", str(rundir), "--epochs"]
    assert main([*args, "1", "--batch-size", "8", "--width", "8", "--threads", "1"]) == 0
    model = root / "model.onnx"
    args = ["export", "--checkpoint", str(rundir / "best.pt"), "--data", str(data)]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(model)]) == 0
    return {"root": root, "data": data, "other": other, "run": rundir, "model": model}


def test_export_refuses_another_scenarios_data_of_the_same_atmospheres(
    labelled: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # same camera, same seed, every test batch: only SCENARIO tells it apart
    out = tmp_path / "m.onnx"
    args = ["export", "--checkpoint", str(labelled["run"] / "best.pt")]
    args += ["--data", str(labelled["other"]), "--valid-range", "-1000", "1000"]
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a S8 data set, but the checkpoint was trained on S4" in err[0]
    assert not out.exists()


def test_evaluate_excludes_the_training_atmospheres_from_another_scenarios_set(
    labelled: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    split = load_checkpoint(labelled["run"] / "best.pt")["info"]["data"][-1]["split"]
    n_test = 8 * len(split["test"])
    out = labelled["root"] / "report_s8"
    args = ["evaluate", "--model", str(labelled["model"]), "--data", str(labelled["other"])]
    assert main([*args, "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["scores"]["n"] == n_test
    assert report["n_excluded_training"] == 48 - n_test
    assert report["n_recorded_test"] == n_test


def test_export_refuses_a_ramp_of_another_camera(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a Nyquist (15.6 mas) ramp for a model of 1/3-Nyquist (46.8 mas) pixels
    cfg = SyntheticConfig(frame_px=36, bin_factor=1, photons=3e4, read_noise_e=5.0)
    ramp = write_ramp(tmp_path / "ramp", cfg, steps_nm=[-400, 0, 400], shots=2, seed=2)
    out = tmp_path / "m.onnx"
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--ramp", str(ramp)]
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("model-export: error: --ramp") and "arcsec/px" in err
    assert len(err.splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == [ramp]


def test_export_of_a_constant_focus_test_split_is_readable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # every label 300 nm: R^2 and slope of the test split are undefined (NaN)
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0, focus_range_nm=(300, 300))
    data = write_dataset(tmp_path / "data", cfg, n_batches=3, per_batch=4, seed=4)
    rundir = tmp_path / "run"
    args = ["train", "--data", str(data), "--out", str(rundir), "--epochs", "1"]
    assert main([*args, "--width", "4", "--threads", "1", "--batch-size", "4"]) == 0
    out = tmp_path / "m.onnx"
    args = ["export", "--checkpoint", str(rundir / "best.pt"), "--data", str(data)]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(out)]) == 0
    meta = read_metadata(ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]))
    assert "test_r2" not in meta.metrics and "test_slope" not in meta.metrics
    assert np.isfinite(meta.metrics["test_rmse_nm"])


def test_evaluate_warns_of_a_camera_the_daemon_would_reject(
    run: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    other = write_dataset(run["root"] / "finer", SyntheticConfig(frame_px=56, bin_factor=2),
                          n_batches=1, per_batch=4, seed=2)  # fmt: skip
    args = ["evaluate", "--model", str(run["model"]), "--data", str(other)]
    assert main([*args, "--out", str(run["root"] / "finer_report")]) == 0
    err = capsys.readouterr().err
    assert "the daemon would reject these frames (pixscale)" in err and "--resample" in err
    assert main([*args, "--resample", "--out", str(run["root"] / "finer_resampled")]) == 0
    assert "would reject" not in capsys.readouterr().err


def test_export_makes_its_output_directory(run: dict[str, Path]) -> None:
    out = run["root"] / "new" / "models" / "m.onnx"
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--data", str(run["data"])]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(out)]) == 0
    assert out.is_file()


def test_train_says_when_the_scenario_label_is_not_the_datas(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from astropy.io import fits

    data = write_dataset(tmp_path / "d", SyntheticConfig(frame_px=36), n_batches=5, per_batch=4,
                         seed=4)  # fmt: skip
    for f in sorted(data.glob("*.fits")):
        fits.setval(f, "SCENARIO", value="S4")
    args = ["train", "--data", str(data), "--epochs", "1", "--batch-size", "8", "--width", "8"]
    assert main([*args, "--threads", "1", "--scenario", "S8", "--out", str(tmp_path / "r8")]) == 0
    said = capsys.readouterr().out
    assert "the data's SCENARIO header says S4" in said
    # a synthetic set has no manifest naming its diversity: the flips are a guess
    assert "has no manifest naming its diversity mode" in said
    args += ["--no-flips"]
    assert main([*args, "--threads", "1", "--scenario", "S4", "--out", str(tmp_path / "r4")]) == 0
    said = capsys.readouterr().out
    assert "SCENARIO header" not in said and "no manifest" not in said
    # without --scenario the files' own SCENARIO labels the model (a K4 set was called S4)
    for f in sorted(data.glob("*.fits")):
        fits.setval(f, "SCENARIO", value="K4")
    # a manifest's camera overrides go into the checkpoint, and so into the metadata
    scenario = {"name": "K4", "camera": {"band": "K", "magnitude": 12.5}}
    manifest = {"format": 1, "kind": "dataset", "seed": 4, "scenario": scenario}
    (data / "dataset.json").write_text(json.dumps(manifest))
    assert main([*args, "--threads", "1", "--out", str(tmp_path / "rk")]) == 0
    assert "SCENARIO header" not in capsys.readouterr().out
    info = load_checkpoint(tmp_path / "rk" / "best.pt")["info"]
    assert info["curriculum"] == ["K4"]
    assert info["data"][-1]["bench"] == {"band": "K", "magnitude": 12.5, "name": "K4", "seed": 4}
    # a run labelled S4 (the old default) resumes without --scenario, still S4
    assert main([*args, "--threads", "1", "--scenario", "S4", "--out", str(tmp_path / "rs")]) == 0
    resumed = [*args, "--threads", "1", "--out", str(tmp_path / "rs"), "--resume"]
    assert main([*resumed[:4], "2", *resumed[5:]]) == 0  # --epochs 2
    assert load_checkpoint(tmp_path / "rs" / "last.pt")["info"]["curriculum"] == ["S4"]
    capsys.readouterr()
    # a validity ramp of another star is said to be one, before its range is measured
    ramp = write_ramp(tmp_path / "ramp", SyntheticConfig(frame_px=36), steps_nm=[-200, 0, 200],
                      shots=2, seed=6)  # fmt: skip
    ramp_manifest = {"format": 1, "kind": "ramp", "ramp": {"camera": {"magnitude": 13.0}}}
    (ramp / "ramp.json").write_text(json.dumps(ramp_manifest))
    argv = ["export", "--checkpoint", str(tmp_path / "rk" / "best.pt"), "--ramp", str(ramp)]
    main([*argv, "--out", str(tmp_path / "rk.onnx")])  # the 1-epoch model may have no range
    assert (
        f"model-export: warning: --ramp {ramp} has magnitude 13.0 (data: magnitude 12.5): the "
        "valid range is measured on frames unlike the model's"
    ) in capsys.readouterr().err


def test_export_refuses_data_that_is_not_the_whole_test_split(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the test metrics stored in the model must be those of its test split:
    # a partial copy, or another camera's set made with the same seed (the
    # same atmospheres), is refused in one line and nothing is written
    split = load_checkpoint(run["run"] / "best.pt")["info"]["data"][-1]["split"]
    partial = tmp_path / "partial"
    shutil.copytree(run["data"], partial)
    dropped = split["test"][0]
    for f in partial.glob(f"batch{dropped:04d}.fits"):
        f.unlink()
    nyquist = write_dataset(
        tmp_path / "nyquist",
        SyntheticConfig(frame_px=36, bin_factor=1, photons=3e4, read_noise_e=5.0),
        n_batches=6,
        per_batch=8,
        seed=5,
    )
    for data, says in (
        (partial, f"holds {len(split['test']) - 1} of the checkpoint's {len(split['test'])}"),
        (nyquist, "arcsec/px: not its test split"),
    ):
        out = tmp_path / f"{data.name}.onnx"
        args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--data", str(data)]
        assert main([*args, "--valid-range", "-1000", "1000", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
        assert not out.exists()


def test_export_without_data_says_the_model_has_no_test_metrics(
    run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "draft.onnx"
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--out", str(out)]
    assert main([*args, "--valid-range", "-1100", "1100"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no --data" in err[0] and "4 synthetic windows" in err[0]
    meta = read_metadata(ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]))
    assert meta.metrics == {}


def test_export_refuses_an_onnx_graph_that_differs_from_torch(
    run: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import model_export.export as ex

    real = ex.predict_onnx

    def off_by_one_percent(sess: object, windows: np.ndarray) -> np.ndarray:
        return real(sess, windows) * 1.01

    monkeypatch.setattr(ex, "predict_onnx", off_by_one_percent)
    out = tmp_path / "wrong.onnx"
    args = ["export", "--checkpoint", str(run["run"] / "best.pt"), "--data", str(run["data"])]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "differs from torch" in err[0], err
    assert not out.exists() and not list(tmp_path.glob(".wrong.onnx*"))
