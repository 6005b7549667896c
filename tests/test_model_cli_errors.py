"""Bad input to ``model-export``: one line naming the flag, exit 2, nothing left, no long work.

Every refusal must come before data loading, training, export or simulation:
the ``no_long_work`` fixture replaces those entry points by a function that
fails the test, so a check made too late shows as an error here, whatever
the machine's speed.
"""

from __future__ import annotations

import importlib
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from conftest import TinyModel

from model_export.cli import main
from model_export.synthetic import SyntheticConfig, write_dataset

PREFIX = "model-export: error: "


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny labelled data set: 3 batches (the fewest a split takes) of 4 exposures."""
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    root = tmp_path_factory.mktemp("cli-errors")
    return write_dataset(root / "data", cfg, n_batches=3, per_batch=4, seed=5)


@pytest.fixture(scope="module")
def run_dir(data: Path) -> Path:
    """A finished one-epoch run of a width-4 network (``best.pt``, ``last.pt``)."""
    out = data.parent / "run"
    args = ["train", "--data", str(data), "--out", str(out), "--epochs", "1"]
    assert main([*args, "--batch-size", "4", "--width", "4", "--threads", "1"]) == 0
    return out


def _boom(*_args: Any, **_kwargs: Any) -> None:
    raise AssertionError("long work started before the bad input was refused")


@pytest.fixture()
def no_long_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Data loading, export and simulation fail the test if reached."""
    targets = (
        "model_export.data.load_dataset",
        "model_export.stage.load_dataset",
        "model_export.evaluate.load_dataset",
        "model_export.valid_range.load_dataset",
        "model_export.export.export_onnx",
        "model_export.export.write_onnx",
        "sim_bench.ramp_writer.ramp_plan",
        "sim_bench.ramp_writer.generate_ramp",
        "sim_bench.dataset.generate_dataset",
    )
    # Import every module first: one imported while model_export.data is
    # patched would bind the fake for good (`from ... import load_dataset`).
    for target in targets:
        importlib.import_module(target.rsplit(".", 1)[0])
    for target in targets:
        monkeypatch.setattr(target, _boom)


def _tree(root: Path) -> set[tuple[str, int]]:
    """Every path under ``root`` with its size: what a refused run must not change."""
    return {(str(p), p.stat().st_size if p.is_file() else -1) for p in root.rglob("*")}


