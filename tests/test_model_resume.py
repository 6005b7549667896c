"""``train --resume``: the resumed run is the uninterrupted one, or it is refused."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from model_export.augment import AugmentConfig
from model_export.checkpoint import CheckpointError, load_checkpoint
from model_export.data import DataError, SplitConfig
from model_export.resnet import ResNetConfig
from model_export.stage import TrainingPlan, run_curriculum, run_stage
from model_export.synthetic import SyntheticConfig, write_dataset
from model_export.train import TrainConfig


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    root = tmp_path_factory.mktemp("resume")
    return write_dataset(root / "data", cfg, n_batches=6, per_batch=8, seed=5)


class InterruptedRunError(Exception):
    """Stands for a killed run."""


def _stage(
    data: Path, run_dir: Path, config: TrainConfig, *, log: Callable[[str], None], **kw: Any
) -> Path:
    return run_stage(
        scenario="S4",
        data_dir=data,
        run_dir=run_dir,
        train_config=config,
        split_config=kw.pop("split_config", SplitConfig()),
        resnet_config=ResNetConfig(width=4),
        log=log,
        **kw,
    )


def _interrupt_after(epoch: int, total: int) -> Callable[[str], None]:
    def log(msg: str) -> None:
        if f"epoch {epoch}/{total} " in msg:
            raise InterruptedRunError

    return log


def _quiet(msg: str) -> None:
    pass


CONFIG = TrainConfig(epochs=4, batch_size=8, threads=1, bn_batches=2)


def test_a_resumed_run_ends_with_the_uninterrupted_weights(data: Path, tmp_path: Path) -> None:
    _stage(data, tmp_path / "full", CONFIG, log=_quiet)
    with pytest.raises(InterruptedRunError):
        _stage(data, tmp_path / "cut", CONFIG, log=_interrupt_after(2, 4))
    _stage(data, tmp_path / "cut", CONFIG, log=_quiet, resume=True)
    full, cut = (
        load_checkpoint(tmp_path / "full" / "last.pt"),
        load_checkpoint(tmp_path / "cut" / "last.pt"),
    )
    assert all(torch.equal(full["model"][k], cut["model"][k]) for k in full["model"])
    assert _untimed(full["history"]) == _untimed(cut["history"])
    # the optimiser's moments are restored, not restarted
    assert full["optimizer"]["state"].keys() == cut["optimizer"]["state"].keys()
    for k, st in full["optimizer"]["state"].items():
        assert torch.equal(st["exp_avg_sq"], cut["optimizer"]["state"][k]["exp_avg_sq"])


# A high learning rate on a tiny set: the validation RMSE stalls within a few epochs.
PATIENT = TrainConfig(epochs=15, batch_size=8, threads=1, bn_batches=2, patience=2, lr=0.05)


def _early_stopped(data: Path, run_dir: Path) -> dict[str, Any]:
    _stage(data, run_dir, PATIENT, log=_quiet)
    last = load_checkpoint(run_dir / "last.pt")
    assert last["epoch"] == last["best_epoch"] + PATIENT.patience < PATIENT.epochs
    return last


def test_resuming_an_early_stopped_run_trains_no_further(data: Path, tmp_path: Path) -> None:
    stopped = _early_stopped(data, tmp_path / "run")
    lines: list[str] = []
    _stage(data, tmp_path / "run", PATIENT, log=lines.append, resume=True)
    again = load_checkpoint(tmp_path / "run" / "last.pt")
    assert again["epoch"] == stopped["epoch"]
    assert any("early stop" in line for line in lines)


def test_a_run_resumed_within_its_patience_stops_where_it_would_have(
    data: Path, tmp_path: Path
) -> None:
    full = _early_stopped(data, tmp_path / "full")
    # killed one epoch after its best epoch, with one epoch of patience left
    cut_at = full["best_epoch"] + 1
    with pytest.raises(InterruptedRunError):
        _stage(data, tmp_path / "cut", PATIENT, log=_interrupt_after(cut_at, PATIENT.epochs))
    _stage(data, tmp_path / "cut", PATIENT, log=_quiet, resume=True)
    cut = load_checkpoint(tmp_path / "cut" / "last.pt")
    assert cut["epoch"] == full["epoch"]
    assert _untimed(cut["history"]) == _untimed(full["history"])


def _untimed(history: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in h.items() if k != "time_s"} for h in history]


@pytest.mark.parametrize(
    ("change", "what"),
    [
        ({"split_config": SplitConfig(seed=3)}, "split_config.seed"),
        ({"config": CONFIG.model_copy(update={"seed": 4})}, "train_config.seed"),
        ({"config": CONFIG.model_copy(update={"lr": 0.01})}, "train_config.lr"),
        ({"augment_config": AugmentConfig(flips=False)}, "augment_config.flips"),
        # known only after the data load: the refusal also names the flag
        ({"extra_noise_fraction": 0.9}, "augment_config.extra_read_noise_adu 2.5, not 4.5"),
        ({"extra_noise_fraction": 0.9}, "(--extra-noise"),
        ({"window_px": 24}, "window_px 32, not 24 (--window)"),
    ],
)
def test_resume_refuses_another_split_recipe_or_data(
    change: dict[str, Any], what: str, data: Path, tmp_path: Path
) -> None:
    with pytest.raises(InterruptedRunError):
        _stage(data, tmp_path / "run", CONFIG, log=_interrupt_after(2, 4))
    before = (tmp_path / "run" / "last.pt").read_bytes()
    kw = dict(change)
    config = kw.pop("config", CONFIG)
    with pytest.raises(CheckpointError) as refused:
        _stage(data, tmp_path / "run", config, log=_quiet, resume=True, **kw)
    assert what in str(refused.value)
    assert (tmp_path / "run" / "last.pt").read_bytes() == before


def test_resume_refuses_another_data_set(data: Path, tmp_path: Path) -> None:
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    other = write_dataset(tmp_path / "other", cfg, n_batches=6, per_batch=8, seed=6)
    with pytest.raises(InterruptedRunError):
        _stage(data, tmp_path / "run", CONFIG, log=_interrupt_after(2, 4))
    with pytest.raises(CheckpointError, match="another data set or batch split"):
        _stage(other, tmp_path / "run", CONFIG, log=_quiet, resume=True)


def test_resume_refuses_another_scenario_with_the_same_batch_keys(
    data: Path, tmp_path: Path
) -> None:
    with pytest.raises(InterruptedRunError):
        _stage(data, tmp_path / "run", CONFIG, log=_interrupt_after(2, 4))
    # the same data set and split keys, trained as another scenario
    with pytest.raises(CheckpointError, match=r"info\.data\.scenario differs"):
        run_stage(
            scenario="S8",
            data_dir=data,
            run_dir=tmp_path / "run",
            train_config=CONFIG,
            split_config=SplitConfig(),
            resnet_config=ResNetConfig(width=4),
            log=_quiet,
            resume=True,
        )


def test_resume_may_run_longer(data: Path, tmp_path: Path) -> None:
    _stage(data, tmp_path / "run", CONFIG.model_copy(update={"epochs": 2}), log=_quiet)
    longer = CONFIG.model_copy(update={"epochs": 3, "threads": 2, "patience": 5})
    _stage(data, tmp_path / "run", longer, log=_quiet, resume=True)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 3


def _with_diversity_mode(directory: Path, mode: int) -> Path:
    manifest = {"format": 1, "kind": "dataset", "complete": True, "seed": 5}
    manifest["scenario"] = {"camera": {"diversity_mode": mode}}
    (directory / "dataset.json").write_text(json.dumps(manifest))
    return directory


def test_flips_follow_the_diversity_mode(tmp_path: Path) -> None:
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    one = CONFIG.model_copy(update={"epochs": 1})
    # a coma (Z7) diversity: no flip is known to keep it, refused before training
    z7 = _with_diversity_mode(
        write_dataset(tmp_path / "z7", cfg, n_batches=3, per_batch=4, seed=5), 7
    )
    with pytest.raises(DataError, match="Z7"):
        _stage(z7, tmp_path / "run", CONFIG, log=_quiet)
    assert not (tmp_path / "run").exists()
    # without flips it trains
    _stage(z7, tmp_path / "run", one, log=_quiet, augment_config=AugmentConfig(flips=False))
    # Z5: the x/y flips would invert it, so the 180-degree rotation alone, recorded
    z5 = _with_diversity_mode(
        write_dataset(tmp_path / "z5", cfg, n_batches=3, per_batch=4, seed=5), 5
    )
    said: list[str] = []
    _stage(z5, tmp_path / "run5", one, log=said.append)
    assert any("180-degree rotation only" in line for line in said)
    assert load_checkpoint(tmp_path / "run5" / "last.pt")["augment_config"]["flip_set"] == "rotate"
    # Z6: the x/y flips
    z6 = _with_diversity_mode(
        write_dataset(tmp_path / "z6", cfg, n_batches=3, per_batch=4, seed=5), 6
    )
    _stage(z6, tmp_path / "run6", one, log=_quiet)
    assert load_checkpoint(tmp_path / "run6" / "last.pt")["augment_config"]["flip_set"] == "xy"


def test_a_checkpoint_from_before_flip_set_still_resumes(data: Path, tmp_path: Path) -> None:
    _stage(data, tmp_path / "run", CONFIG.model_copy(update={"epochs": 1}), log=_quiet)
    last = load_checkpoint(tmp_path / "run" / "last.pt")
    del last["augment_config"]["flip_set"]  # as written before the field existed
    torch.save(last, tmp_path / "run" / "last.pt")
    _stage(data, tmp_path / "run", CONFIG.model_copy(update={"epochs": 2}), log=_quiet, resume=True)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 2


def test_a_curriculum_checks_every_stage_before_the_first_trains(tmp_path: Path) -> None:
    cfg = SyntheticConfig(frame_px=36, photons=3e4, read_noise_e=5.0)
    z6 = _with_diversity_mode(
        write_dataset(tmp_path / "s1", cfg, n_batches=3, per_batch=4, seed=1), 6
    )
    z7 = _with_diversity_mode(
        write_dataset(tmp_path / "s2", cfg, n_batches=3, per_batch=4, seed=2), 7
    )
    with pytest.raises(DataError, match="Z7"):
        run_curriculum(
            [("S1", z6), ("S2", z7)],
            TrainingPlan(
                train_config=CONFIG.model_copy(update={"epochs": 1}),
                split_config=SplitConfig(),
                resnet_config=ResNetConfig(width=4),
            ),
            run_dir=tmp_path / "run",
            log=_quiet,
        )
    assert not (tmp_path / "run").exists()  # stage S1 never started
