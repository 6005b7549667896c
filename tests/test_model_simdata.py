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
