"""The bins head: two-hot targets, the expectation, its loss and its CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from model_export.binned import bin_centres, moments, two_hot, two_hot_cross_entropy
from model_export.checkpoint import load_checkpoint, model_from_checkpoint
from model_export.cli import main
from model_export.data import load_dataset
from model_export.metrics import SPREAD_LIMITS_NM, spread_cuts
from model_export.resnet import ResNetConfig, resnet18_focus
from model_export.synthetic import SyntheticConfig, write_dataset
from model_export.train import loss_problem
from service.model_meta import read_metadata

CENTRES = bin_centres(-1.6, 1.6, 65)


def test_two_hot_is_a_distribution_whose_mean_is_the_label() -> None:
    values = torch.tensor([-1.6, -1.234, -0.05, 0.0, 0.013, 0.77, 1.6])
    probs = two_hot(values, CENTRES)
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(7))
    assert (probs >= 0).all()
    torch.testing.assert_close(probs @ CENTRES, values)
    # at most two neighbouring bins carry weight
    for row in probs:
        nonzero = torch.nonzero(row > 0).ravel()
        assert len(nonzero) <= 2 and (len(nonzero) < 2 or nonzero[1] - nonzero[0] == 1)


def test_two_hot_clips_labels_beyond_the_range() -> None:
    probs = two_hot(torch.tensor([-5.0, 5.0]), CENTRES)
    torch.testing.assert_close(probs @ CENTRES, torch.tensor([-1.6, 1.6]))


def test_expectation_of_a_peaked_and_of_a_bimodal_softmax() -> None:
    logits = torch.full((2, 65), -50.0)
    logits[0, 40] = 50.0  # all the mass on one bin
    logits[1, 10] = logits[1, 54] = 50.0  # half on -f, half on +f: the posterior mean 0
    mean = moments(logits, CENTRES)[:, :1]
    assert mean.shape == (2, 1)
    torch.testing.assert_close(mean[:, 0], torch.tensor([float(CENTRES[40]), 0.0]))


def test_spread_is_the_standard_deviation_of_the_bins() -> None:
    logits = torch.full((3, 65), -50.0)
    logits[0, 40] = 50.0  # one bin: no spread
    logits[1, 10] = logits[1, 54] = 50.0  # two bins 44 apart, equal weight: sd 22 bins
    logits[2] = 0.0  # uniform over 65 bins: sd = step * sqrt((65^2 - 1) / 12)
    step = float(CENTRES[1] - CENTRES[0])
    want = torch.tensor([0.0, 22 * step, step * np.sqrt((65**2 - 1) / 12)], dtype=torch.float32)
    torch.testing.assert_close(moments(logits, CENTRES)[:, 1], want, atol=1e-4, rtol=1e-4)


def test_cross_entropy_is_least_at_the_two_hot_target() -> None:
    values = torch.tensor([0.31, -0.9])
    best = torch.log(two_hot(values, CENTRES).clamp(min=1e-12))
    at_target = two_hot_cross_entropy(best, values, CENTRES)
    wrong_sign = two_hot_cross_entropy(best.flip(dims=(1,)), values, CENTRES)
    # the minimum is the two-hot target's entropy, at most log 2
    assert float(at_target) <= np.log(2) + 1e-6
    assert float(wrong_sign) > float(at_target) + 10


def test_bin_centres_refuse_a_bad_range() -> None:
    with pytest.raises(ValueError, match="increase"):
        bin_centres(1.0, -1.0, 10)
    with pytest.raises(ValueError, match="2 bins"):
        bin_centres(-1.0, 1.0, 1)


def test_bins_model_output_is_bounded_and_brightness_invariant() -> None:
    torch.manual_seed(0)
    cfg = ResNetConfig(width=8, head="bins", n_bins=33, bins_range_nm=(-800.0, 1200.0))
    model = resnet18_focus(cfg).eval()
    x = torch.rand(6, 1, 32, 32) * 100.0
    with torch.no_grad():
        a, b = model(x), model(37.0 * x)
        logits = model.head_output(x)
    assert a.shape == (6, 2) and logits.shape == (6, 33)
    assert (a[:, 0] >= -800.0).all() and (a[:, 0] <= 1200.0).all()
    # the spread is at most half the range (all the mass split between the two ends)
    assert (a[:, 1] >= 0).all() and (a[:, 1] <= 1000.0 + 1e-3).all()
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-2)


def test_bins_head_config_refuses_two_outputs_and_a_bad_range() -> None:
    with pytest.raises(ValueError, match="focus only"):
        ResNetConfig(head="bins", n_outputs=2)
    with pytest.raises(ValueError, match="increase"):
        ResNetConfig(head="bins", bins_range_nm=(500.0, -500.0))


def test_each_head_takes_only_its_losses() -> None:
    assert loss_problem("bins", "cross-entropy") is None
    assert loss_problem("regression", "huber") is None
    assert loss_problem("bins", "mse") is not None
    assert loss_problem("regression", "cross-entropy") is not None


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    root = tmp_path_factory.mktemp("bins")
    return write_dataset(root / "data", cfg, n_batches=6, per_batch=8, seed=5)


@pytest.fixture(scope="module")
def bins_run(data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bins-run")
    rundir, model_path = root / "run", root / "bins.onnx"
    args = ["train", "--data", str(data), "--out", str(rundir), "--head", "bins"]
    args += ["--bins", "41", "--epochs", "2", "--batch-size", "8", "--width", "8"]
    assert main([*args, "--threads", "1"]) == 0
    args = ["export", "--checkpoint", str(rundir / "best.pt"), "--data", str(data)]
    assert main([*args, "--valid-range", "-1000", "1000", "--out", str(model_path)]) == 0
    return {"root": root, "run": rundir, "model": model_path}


def test_bins_head_trains_exports_and_matches_onnxruntime(
    bins_run: dict[str, Path], data: Path
) -> None:
    ckpt = load_checkpoint(bins_run["run"] / "best.pt")
    assert ckpt["train_config"]["loss"] == "cross-entropy"
    assert ckpt["resnet_config"]["head"] == "bins"
    sess = ort.InferenceSession(str(bins_run["model"]), providers=["CPUExecutionProvider"])
    meta = read_metadata(sess)
    assert meta.recipe["resnet"]["n_bins"] == 41
    assert "41-bin head" in meta.recipe["architecture"]
    ds = load_dataset(data, window_px=32)
    with torch.no_grad():
        ref = model_from_checkpoint(ckpt)(torch.from_numpy(ds.windows)).numpy()
    got = sess.run(None, {meta.input_name: ds.windows})[0]
    assert got.shape == (len(ds.windows), 2)
    assert meta.outputs == ("focus_nm", "focus_sd_nm")
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())


def test_evaluate_scores_the_frames_a_spread_limit_keeps(
    bins_run: dict[str, Path], data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = bins_run["root"] / "report"
    argv = ["evaluate", "--model", str(bins_run["model"]), "--data", str(data), "--out", str(out)]
    assert main(argv) == 0
    assert "spread < 200 nm:" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    cuts = report["spread_cuts"]
    assert [c["max_spread_nm"] for c in cuts] == list(SPREAD_LIMITS_NM)
    saved = np.load(out / "predictions.npz")
    sd, t, p = saved["spread_nm"], saved["true_nm"], saved["pred_nm"]
    assert sd.shape == t.shape and (sd >= 0).all()
    for cut in cuts:  # each cut is the frames below its limit, scored
        keep = sd < cut["max_spread_nm"]
        assert cut["kept_fraction"] == pytest.approx(keep.mean())
        if keep.any():
            rmse = float(np.sqrt(np.mean((p[keep] - t[keep]) ** 2)))
            assert cut["kept_scores"]["rmse_nm"] == pytest.approx(rmse)
    assert (out / "eval_data_spread.png").stat().st_size > 0
    # the report lists its spread plot, so a rerun into the same --out keeps all three
    assert report["plots"] == [f"eval_data_{k}.png" for k in ("prediction", "residuals", "spread")]
    assert main(argv) == 0
    assert all((out / name).is_file() for name in report["plots"])


def test_a_resampled_spread_is_converted_to_the_data_band_once(
    bins_run: dict[str, Path], data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Focus and spread are both model nm: one focus_scale each (the spread had two)."""
    import dataclasses

    import model_export.evaluate as ev_mod

    plain, _, _ = ev_mod.evaluate(bins_run["model"], data, threads=1)
    real_load = ev_mod.load_dataset

    def rebinned(*args: object, **kwargs: object) -> object:
        return dataclasses.replace(real_load(*args, **kwargs), focus_scale=1.5)  # type: ignore[arg-type]

    monkeypatch.setattr(ev_mod, "load_dataset", rebinned)
    scaled, _, _ = ev_mod.evaluate(bins_run["model"], data, threads=1)
    assert plain.spread_nm is not None and scaled.spread_nm is not None
    np.testing.assert_allclose(scaled.pred_nm, 1.5 * plain.pred_nm, rtol=1e-6)
    np.testing.assert_allclose(scaled.spread_nm, 1.5 * plain.spread_nm, rtol=1e-6)


