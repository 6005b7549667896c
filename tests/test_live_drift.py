"""Sodium drift models: physics of the altitude -> focus mapping, walks and profiles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from service.sodium import sodium_focus_nm
from sim_bench.drift import DriftConfig, DriftKind, make_drift, read_profile


def _rng() -> np.random.Generator:
    return np.random.default_rng(7)


def test_constant_drift_at_reference_altitude_has_zero_focus() -> None:
    d = make_drift(DriftConfig(kind=DriftKind.CONSTANT, start_km=90.0), rng=_rng())
    assert d.focus_nm(0.0) == pytest.approx(0.0, abs=1e-9)
    assert d.focus_nm(1e5) == pytest.approx(0.0, abs=1e-9)


def test_ramp_moves_the_altitude_at_the_configured_rate() -> None:
    d = make_drift(
        DriftConfig(kind=DriftKind.RAMP, start_km=90.0, rate_km_per_hour=-1.0), rng=_rng()
    )
    # one hour later the layer is 1 km lower: positive focus of about 534 nm
    assert d.focus_nm(3600.0) == pytest.approx(float(sodium_focus_nm(89_000.0)), rel=1e-9)
    assert 500.0 < d.focus_nm(3600.0) < 560.0
    assert d.focus_nm(1800.0) == pytest.approx(float(sodium_focus_nm(89_500.0)), rel=1e-9)
    # after 10 hours it would be at 80 km; from there on it holds at the layer's bottom
    bottom = float(sodium_focus_nm(80_000.0))
    assert d.focus_nm(10 * 3600.0) == pytest.approx(bottom, rel=1e-9)
    assert d.focus_nm(1000 * 3600.0) == pytest.approx(bottom, rel=1e-9)
    up = make_drift(
        DriftConfig(kind=DriftKind.RAMP, start_km=99.0, rate_km_per_hour=20.0), rng=_rng()
    )
    assert up.focus_nm(1e6) == pytest.approx(float(sodium_focus_nm(100_000.0)), rel=1e-9)


def test_random_walk_is_reproducible_and_diffuses_like_sqrt_time() -> None:
    cfg = DriftConfig(kind=DriftKind.RANDOM_WALK, sigma_km_per_sqrt_hour=0.5, step_s=10.0)
    a = make_drift(cfg, rng=np.random.default_rng(3))
    b = make_drift(cfg, rng=np.random.default_rng(3))
    times = np.linspace(0, 7200, 50)
    fa = [a.focus_nm(t) for t in times]
    # asking in a different order gives the same walk
    fb = [b.focus_nm(t) for t in times[::-1]][::-1]
    np.testing.assert_allclose(fa, fb)
    # spread after one hour over many walks: 0.5 km -> about 270 nm RMS
    ends = [make_drift(cfg, rng=np.random.default_rng(s)).focus_nm(3600.0) for s in range(200)]
    assert 200.0 < float(np.std(ends)) < 340.0


def test_restoring_walk_stays_near_its_start() -> None:
    free = DriftConfig(kind=DriftKind.RANDOM_WALK, sigma_km_per_sqrt_hour=1.0, step_s=30.0)
    pulled = DriftConfig(
        kind=DriftKind.RANDOM_WALK, sigma_km_per_sqrt_hour=1.0, step_s=30.0, restore_hours=0.1
    )
    spread_free = np.std(
        [make_drift(free, rng=np.random.default_rng(s)).focus_nm(36_000.0) for s in range(100)]
    )
    spread_pulled = np.std(
        [make_drift(pulled, rng=np.random.default_rng(s)).focus_nm(36_000.0) for s in range(100)]
    )
    assert spread_pulled < 0.4 * spread_free


def test_profile_in_altitude_and_in_focus(tmp_path: Path) -> None:
    alt = tmp_path / "alt.csv"
    alt.write_text("time_s,altitude_km\n0,90\n100,89\n")
    d = read_profile(alt)
    assert d.focus_nm(50.0) == pytest.approx(0.5 * float(sodium_focus_nm(89_000.0)), rel=1e-9)
    assert d.focus_nm(1e4) == pytest.approx(float(sodium_focus_nm(89_000.0)))  # held at the end
    foc = tmp_path / "foc.csv"
    foc.write_text("time_s,focus_nm\n0,-100\n10,100\n")
    assert read_profile(foc).focus_nm(5.0) == pytest.approx(0.0)
    cfg = DriftConfig(kind=DriftKind.PROFILE, profile=foc)
    assert make_drift(cfg, rng=_rng()).focus_nm(10.0) == pytest.approx(100.0)


def test_bad_profiles_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("when,where\n0,1\n")
    with pytest.raises(ValueError, match="time_s"):
        read_profile(bad)
    unsorted = tmp_path / "unsorted.csv"
    unsorted.write_text("time_s,focus_nm\n10,0\n0,1\n")
    with pytest.raises(ValueError, match="increasing"):
        read_profile(unsorted)
    with pytest.raises(ValueError, match="cannot read"):
        read_profile(tmp_path / "missing.csv")
    with pytest.raises(ValidationError):
        DriftConfig(kind=DriftKind.PROFILE)
