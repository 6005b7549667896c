"""Fixes from the style review of model_export: validated configs, typed plans, no global state."""

from __future__ import annotations

import argparse
import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from model_export.augment import AugmentConfig, augment
from model_export.checkpoint import load_checkpoint
from model_export.commands import train as train_cmd
from model_export.data import SplitConfig
from model_export.metadata import metadata_from_checkpoint
from model_export.metrics import score
from model_export.resnet import ResNetConfig
from model_export.stage import EXTRA_NOISE_FRACTION, TrainingPlan, run_stage
from model_export.synthetic import H_WAVELENGTH_M, SyntheticConfig, write_dataset
from model_export.train import TrainConfig


def _one_line(exc: ValidationError) -> str:
    msg = str(exc.errors()[0]["msg"])
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("flux_scale", [(-1.0, 2.0), (0.0, 1.0), (2.0, 0.5)])
def test_augment_refuses_flux_factors_that_are_not_0_lt_lo_le_hi(
    flux_scale: tuple[float, float],
) -> None:
    with pytest.raises(ValidationError) as info:
        AugmentConfig(flux_scale=flux_scale)
    assert info.value.errors()[0]["loc"] == ("flux_scale",)
    assert "0 < lo <= hi" in _one_line(info.value)


def test_one_flux_factor_scales_every_window_by_it() -> None:
    cfg = AugmentConfig(flips=False, int_shift_px=0, flux_scale=(1.5, 1.5), faint_probability=0)
    x = torch.rand(3, 1, 8, 8)
    out = augment(x, cfg, torch.Generator().manual_seed(0))
    assert torch.allclose(out, 1.5 * x)


def test_scores_keep_their_count_an_integer() -> None:
    d = score([0.0, 100.0, -200.0], [10.0, 90.0, -150.0]).as_dict()
    assert d["n"] == 3 and isinstance(d["n"], int)
    assert all(isinstance(v, float) for k, v in d.items() if k != "n")
    assert '"n": 3,' in json.dumps(d)


def test_synthetic_config_refuses_a_mislabelled_band_and_bad_ranges() -> None:
    assert SyntheticConfig().wavelength_m == H_WAVELENGTH_M
    with pytest.raises(ValidationError, match="H-band frames"):
        SyntheticConfig(wavelength_m=2.2e-6)
    with pytest.raises(ValidationError, match="lo <= hi"):
        SyntheticConfig(focus_range_nm=(500.0, -500.0))
    with pytest.raises(ValidationError):
        SyntheticConfig(astig_nm=float("inf"))
    with pytest.raises(ValidationError):
        SyntheticConfig(astig_nm=0.0)
    SyntheticConfig(focus_range_nm=(300.0, 300.0))  # one label: allowed


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    root = tmp_path_factory.mktemp("style")
    return write_dataset(root / "data", cfg, n_batches=6, per_batch=6, seed=5)