def refused(argv: list[str], flag: str, where: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``argv``; assert exit 2, one stderr line naming ``flag``, ``where`` unchanged."""
    before = _tree(where)
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and err.count("\n") == 1, err
    line = lines[0]
    assert line.startswith(PREFIX), line
    # the flag itself, not a longer one (--faint is not --faint-mag) nor a field name
    assert re.search(re.escape(flag) + r"(?![\w-])", line), (flag, line)
    assert _tree(where) == before, "a refused run created or changed files"
    return line


# ---------------------------------------------------------------- checkpoints


def _bad_checkpoints(root: Path, run_dir: Path) -> dict[str, Path]:
    """Files that are not usable checkpoints, by kind."""
    root.mkdir(exist_ok=True)
    (root / "empty.pt").write_bytes(b"")
    (root / "text.pt").write_text("hello\n")
    (root / "json.pt").write_text(json.dumps({"model": 1}))
    torch.save({"a": 1}, root / "nokeys.pt")
    torch.save(torch.zeros(2), root / "tensor.pt")
    good = torch.load(run_dir / "best.pt", weights_only=True)
    no_window = {**good, "info": {k: v for k, v in good["info"].items() if k != "window_px"}}
    torch.save(no_window, root / "noinfo.pt")
    # the weights of a width-4 network under a width-8 configuration
    torch.save({**good, "resnet_config": {**good["resnet_config"], "width": 8}}, root / "wide.pt")
    return {p.stem: p for p in sorted(root.iterdir())}


BAD_CHECKPOINTS = ("empty", "text", "json", "nokeys", "tensor", "noinfo", "wide")


@pytest.mark.parametrize("kind", BAD_CHECKPOINTS)
def test_export_refuses_an_unreadable_checkpoint(
    kind: str,
    run_dir: Path,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    ck = _bad_checkpoints(tmp_path / "ck", run_dir)[kind]
    argv = ["export", "--checkpoint", str(ck), "--data", str(data)]
    argv += ["--valid-range", "-1000", "1000", "--out", str(tmp_path / "m.onnx")]
    line = refused(argv, "--checkpoint", tmp_path, capsys)
    assert ck.name in line


@pytest.mark.parametrize("kind", BAD_CHECKPOINTS)
def test_train_refuses_an_unreadable_init_before_loading_data(
    kind: str,
    run_dir: Path,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    ck = _bad_checkpoints(tmp_path / "ck", run_dir)[kind]
    argv = ["train", "--data", str(data), "--init", str(ck), "--out", str(tmp_path / "r")]
    line = refused(argv, "--init", tmp_path, capsys)
    assert ck.name in line


def test_train_refuses_an_unreadable_last_checkpoint_on_resume(
    run_dir: Path,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "r"
    out.mkdir()
    (out / "last.pt").write_text("not a checkpoint\n")
    argv = ["train", "--data", str(data), "--out", str(out), "--resume"]
    assert "last.pt" in refused(argv, "--resume", tmp_path, capsys)


# --------------------------------------------------------------------- export


# a missing parent is no longer refused: export makes it (test_model_end_to_end)
@pytest.mark.parametrize("kind", ["proc", "directory", "parent is a file", "suffix"])
def test_export_refuses_an_unwritable_out_before_work(
    kind: str,
    run_dir: Path,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "dir.onnx").mkdir()
    (tmp_path / "file").write_text("x")
    out = {
        "proc": Path("/proc/x.onnx"),
        "directory": tmp_path / "dir.onnx",
        "parent is a file": tmp_path / "file" / "m.onnx",
        "suffix": tmp_path / "m.txt",
    }[kind]
    argv = ["export", "--checkpoint", str(run_dir / "best.pt"), "--data", str(data)]
    argv += ["--valid-range", "-1000", "1000", "--out", str(out)]
    line = refused(argv, "--out", tmp_path, capsys)
    assert str(out) in line
    assert not Path("/proc/x.onnx").exists()


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--pixscale", "nan"),
        ("--pixscale", "inf"),
        ("--pixscale", "-1"),
        ("--window", "0"),
        ("--window", "-5"),
        ("--window", "100000"),
        ("--width", "0"),
        ("--band", "Q"),
        ("--seed", "-1"),
    ],
)
def test_export_untrained_names_the_bad_flag(
    flag: str, value: str, tmp_path: Path, no_long_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["export", "--untrained", "--valid-range", "-1000", "1000"]
    argv += ["--out", str(tmp_path / "u.onnx"), flag, value]
    refused(argv, flag, tmp_path, capsys)


@pytest.mark.parametrize(
    "lo_hi", [("0", "inf"), ("nan", "1"), ("-1000", "1e400"), ("5", "-5"), ("200", "300")]
)
def test_export_refuses_a_non_finite_or_empty_valid_range(
    lo_hi: tuple[str, str],
    run_dir: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["export", "--checkpoint", str(run_dir / "best.pt"), "--valid-range", *lo_hi]
    refused([*argv, "--out", str(tmp_path / "m.onnx")], "--valid-range", tmp_path, capsys)


def test_export_refuses_a_missing_ramp_before_loading_the_checkpoint(
    tmp_path: Path, no_long_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    # the checkpoint is not even a file: the ramp is checked first, in the flags
    (tmp_path / "ck.pt").write_text("x")
    argv = ["export", "--checkpoint", str(tmp_path / "ck.pt"), "--ramp", str(tmp_path / "no")]
    refused([*argv, "--out", str(tmp_path / "m.onnx")], "--ramp", tmp_path, capsys)


# ---------------------------------------------------------------------- train

TRAIN_BAD = [
    ("--window", "-3"),
    ("--window", "0"),
    ("--window", "4"),
    ("--extra-noise", "nan"),
    ("--extra-noise", "inf"),
    ("--extra-noise", "-1"),
    ("--lr", "inf"),
    ("--lr", "0"),
    ("--dropout", "nan"),
    ("--dropout", "1"),
    ("--batch-size", "1"),
    ("--epochs", "0"),
    ("--threads", "0"),
    ("--width", "2"),
    ("--stem-stride", "3"),
    ("--stem-stride", "0"),
    ("--shift-px", "5"),
    ("--shift-px", "nan"),
    ("--int-shift-px", "50"),
    ("--faint", "2"),
    ("--faint", "nan"),
    ("--faint-mag", "9"),
    ("--seed", "-1"),
    ("--split-seed", "-1"),
]


@pytest.mark.parametrize(("flag", "value"), TRAIN_BAD)
def test_train_names_the_bad_flag_before_loading_data(
    flag: str,
    value: str,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["train", "--data", str(data), "--out", str(tmp_path / "r"), flag, value]
    line = refused(argv, flag, tmp_path, capsys)
    # pydantic's field names never reach the user
    for field in ("batch_size", "shift_px", "int_shift_px", "faint_probability", "faint_max_mag"):
        assert field not in line


@pytest.mark.parametrize("kind", ["proc", "file", "under a file", "existing run"])
def test_train_refuses_a_bad_out_before_loading_data(
    kind: str,
    run_dir: Path,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "file").write_text("x")
    out = {
        "proc": Path("/proc/x"),
        "file": tmp_path / "file",
        "under a file": tmp_path / "file" / "run",
        "existing run": run_dir,
    }[kind]
    before = _tree(run_dir)
    line = refused(["train", "--data", str(data), "--out", str(out)], "--out", tmp_path, capsys)
    assert str(out) in line
    assert _tree(run_dir) == before
    assert not Path("/proc/x").exists()


def test_train_resume_refuses_another_network(
    run_dir: Path, data: Path, no_long_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--data", str(data), "--out", str(run_dir), "--resume", "--width", "8"]
    line = refused(argv, "--resume", run_dir, capsys)
    assert "--width 4" in line


def test_train_resume_refuses_another_stem_stride(
    run_dir: Path, data: Path, no_long_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--data", str(data), "--out", str(run_dir), "--resume", "--width", "4"]
    line = refused([*argv, "--stem-stride", "1"], "--resume", run_dir, capsys)
    assert "--stem-stride 2" in line


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--split-seed", "3"], "--split-seed 0"),
        (["--seed", "4"], "--seed 0"),
        (["--lr", "0.01"], "--lr 0.003"),
        (["--batch-size", "8"], "--batch-size 4"),
        (["--loss", "mse"], "--loss huber"),
        (["--no-flips"], "--no-flips False"),
        (["--faint", "0.2"], "--faint 0.5"),
    ],
)
def test_train_resume_refuses_another_split_or_recipe(
    flags: list[str],
    named: str,
    run_dir: Path,
    data: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # another --split-seed would move batches trained or selected on into the test split
    argv = ["train", "--data", str(data), "--out", str(run_dir), "--resume", "--width", "4"]
    argv += ["--batch-size", "4", *flags]
    line = refused(argv, "--resume", run_dir, capsys)
    assert named in line


def test_train_resume_refuses_another_head(
    run_dir: Path, data: Path, no_long_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--data", str(data), "--out", str(run_dir), "--resume", "--width", "4"]
    line = refused([*argv, "--batch-size", "4", "--head", "bins"], "--resume", run_dir, capsys)
    assert "--head regression, not bins" in line


def test_train_resumes_a_run_from_before_the_bins_head(
    run_dir: Path, data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a last.pt whose network configuration predates the head fields
    old = tmp_path / "old"
    old.mkdir()
    ckpt = torch.load(run_dir / "last.pt", weights_only=True)
    for field in ("head", "n_bins", "bins_range_nm"):
        del ckpt["resnet_config"][field]
    torch.save(ckpt, old / "last.pt")
    torch.save(ckpt, old / "best.pt")
    argv = ["train", "--data", str(data), "--out", str(old), "--resume", "--width", "4"]
    assert main([*argv, "--batch-size", "4", "--epochs", "2", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "resuming" in out and "epoch 2/2" in out


@pytest.mark.parametrize(("flags", "named"), [(["--window", "24"], "window_px 32, not 24")])
def test_train_resume_refuses_another_window_once_the_data_are_read(
    flags: list[str], named: str, run_dir: Path, data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--data", str(data), "--out", str(run_dir), "--resume", "--width", "4"]
    line = refused([*argv, "--batch-size", "4", *flags], "--resume", run_dir, capsys)
    assert named in line


# ------------------------------------------------------------------- evaluate


def _renamed_input(model: TinyModel, path: Path) -> Path:
    """The tiny model with its graph input called 'x' (the metadata still says 'window')."""
    import onnx

    proto = onnx.load(str(model.path))
    proto.graph.input[0].name = "x"
    for node in proto.graph.node:
        node.input[:] = ["x" if name == "window" else name for name in node.input]
    onnx.save(proto, str(path))
    return path


@pytest.mark.parametrize("kind", ["empty", "text", "input name"])
def test_evaluate_refuses_a_bad_model_before_loading_data(
    kind: str,
    tiny_model: TinyModel,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    models = tmp_path / "models"
    models.mkdir()
    model = models / f"{kind.replace(' ', '_')}.onnx"
    if kind == "empty":
        model.write_bytes(b"")
    elif kind == "text":
        model.write_text("not a model\n")
    else:
        _renamed_input(tiny_model, model)
    argv = ["evaluate", "--model", str(model), "--data", str(data)]
    line = refused([*argv, "--out", str(tmp_path / "rep")], "--model", tmp_path, capsys)
    assert model.name in line and "--data" not in line


@pytest.mark.parametrize("kind", ["proc", "file", "under a file"])
def test_evaluate_refuses_a_bad_out_before_loading_data(
    kind: str,
    tiny_model: TinyModel,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "file").write_text("x")
    out = {
        "proc": Path("/proc/x"),
        "file": tmp_path / "file",
        "under a file": tmp_path / "file" / "rep",
    }[kind]
    argv = ["evaluate", "--model", str(tiny_model.path), "--data", str(data), "--out", str(out)]
    assert str(out) in refused(argv, "--out", tmp_path, capsys)
    assert not Path("/proc/x").exists()


@pytest.mark.parametrize("label", ["../../etc/x", "a/b", "..", ".", "", "/abs", "x" * 300])
def test_evaluate_refuses_a_label_that_is_not_a_file_name(
    label: str,
    tiny_model: TinyModel,
    data: Path,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["evaluate", "--model", str(tiny_model.path), "--data", str(data)]
    argv += ["--out", str(tmp_path / "rep"), "--label", label]
    refused(argv, "--label", tmp_path, capsys)


# ----------------------------------------------------------- valid-ramp, k-data


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--step-nm", "1e-9"),
        ("--step-nm", "1e-320"),
        ("--step-nm", "0"),
        ("--step-nm", "nan"),
        ("--stop-nm", "inf"),
        ("--start-nm", "nan"),
        ("--stop-nm", "1e400"),
        ("--scenario", "S9"),
    ],
)
def test_valid_ramp_names_the_bad_flag_before_simulating(
    flag: str, value: str, tmp_path: Path, no_long_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    line = refused(
        ["valid-ramp", "--out", str(tmp_path / "vr"), flag, value], flag, tmp_path, capsys
    )
    if value == "1e-9":
        assert "10,000" in line  # the cap is in the message


def test_valid_ramp_help_states_the_step_cap(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["valid-ramp", "--help"])
    assert info.value.code == 0
    assert "at most 10,000 steps" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("value", ["-3", "nan", "inf", "-inf"])
def test_k_data_refuses_a_bad_magnitude_like_sim_bench(
    value: str, tmp_path: Path, no_long_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["k-data", f"--magnitude={value}", "--out", str(tmp_path / "kd")]
    assert ">= 0" in refused(argv, "--magnitude", tmp_path, capsys)


@pytest.mark.parametrize(
    ("flags", "flag"),
    [
        (["--sampling", "0"], "--sampling"),
        (["--sodium-range-km", "92", "88"], "--sodium-range-km"),
        (["--diversity-range-nm", "230", "130"], "--diversity-range-nm"),
    ],
)
def test_k_data_refuses_generates_bad_overrides(
    flags: list[str],
    flag: str,
    tmp_path: Path,
    no_long_work: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Retraining audit 2026-12-25: a K bench at another pixel scale could not be simulated."""
    refused(["k-data", *flags, "--out", str(tmp_path / "kd")], flag, tmp_path, capsys)


def test_k_data_writes_generates_overrides_on_the_k_camera(tmp_path: Path) -> None:
    out = tmp_path / "kd"
    argv = ["k-data", "--out", str(out), "--exposures", "4", "--workers", "1", "--quiet"]
    argv += ["--sampling", "1/2", "--magnitude", "12.5", "--diversity-range-nm", "150", "250"]
    assert main(argv) == 0
    camera = json.loads((out / "dataset.json").read_text())["scenario"]["camera"]
    assert camera["band"] == "K" and camera["sampling_nyquist"] == 0.5
    assert camera["magnitude"] == 12.5
    from service.fitsread import read_frame_file

    first = read_frame_file(sorted(out.glob("batch_*.fits"))[0])
    # half Nyquist in K: 2 * lambda / (2 D), 41 mas; the 41 px frame holds 1.5 arcsec
    assert first.header.pixscale_arcsec == pytest.approx(2 * 2.179e-6 / (2 * 10.949) * 206265, 1e-3)
    assert first.header.band == "K" and first.header.mag == 12.5
    assert 150.0 <= float(first.table["DIVERSNM"][0]) <= 250.0


# --------------------------------------------------------- interrupted writes


def _interrupt_on(monkeypatch: pytest.MonkeyPatch, target: Any, name: str, call: int) -> None:
    """Make call ``call`` of ``target.name`` write half its file, then raise KeyboardInterrupt."""
    real = getattr(target, name)
    calls = {"n": 0}

    def fake(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] < call:
            return real(*args, **kwargs)
        dest = Path(args[1]) if target is torch else Path(args[0])
        with open(dest, "wb") as f:
            f.write(b"trunc")
        raise KeyboardInterrupt

    monkeypatch.setattr(target, name, fake)


@pytest.fixture()
def train_argv(data: Path, tmp_path: Path) -> Iterator[list[str]]:
    """A two-epoch tiny run into ``tmp_path/r``."""
    out = tmp_path / "r"
    argv = ["train", "--data", str(data), "--out", str(out), "--epochs", "2"]
    yield [*argv, "--batch-size", "4", "--width", "4", "--threads", "1"]


def test_an_interrupted_checkpoint_save_leaves_no_temp_file(
    train_argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "r"
    out.mkdir()
    (out / ".best.pt.x7k2q9.tmp").write_bytes(b"left by a SIGKILL")  # removed at the start
    # epoch 1 saves best then last; the third save (epoch 2) is interrupted
    _interrupt_on(monkeypatch, torch, "save", call=3)
    assert main(train_argv) == 130
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "history.json", "last.pt"]
    monkeypatch.undo()
    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert ckpt["epoch"] == 1  # the previous complete checkpoint, resumable
    assert len(json.loads((out / "history.json").read_text())) == 1


def test_an_interrupted_history_write_keeps_the_previous_history(
    train_argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "r"
    # Path.write_text writes history.json (directly or via a temporary file):
    # the second call, after epoch 2, is interrupted halfway
    _interrupt_on(monkeypatch, Path, "write_text", call=2)
    assert main(train_argv) == 130
    monkeypatch.undo()
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "history.json", "last.pt"]
    assert len(json.loads((out / "history.json").read_text())) == 1


def test_the_label_without_scenario_is_the_object_files(tmp_path: Path) -> None:
    """Mutation round 2026-12-25: a background's SCENARIO, sorted first, must not label it."""
    import numpy as np

    from model_export.commands.train import _recorded_scenario
    from service.fitsfiles import FileHeader
    from service.fitswrite import write_frame_file

    def header(kind: str, scenario: str | None) -> FileHeader:
        extra = {} if scenario is None else {"SCENARIO": scenario}
        return FileHeader(
            imagetyp=kind, exptime_s=0.01, band="K", pixscale_arcsec=0.05, extra=extra
        )

    frames = np.ones((1, 8, 8), np.float32)
    assert _recorded_scenario(tmp_path) is None  # no files
    write_frame_file(tmp_path / "00_bg.fits", frames, header("SKY", "BG"))
    assert _recorded_scenario(tmp_path) is None  # backgrounds only
    write_frame_file(tmp_path / "o.fits", frames, header("OBJECT", "K4"))
    assert _recorded_scenario(tmp_path) == "K4"
