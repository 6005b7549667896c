"""The estimator's extra simulated data: validity ramp and K-band scenario configs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model_export.data import default_window_px
from model_export.simdata import k_band_scenario, validity_ramp_config


def test_validity_ramp_extends_beyond_the_sodium_range() -> None:
    from sim_bench.ramp import ramp_focus_values_nm
    from sim_bench.scenarios import scenario

    cfg = validity_ramp_config("S4")
    steps = ramp_focus_values_nm(cfg)
    assert steps[0] < -1045 and steps[-1] > 1092  # sodium range, conventions.md
    assert np.any(steps == 0.0)
    assert np.allclose(np.diff(steps), 50.0)
    assert cfg.camera == scenario("S4").camera  # the model's own camera
    assert cfg.focus_offset_nm == 0.0 and cfg.ncpa_nm == ()


def test_k_band_scenario_is_s4_in_k_at_50_mas() -> None:
    from sim_bench.scenarios import scenario

    k4, s4 = k_band_scenario(), scenario("S4")
    assert k4.camera.band == "K"
    assert k4.camera.pixel_arcsec == pytest.approx(0.05)
    assert k4.camera.read_noise_e == s4.camera.read_noise_e
    assert k4.n_exposures == s4.n_exposures
    assert default_window_px(k4.camera.pixel_arcsec) == 32
    assert validity_ramp_config("K4").camera.band == "K"
    # frames the model window fits in (31 px, the 1.5 arcsec minimum, would be
    # refused by train and the daemon), the T1/T2 ramps' own size
    from sim_bench.ramp import ramp_preset

    assert k4.camera.frame_shape == ramp_preset("T1").camera.frame_shape == (41, 41)
    assert validity_ramp_config("K4").camera.frame_shape == (41, 41)


def test_unknown_scenario_is_an_error() -> None:
    with pytest.raises(ValueError, match="unknown scenario"):
        validity_ramp_config("S9")


def test_valid_ramp_command_writes_a_ramp_directory(tmp_path: Path) -> None:
    from model_export.data import load_dataset
    from model_export.simdata import main

    out = tmp_path / "ramp"
    args = ["valid-ramp", "--scenario", "S4", "--shots", "1", "--step-nm", "750"]
    assert main([*args, "--seed", "3", "--workers", "1", "--out", str(out)]) == 0
    ds = load_dataset(out)
    np.testing.assert_allclose(np.sort(ds.focus_nm), [-1500, -750, 0, 750, 1500])
    assert ds.windows.shape[-1] == 32


def test_valid_ramp_command_rejects_a_ramp_without_zero(tmp_path: Path) -> None:
    from model_export.simdata import main

    args = ["valid-ramp", "--start-nm", "100", "--stop-nm", "500", "--out", str(tmp_path / "r")]
    assert main(args) == 2


# generate's overrides for a retrained bench ("B2" of the journey audit): H = 14,
# 1/2-Nyquist pixels (31 mas, 49 px frames), a diversity drawn from 150..250 nm
B2 = ["--magnitude", "14", "--sampling", "1/2", "--diversity-range-nm", "150", "250"]
TINY_RAMP = ["--step-nm", "750", "--shots", "1", "--seed", "3", "--workers", "1", "--quiet"]


def test_valid_ramp_help_documents_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from model_export.commands import valid_ramp

    parser = argparse.ArgumentParser()
    valid_ramp.register(parser.add_subparsers())
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for action in sub.choices["valid-ramp"]._actions:
        flag = action.option_strings[-1] if action.option_strings else action.dest
        assert action.help, f"{flag} has no help"
        if action.default not in (None, False, argparse.SUPPRESS):
            assert "default" in action.help, f"{flag}: the default is not stated"
    # generate's scenario overrides, from their one definition (less the sodium range)
    flags = {s for a in sub.choices["valid-ramp"]._actions for s in a.option_strings}
    assert {"--magnitude", "--sampling", "--diversity-range-nm", "--overwrite"} <= flags
    assert "--sodium-range-km" not in flags


def test_valid_ramp_unknown_scenario_lists_k4(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from model_export.simdata import main

    assert main(["valid-ramp", "--scenario", "S9", "--out", str(tmp_path / "r")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--scenario" in line and "S8" in line and "K4" in line
    assert not (tmp_path / "r").exists()


def test_valid_ramp_of_generates_overrides_is_accepted_for_the_model_of_that_data(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ramp made with the data's overrides has the data's camera: export --ramp takes it."""
    import model_export.valid_range as vr
    from model_export.data import DataError, load_dataset
    from model_export.resnet import FocusResNet, ResNetConfig
    from model_export.simdata import main
    from service.fitsread import split_directory
    from sim_bench.cli import main as sim_bench

    data, ramp = tmp_path / "B2", tmp_path / "B2-validity"
    argv = ["generate", "--scenario", "S4", "--exposures", "1", "--seed", "4", "--workers", "1"]
    assert sim_bench([*argv, "--quiet", *B2, "--out", str(data)]) == 0
    assert main(["valid-ramp", "--scenario", "S4", *B2, *TINY_RAMP, "--out", str(ramp)]) == 0
    ds = load_dataset(data)  # train records its band and pixel scale as the model's camera
    assert ds.band == "H" and ds.pixscale_arcsec == pytest.approx(0.0312, abs=1e-4)
    _, steps = split_directory(ramp)
    assert all(s.header.band == "H" and s.header.mag == 14.0 for s in steps)
    assert {s.data.shape for s in steps} == {(1, 49, 49)}  # 1/2 Nyquist: 49 px frames
    div = np.concatenate([s.table["DIVERSNM"] for s in steps])  # one draw per step
    assert np.all((div >= 150) & (div <= 250)) and np.unique(div).size == len(steps)
    # an untrained network's response need not increase: the test is of the camera check
    monkeypatch.setattr(vr, "predict", lambda _m, w: np.arange(len(w), dtype=float)[:, None])
    model = FocusResNet(ResNetConfig(width=4))
    got = vr.ramp_valid_range(
        model, ramp, window_px=32, band=ds.band, pixscale_arcsec=ds.pixscale_arcsec
    )
    assert got.interval_nm == (-1500.0, 1500.0) and got.at_ramp_end == (True, True)
    # the S4 camera's model (46.7 mas) is still refused this ramp
    with pytest.raises(DataError, match="use a ramp of its camera"):
        vr.ramp_valid_range(model, ramp, window_px=32, band="H", pixscale_arcsec=0.0467)


