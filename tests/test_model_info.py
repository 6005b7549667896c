"""``model-export info``: an exported model's metadata, read with the daemon's checks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import one_line_error, write_tiny_model

from model_export.cli import main
from service.model_meta import sha256_file


def test_info_says_what_the_model_is_and_was_trained_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The retraining audit had no command to read a model's metadata."""
    bench = {"name": "K4", "band": "K", "magnitude": 12.5, "sampling_nyquist": 0.5, "seed": 4}
    recipe: dict[str, object] = {
        "valid_range_source": "ramp r",
        "data": [{"scenario": "K4", "source": "/data/K4", "bench": bench}],
        "valid_range_ramp": {"path": "/data/K4-validity", "bench": None},
    }
    model = write_tiny_model(tmp_path / "m.onnx", valid_range_nm=(-1100.0, 1100.0), recipe=recipe)
    assert main(["info", str(model.path)]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0] == f"model       {model.path}: tiny-test, id {sha256_file(model.path)[:12]}"
    assert "band K, 0.05 arcsec/px, window 16 x 16 px" in lines[1]
    assert lines[2] == "valid range -1100 .. 1100 nm (ramp r)"
    assert (
        "data        K4: /data/K4 (name K4, band K, magnitude 12.5, sampling 0.5 Nyquist, seed 4)"
        in lines
    )
    assert "ramp        /data/K4-validity (bench not recorded)" in lines
    assert err == ""  # the range covers the sodium range: nothing to warn of
    assert main(["info", str(model.path), "--json"]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["id"] == sha256_file(model.path)[:12] and meta["recipe"] == recipe


def test_info_warns_of_a_narrow_range_and_refuses_what_is_no_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    narrow = write_tiny_model(tmp_path / "n.onnx")  # -600..600 nm
    assert main(["info", str(narrow.path)]) == 0
    assert "does not cover the sodium range's focus" in capsys.readouterr().err
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"not a model")
    assert main(["info", str(bad)]) == 2
    assert one_line_error(capsys).startswith("model-export: error: MODEL: x.onnx is not a loadable")


def test_info_says_what_a_free_form_recipe_holds_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Review 2026-12-25: a recipe of another shape (the daemon loads it) crashed info."""
    for i, data in enumerate((["x"], 5, [{"bench": {"sampling_nyquist": "1/3", "seed": "a"}}])):
        model = write_tiny_model(tmp_path / f"r{i}.onnx", recipe={"data": data})
        assert main(["info", str(model.path)]) == 0, data
    assert "data        ?: ? (sampling 1/3 Nyquist, seed a)" in capsys.readouterr().out


def test_export_over_a_model_names_the_model_it_replaced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``make model`` exports over the shipped model: the output says which one went."""
    from service.model_meta import model_id

    out = tmp_path / "m.onnx"
    old = write_tiny_model(out)
    old_id = model_id(sha256_file(old.path))
    argv = ["export", "--untrained", "--valid-range", "-1200", "1200", "--width", "8"]
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    new_id = model_id(sha256_file(out))
    assert new_id != old_id and f"(id {new_id})" in printed
    assert f"replaced the model {out} held before: id {old_id}\n" in printed
    fresh = tmp_path / "fresh.onnx"
    assert main([*argv, "--out", str(fresh)]) == 0
    assert "replaced" not in capsys.readouterr().out  # nothing was there to replace
