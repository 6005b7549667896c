"""Mutation probe (session 6): a ramp's own manifest is read, past a foreign dataset.json."""

from __future__ import annotations

import json
from pathlib import Path

from model_export.data_manifest import manifest_bench, manifest_diversity_mode, manifest_seed


def _ramp_manifest(seed: int) -> dict[str, object]:
    return {
        "format": 1, "kind": "ramp", "seed": seed,
        "ramp": {"name": "T1", "camera": {"diversity_mode": 5, "magnitude": 8.0}},
    }  # fmt: skip


def test_a_ramps_manifest_is_read(tmp_path: Path) -> None:
    (tmp_path / "ramp.json").write_text(json.dumps(_ramp_manifest(11)))
    assert manifest_seed(tmp_path) == 11 and manifest_diversity_mode(tmp_path) == 5
    bench = manifest_bench(tmp_path)
    assert bench is not None and bench["name"] == "T1" and bench["magnitude"] == 8.0


def test_another_tools_dataset_json_does_not_hide_our_ramp_json(tmp_path: Path) -> None:
    """The foreign file is one of the "other files": the reader goes on to ours."""
    (tmp_path / "dataset.json").write_text(json.dumps({"tool": "other", "seed": 9}))
    (tmp_path / "ramp.json").write_text(json.dumps(_ramp_manifest(12)))
    assert manifest_seed(tmp_path) == 12 and manifest_diversity_mode(tmp_path) == 5