def test_valid_ramp_refusal_names_the_field_and_overwrite_replaces_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from model_export.simdata import main

    out = tmp_path / "ramp"
    argv = ["valid-ramp", "--start-nm", "-750", "--stop-nm", "750", *TINY_RAMP]
    assert main([*argv, "--out", str(out)]) == 0
    capsys.readouterr()
    assert main([*argv, "--step-nm", "375", "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "ramp.step_nm differs from ramp.json: 750.0 there, 375.0 now" in line, line
    assert "--overwrite" in line
    assert main([*argv, "--step-nm", "375", "--overwrite", "--out", str(out)]) == 0
    assert json.loads((out / "ramp.json").read_text())["ramp"]["step_nm"] == 375.0


def test_a_fixed_diversity_ramp_has_that_diversity_at_every_step(tmp_path: Path) -> None:
    from service.fitsread import split_directory
    from sim_bench.arguments import resolve_scenario
    from sim_bench.execution import ExecutionConfig
    from sim_bench.ramp import simulate_ramp_step
    from sim_bench.ramp_writer import generate_ramp, ramp_plan

    fixed = resolve_scenario("S4", diversity_range_nm=(150.0, 150.0))  # LO == HI
    cfg = validity_ramp_config(fixed, step_nm=1500.0, shots=1)
    out = tmp_path / "ramp"
    plan = ramp_plan(cfg, seed=2)
    generate_ramp(plan, out, execution=ExecutionConfig(workers=1, in_process=True), progress=False)
    _, steps = split_directory(out)
    assert [float(s.table["DIVERSNM"][0]) for s in steps] == [150.0, 150.0, 150.0]
    # the frames of a camera whose diversity is 150 nm: the draw has a stream of its own
    camera = cfg.camera.model_copy(update={"diversity_nm": 150.0})
    plain = cfg.model_copy(update={"diversity_range_nm": None, "camera": camera})
    a, _ = simulate_ramp_step(cfg, step_index=1, seed=5)
    b, _ = simulate_ramp_step(plain, step_index=1, seed=5)
    np.testing.assert_array_equal(a, b)
    # without a range the manifest is as before the field existed (old ramps resume)
    camera_own = ramp_plan(validity_ramp_config("S4"), seed=2).manifest()["ramp"]
    assert "diversity_range_nm" not in camera_own
    assert plan.manifest()["ramp"]["diversity_range_nm"] == [150.0, 150.0]
