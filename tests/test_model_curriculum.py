"""The S1 > S2 > S3 > S4 curriculum through the CLI, on tiny synthetic data sets."""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort
import pytest
import torch

from model_export.checkpoint import load_checkpoint
from model_export.cli import main
from model_export.synthetic import SyntheticConfig, write_dataset
from service.model_meta import read_metadata

# the paper's stages: Nyquist then 1/3 Nyquist, noiseless then noisy
STAGES = {
    "S1": SyntheticConfig(frame_px=32, bin_factor=1),
    "S2": SyntheticConfig(frame_px=32, bin_factor=1, photons=3e4, read_noise_e=5.0),
    "S3": SyntheticConfig(frame_px=32, bin_factor=3),
    "S4": SyntheticConfig(frame_px=32, bin_factor=3, photons=3e4, read_noise_e=5.0),
}


@pytest.fixture(scope="module")
def curriculum(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("curriculum")
    for i, (name, cfg) in enumerate(STAGES.items()):
        write_dataset(root / "data" / name, cfg, n_batches=5, per_batch=6, seed=20 + i)
    args = ["train", "--curriculum", "S1,S2,S3,S4", "--data-root", str(root / "data")]
    args += ["--out", str(root / "run"), "--epochs", "1", "--batch-size", "8", "--width", "8"]
    args += ["--window", "24", "--threads", "1"]
    assert main(args) == 0
    return root


def test_each_stage_starts_from_the_previous_stage(curriculum: Path) -> None:
    run = curriculum / "run"
    names = list(STAGES)
    for k, name in enumerate(names):
        ckpt = load_checkpoint(run / name / "best.pt")
        info = ckpt["info"]
        assert info["curriculum"] == names[: k + 1]
        assert [e["scenario"] for e in info["data"]] == names[: k + 1]
        want_init = str(run / names[k - 1] / "best.pt") if k else ""
        assert info["init"] == want_init
        # every stage keeps its own batch split, so evaluation can exclude them all
        assert all(e["train_keys"] and e["val_keys"] for e in info["data"])
    # the S1 stage's weights changed in the S2 stage: training went on from them
    s1 = load_checkpoint(run / "S1" / "best.pt")["model"]
    s2 = load_checkpoint(run / "S2" / "best.pt")["model"]
    assert s1.keys() == s2.keys()
    assert any(not torch.equal(s1[k], s2[k]) for k in s1 if s1[k].is_floating_point())


def test_the_exported_curriculum_model_names_its_stages(curriculum: Path) -> None:
    out = curriculum / "curriculum.onnx"
    args = ["export", "--checkpoint", str(curriculum / "run" / "S4" / "best.pt")]
    args += ["--valid-range", "-1000", "1000", "--out", str(out)]
    assert main(args) == 0
    meta = read_metadata(ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]))
    assert meta.scenario == "S1>S2>S3>S4"
    assert meta.name == "focus-S1>S2>S3>S4-resnet18"
    assert meta.recipe["curriculum"] == ["S1", "S2", "S3", "S4"]
    assert [e["scenario"] for e in meta.recipe["data"]] == ["S1", "S2", "S3", "S4"]
    assert meta.input_shape == (24, 24)


def test_a_missing_stage_directory_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "S1").mkdir()
    args = ["train", "--curriculum", "S1,S2", "--data-root", str(tmp_path)]
    assert main([*args, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "S2" in err[0]


def test_stages_that_share_atmospheres_keep_their_splits(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Both stages' data made with one seed: their batches 0-4 are the same
    # atmospheres and labels (the keys), and the S4 stage has 3 more. Split
    # afresh, S4's test batches could be ones the S1 stage trained on.
    root = tmp_path / "data"
    write_dataset(root / "S1", STAGES["S1"], n_batches=5, per_batch=4, seed=31)
    write_dataset(root / "S4", STAGES["S4"], n_batches=8, per_batch=4, seed=31)
    args = ["train", "--curriculum", "S1,S4", "--data-root", str(root)]
    args += ["--out", str(tmp_path / "run"), "--epochs", "1", "--batch-size", "8", "--width", "8"]
    args += ["--window", "24", "--threads", "1"]
    assert main(args) == 0
    assert "5 of its batches hold atmospheres an earlier stage already split" in (
        capsys.readouterr().out
    )
    s1, s4 = load_checkpoint(tmp_path / "run" / "S4" / "best.pt")["info"]["data"]

    def keys(entry: dict[str, list[list[int]]], *roles: str) -> set[tuple[int, ...]]:
        return {tuple(k) for r in roles for k in entry[f"{r}_keys"]}

    assert keys(s1, "train", "val", "test") <= keys(s4, "train", "val", "test")
    assert not keys(s4, "test") & keys(s1, "train", "val")
    assert keys(s1, "test") <= keys(s4, "test")
    assert keys(s1, "train") <= keys(s4, "train") and keys(s1, "val") <= keys(s4, "val")
    # and evaluation excludes the stages' training batches from any data set
    # holding them, here the S1 set scored with the final model
    out = tmp_path / "m.onnx"
    exported = ["export", "--checkpoint", str(tmp_path / "run" / "S4" / "best.pt")]
    assert main([*exported, "--valid-range", "-1000", "1000", "--out", str(out)]) == 0
    rep = tmp_path / "rep"
    evaluated = ["evaluate", "--model", str(out), "--data", str(root / "S1"), "--out", str(rep)]
    assert main(evaluated) == 0
    n_s1_trained = 4 * len(keys(s1, "train", "val"))
    assert f"excluded {n_s1_trained} training/validation exposures" in capsys.readouterr().out