def test_spread_cuts_on_known_values() -> None:
    t = np.array([0.0, 100.0, 200.0, -300.0])
    p = t + np.array([5.0, -5.0, 300.0, 10.0])
    cuts = spread_cuts(t, p, np.array([10.0, 40.0, 500.0, 60.0]), (50.0, 100.0, 1000.0))
    assert [c.kept_fraction for c in cuts] == [0.5, 0.75, 1.0]
    first = cuts[0].kept_scores
    assert first is not None and first.rmse_nm == pytest.approx(5.0)
    last = cuts[2].kept_scores
    assert last is not None and last.gross_error_fraction == pytest.approx(0.25)
    none = spread_cuts(t, p, np.full(4, 999.0), (50.0,))[0]
    assert none.kept_fraction == 0.0 and none.kept_scores is None
    with pytest.raises(ValueError, match="spread has 3 values for 4"):
        spread_cuts(t, p, np.ones(3))


@pytest.mark.parametrize(
    ("extra", "flag"),
    [
        (["--head", "bins", "--loss", "huber"], "--loss"),
        (["--loss", "cross-entropy"], "--loss"),
        (["--head", "bins", "--outputs", "2"], "--outputs"),
        (["--head", "bins", "--bins-range-nm", "500", "-500"], "--bins-range-nm"),
        (["--head", "bins", "--bins-range-nm", "nan", "500"], "--bins-range-nm"),
        (["--head", "bins", "--bins", "1"], "--bins"),
    ],
)
def test_train_refuses_what_the_head_cannot_take(
    extra: list[str], flag: str, data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main(["train", "--data", str(data), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0], err
    assert not out.exists()


def test_train_refuses_labels_beyond_the_bins(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    args = ["train", "--data", str(data), "--out", str(out), "--head", "bins"]
    assert main([*args, "--bins-range-nm", "-10", "10", "--epochs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--bins-range-nm" in err[0] and "labels span" in err[0], err
    assert not (out / "last.pt").exists()


def test_init_keeps_the_checkpoint_head_and_its_loss(
    bins_run: dict[str, Path], data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    init = bins_run["run"] / "best.pt"
    base = ["train", "--data", str(data), "--init", str(init), "--width", "8", "--threads", "1"]
    # without --head or --loss, a bins network goes on with cross-entropy
    out = tmp_path / "fine-tune"
    assert main([*base, "--out", str(out), "--epochs", "1", "--batch-size", "8"]) == 0
    assert load_checkpoint(out / "best.pt")["train_config"]["loss"] == "cross-entropy"
    capsys.readouterr()
    for extra, flag in ((["--head", "regression"], "--head"), (["--loss", "huber"], "--loss")):
        refused_out = tmp_path / f"refused{flag}"
        assert main([*base, "--out", str(refused_out), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and flag in err[0], err
        assert not refused_out.exists()