def test_training_leaves_the_global_generator_and_threads_as_they_were(
    data: Path, tmp_path: Path
) -> None:
    threads = torch.get_num_threads()
    config = TrainConfig(epochs=2, batch_size=8, threads=threads + 1, bn_batches=2)
    torch.manual_seed(1234)
    expected = torch.rand(4)
    torch.manual_seed(1234)
    run_stage(
        scenario="S4",
        data_dir=data,
        run_dir=tmp_path / "run",
        train_config=config,
        split_config=SplitConfig(),
        resnet_config=ResNetConfig(width=4, dropout=0.3),
        log=lambda _msg: None,
    )
    assert torch.equal(torch.rand(4), expected)  # init and dropout drew on a fork
    assert torch.get_num_threads() == threads  # the entry point's to set
    # and the run is the same run wherever the caller's generator stood
    torch.manual_seed(99)
    torch.rand(7)
    run_stage(
        scenario="S4",
        data_dir=data,
        run_dir=tmp_path / "again",
        train_config=config,
        split_config=SplitConfig(),
        resnet_config=ResNetConfig(width=4, dropout=0.3),
        log=lambda _msg: None,
    )
    a, b = (load_checkpoint(tmp_path / d / "last.pt")["model"] for d in ("run", "again"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def _train_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    train_cmd.register(parser.add_subparsers())
    return parser.parse_args(["train", "--out", "run", *argv])


def test_train_flags_not_given_leave_the_configurations_defaults() -> None:
    plan = train_cmd._plan(_train_args(), "regression")
    assert plan.train_config == TrainConfig(threads=plan.train_config.threads)
    assert plan.train_config.threads == TrainConfig().threads
    assert plan.resnet_config == ResNetConfig()
    assert plan.augment_config == AugmentConfig()
    assert plan.extra_noise_fraction == EXTRA_NOISE_FRACTION and plan.window_px is None
    given = train_cmd._plan(
        _train_args("--epochs", "3", "--bins-range-nm", "-900", "900", "--extra-noise", "0.25"),
        "bins",
    )
    assert given.train_config.epochs == 3 and given.train_config.loss == "cross-entropy"
    assert given.resnet_config.bins_range_nm == (-900.0, 900.0)
    assert given.extra_noise_fraction == 0.25


def test_train_help_states_the_configurations_defaults(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        _train_args("--help")
    text = " ".join(capsys.readouterr().out.split())
    assert f"epochs per stage (default {TrainConfig().epochs})" in text
    assert f"nm RMS (default {' '.join(f'{v:g}' for v in ResNetConfig().bins_range_nm)})" in text
    assert f"read noise (default {EXTRA_NOISE_FRACTION:g})" in text
    assert "%(default)" not in text


def test_a_plan_is_frozen_and_typed() -> None:
    plan = TrainingPlan(
        train_config=TrainConfig(), resnet_config=ResNetConfig(), split_config=SplitConfig()
    )
    with pytest.raises(ValidationError):
        plan.window_px = 48
    with pytest.raises(ValidationError):
        TrainingPlan.model_validate(  # a misspelt field is refused, not defaulted
            {
                "train_config": TrainConfig(),
                "resnet_config": ResNetConfig(),
                "split_config": SplitConfig(),
                "augment_cfg": AugmentConfig(),
            }
        )


def _checkpoint(source: Path) -> dict[str, Any]:
    entry = {
        "scenario": "S4",
        "source": str(source),
        "seeds": [3],
        "train_keys": [[3, 0]],
        "val_keys": [[3, 1]],
        "test_keys": [[3, 2]],
    }
    return {
        "info": {
            "window_px": 32,
            "band": "H",
            "pixscale_arcsec": 0.0467,
            "curriculum": ["S4"],
            "split_config": {},
            "params": 1,
            "mflops_per_window": 1.0,
            "data": [entry],
        },
        "resnet_config": ResNetConfig(head="bins").model_dump(mode="json"),
        "train_config": {},
        "augment_config": {},
        "epoch": 1,
        "best_epoch": 1,
        "history": [{"time_s": 2.0}],
    }


def test_metadata_takes_the_time_and_reads_no_manifest(tmp_path: Path) -> None:
    (tmp_path / "dataset.json").write_text(
        json.dumps({"format": 1, "kind": "dataset", "complete": True, "seed": 9})
    )
    when = dt.datetime(2026, 1, 2, 3, 4, 5, tzinfo=dt.UTC)
    meta = metadata_from_checkpoint(
        _checkpoint(tmp_path),
        name="m",
        metrics={},
        valid_range_nm=(-1000.0, 1000.0),
        git_revision="r",
        created_utc=when,
    )
    assert meta.created_utc == "2026-01-02T03:04:05Z"
    assert meta.dataset_seeds == []  # no dataset_seed recorded: the stage records it
    assert meta.outputs == ("focus_nm", "focus_sd_nm")


def test_plots_leave_the_matplotlib_backend_alone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import matplotlib

    from model_export.plots import plot_prediction

    def no_use(*_a: Any, **_k: Any) -> None:
        raise AssertionError("a library plot switched the process-wide backend")

    monkeypatch.setattr(matplotlib, "use", no_use)
    t = np.linspace(-500.0, 500.0, 20)
    path = plot_prediction(t, t + 5.0, tmp_path / "p.png", title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_time_onnx_takes_an_injected_session(tiny_onnx_meta: str) -> None:
    from model_export.timing import time_onnx

    class Meta:
        def __init__(self) -> None:
            self.custom_metadata_map = {"focusloop": tiny_onnx_meta}

    class FakeSession:
        def get_modelmeta(self) -> Meta:
            return Meta()

        def run(self, _names: Any, feed: dict[str, Any]) -> list[Any]:
            return [np.zeros((next(iter(feed.values())).shape[0], 1), np.float32)]

    made: list[int] = []

    def factory(n: int) -> FakeSession:
        made.append(n)
        return FakeSession()

    got = time_onnx("unused.onnx", batches=(1,), threads=(1, 2), runs=3, session_factory=factory)
    assert made == [1, 2] and [t.threads for t in got] == [1, 2]


@pytest.fixture
def tiny_onnx_meta() -> str:
    from service.model_meta import ModelMetadata

    meta = ModelMetadata(
        name="fake",
        band="H",
        pixscale_arcsec=0.0467,
        input_shape=(8, 8),
        scenario="S4",
        valid_range_nm=(-1000.0, 1000.0),
    )
    return meta.to_props()["focusloop"]
