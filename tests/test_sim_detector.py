"""Photometry and the detector model: photon budget, noise statistics, quantisation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bench.detector import read_out
from sim_bench.photometry import photons_per_exposure


def test_photons_follow_the_formula() -> None:
    # conventions.md: zero point * 10^(-0.4 m) * area * exposure * throughput.
    n = photons_per_exposure(
        band="H", magnitude=13.0, exptime_s=0.01, collecting_area_m2=72.0, throughput=0.3
    )
    assert math.isclose(n, 2.85e9 * 10 ** (-5.2) * 72.0 * 0.01 * 0.3, rel_tol=1e-12)
    # 5 magnitudes = a factor 100; K has its own zero point.
    fainter = photons_per_exposure(band="H", magnitude=18.0, exptime_s=0.01)
    assert math.isclose(
        photons_per_exposure(band="H", magnitude=13.0, exptime_s=0.01), 100 * fainter
    )
    ratio = photons_per_exposure(band="K", magnitude=0, exptime_s=1) / photons_per_exposure(
        band="H", magnitude=0, exptime_s=1
    )
    assert math.isclose(ratio, 1.90 / 2.85)
    with pytest.raises(ValueError, match="band"):
        photons_per_exposure(band="J", magnitude=10.0, exptime_s=0.01)


def test_photometric_defaults_are_the_documented_budget() -> None:
    # docs/simulator.md: 3887 photons at H = 13 and 616 at H = 15 in 10 ms, from the
    # pupil's transmitting area and an end-to-end throughput of 0.30 (by hand here)
    from sim_bench.pupil import keck_pupil
    from sim_bench.scenarios import scenario

    by_hand = 2.85e9 * 10 ** (-0.4 * 13) * 72.05 * 0.01 * 0.30
    assert by_hand == pytest.approx(3886.87, rel=1e-5)
    assert photons_per_exposure(band="H", magnitude=13.0, exptime_s=0.01) == pytest.approx(
        by_hand, rel=1e-9
    )
    assert scenario("S1").camera.photons_per_exposure == pytest.approx(3886.87, rel=1e-5)
    assert scenario("S5").camera.photons_per_exposure == pytest.approx(616.03, rel=1e-5)
    # the photometry and the PSF see the same aperture
    assert keck_pupil().area_m2 == pytest.approx(72.05, rel=1e-3)


def _flat(electrons: float, **kw: float | bool) -> np.ndarray:
    rng = np.random.default_rng(42)
    args = {"photon_noise": True, "read_noise_e": 5.0, "background_e_per_px": 0.0}
    args |= {"bias_adu": 1000.0, "gain_e_per_adu": 2.0} | kw
    return read_out(np.full((8, 128, 128), electrons), rng=rng, **args)  # type: ignore[arg-type]


def test_flat_field_mean_and_variance() -> None:
    # Poisson + Gaussian read noise, then gain and 1-ADU quantisation:
    # mean = E / g + bias, var = (E + rn^2) / g^2 + 1/12 (ADU^2).
    e, rn, g = 400.0, 5.0, 2.0
    raw = _flat(e, read_noise_e=rn, gain_e_per_adu=g)
    assert raw.dtype == np.uint16
    frames = raw.astype(np.float64)
    n = frames.size
    assert abs(frames.mean() - (e / g + 1000.0)) < 4 * math.sqrt((e + rn**2) / g**2 / n)
    expected_var = (e + rn**2) / g**2 + 1 / 12
    assert abs(frames.var() / expected_var - 1) < 5 * math.sqrt(2 / n)


def test_noise_terms_separately() -> None:
    photon_only = _flat(50.0, read_noise_e=0.0, gain_e_per_adu=1.0).astype(np.float64)
    # Poisson counts are integers: quantisation adds nothing at gain 1.
    assert abs(photon_only.var() / 50.0 - 1) < 0.03
    read_only = _flat(50.0, photon_noise=False, gain_e_per_adu=1.0).astype(np.float64)
    assert abs(read_only.var() / (25.0 + 1 / 12) - 1) < 0.03
    with_bg = _flat(50.0, read_noise_e=0.0, gain_e_per_adu=1.0, background_e_per_px=30.0)
    assert abs(with_bg.astype(np.float64).var() / 80.0 - 1) < 0.03
    assert abs(with_bg.astype(np.float64).mean() - 1080.0) < 0.2


def test_uint16_saturation_and_floor() -> None:
    frames = _flat(1e6, gain_e_per_adu=1.0)
    assert frames.dtype == np.uint16 and frames.max() == 65535
    low = _flat(0.0, bias_adu=0.0, photon_noise=False)
    assert low.min() == 0 and low.dtype == np.uint16  # negative read noise clipped


def test_noiseless_is_exact_float32() -> None:
    e = np.linspace(0.0, 3.0, 12).reshape(3, 4)
    out = read_out(
        e,
        rng=np.random.default_rng(0),
        photon_noise=False,
        read_noise_e=0.0,
        background_e_per_px=1.0,
        bias_adu=100.0,
        gain_e_per_adu=2.0,
    )
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, (e + 1.0) / 2.0 + 100.0, rtol=1e-6)


def test_bad_parameters_named() -> None:
    with pytest.raises(ValueError, match="read_noise_e"):
        _flat(1.0, read_noise_e=-1.0)
    with pytest.raises(ValueError, match="gain_e_per_adu"):
        _flat(1.0, gain_e_per_adu=0.0)
