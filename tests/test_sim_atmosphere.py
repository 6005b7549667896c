"""Layered von Karman atmosphere: statistics, frozen flow, no wrap-around."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
import scipy.integrate
import scipy.special
from pydantic import ValidationError

from sim_bench.atmosphere import (
    AtmosphereConfig,
    LayeredAtmosphere,
    fft_phase_screen,
    von_karman_covariance,
    von_karman_psd,
    von_karman_structure_function,
)
from sim_bench.zernike import ModeProjector, polar_grid, zernike_basis

D_M = 10.949
LAGS_PX = np.array([1, 2, 4, 8, 16])


def one_layer(speed_m_s: float, direction_rad: float, *, r0_m: float = 0.165) -> AtmosphereConfig:
    return AtmosphereConfig(
        r0_m=r0_m,
        fractions=(1.0,),
        altitudes_m=(0.0,),
        wind_speed_m_s=(speed_m_s,),
        wind_direction_rad=(direction_rad,),
    )


def structure_function(screen: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
    """Mean of the x and y structure functions at LAGS_PX."""
    s = np.asarray(screen, dtype=np.float64)
    out = []
    for lag in LAGS_PX:
        dx = np.mean((s[:, lag:] - s[:, :-lag]) ** 2)
        dy = np.mean((s[lag:] - s[:-lag]) ** 2)
        out.append(0.5 * (dx + dy))
    return np.array(out)


def zernike_variance(n_radial: int, *, d_m: float, r0_m: float, L0_m: float) -> float:
    """Noll-normalised Zernike variance (rad^2) of radial order n for von Karman turbulence.

    sigma^2 = int 2 pi f Phi(f) (n+1) [2 J_{n+1}(pi D f) / (pi D f)]^2 df (Noll 1976 with
    the von Karman PSD; the azimuthal factor averages to 1).
    """

    def integrand(f: float) -> float:
        x = math.pi * d_m * f
        q = (n_radial + 1) * (2.0 * scipy.special.jv(n_radial + 1, x) / x) ** 2
        return float(2.0 * math.pi * f * von_karman_psd(f, r0_m=r0_m, L0_m=L0_m) * q)

    return float(scipy.integrate.quad(integrand, 0.0, np.inf, limit=500)[0])


def test_config_validation() -> None:
    cfg = AtmosphereConfig()
    assert len(cfg.fractions) == 7
    # The paper's fractions sum to 0.97; they are normalised.
    assert math.isclose(sum(cfg.normalised_fractions), 1.0)
    with pytest.raises(ValidationError, match="wind_speed_m_s"):
        AtmosphereConfig(wind_speed_m_s=(10.0,))
    with pytest.raises(ValidationError, match="fractions must sum to 1"):
        AtmosphereConfig(fractions=(0.5, 0.1, 0.06, 0.06, 0.10, 0.08, 0.05))
    with pytest.raises(ValidationError, match="extra"):
        AtmosphereConfig(r0=0.2)  # type: ignore[call-arg]


def test_the_layers_add_up_to_the_configured_r0(monkeypatch: pytest.MonkeyPatch) -> None:
    """conventions.md's fractions sum to 0.97: the layers use them normalised.

    Turbulence adds as r0^(-5/3), so the layers' r0 must combine to the
    configured 0.165 m; the raw fractions would give an r0 1.8 % too large
    (2026-12-15 mutation audit of sim_bench (round 2), AT2).
    """
    import sim_bench.atmosphere as atm

    seen_r0_m: list[float] = []
    real = atm.fft_phase_screen

    def recording(rng: np.random.Generator, **kw: float) -> npt.NDArray[np.float64]:
        seen_r0_m.append(float(kw["r0_m"]))
        return real(rng, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(atm, "fft_phase_screen", recording)
    cfg = AtmosphereConfig()
    LayeredAtmosphere(cfg, pupil_px=16, pixel_m=0.7, rng=np.random.default_rng(0))
    assert len(seen_r0_m) == sum(1 for f in cfg.fractions if f > 0)
    combined_r0_m = sum(r0 ** (-5.0 / 3.0) for r0 in seen_r0_m) ** (-3.0 / 5.0)
    assert combined_r0_m == pytest.approx(cfg.r0_m, rel=1e-9)


def test_psd_and_covariance_agree_with_kolmogorov_limit() -> None:
    # The PSD integrates to the covariance at 0 (the two constants are independent code).
    total = scipy.integrate.quad(
        lambda f: 2 * math.pi * f * von_karman_psd(f, r0_m=1.0, L0_m=75.0), 0, np.inf, limit=500
    )[0]
    assert total == pytest.approx(float(von_karman_covariance(0.0, r0_m=1.0, L0_m=75.0)), rel=1e-4)
    # r << L0: D(r) -> 6.88 (r / r0)^(5/3) (1 - 1.485 (r / L0)^(1/3)), the
    # leading outer-scale correction.
    r = np.array([0.01, 0.05, 0.2])
    d = von_karman_structure_function(r, r0_m=0.2, L0_m=1e5)
    kolmogorov = 6.8839 * (r / 0.2) ** (5 / 3)
    np.testing.assert_allclose(d, kolmogorov * (1 - 1.485 * (r / 1e5) ** (1 / 3)), rtol=1e-3)


def test_fft_screen_structure_function_matches_von_karman() -> None:
    # 80 screens of 64 px (17 cm pixels). Measured ratios to theory: 0.92 at
    # 1 px (power above the grid's Nyquist frequency is missing, as in any
    # sampled screen), 0.99-1.03 at 2-16 px with ~2 % standard error.
    rng = np.random.default_rng(11)
    n, pixel_m = 64, D_M / 64
    acc = np.zeros(LAGS_PX.size)
    for _ in range(80):
        acc += structure_function(
            fft_phase_screen(rng, n_px=n, pixel_m=pixel_m, r0_m=1.0, L0_m=75.0)
        )
    ratio = acc / 80 / von_karman_structure_function(LAGS_PX * pixel_m, r0_m=1.0, L0_m=75.0)
    assert 0.85 < ratio[0] < 1.0
    np.testing.assert_allclose(ratio[1:], 1.0, atol=0.1)


def test_low_order_zernike_variances_include_the_outer_scale() -> None:
    # Tilt variance with L0 = 75 m is 0.128 (D/r0)^(5/3), 3.5x below Kolmogorov's
    # 0.448; focus/astigmatism 0.0205 vs 0.0232. Measured ratios to theory for 8
    # seeds of 300 screens: tilt 0.87-1.04, n = 2 0.88-1.05 (this seed: 1.04,
    # 0.88); the tolerance is 20 %.
    rng = np.random.default_rng(5)
    n = 64
    r0_m = 0.165
    rho, _ = polar_grid(n_px=n)
    disk = (rho <= 1.0).astype(np.float64)
    proj = ModeProjector(basis=zernike_basis(range(1, 7), n_px=n), weights=disk)
    coeffs = np.array(
        [
            proj.coefficients(fft_phase_screen(rng, n_px=n, pixel_m=D_M / n, r0_m=r0_m, L0_m=75.0))
            for _ in range(300)
        ]
    )
    tilt = np.mean(coeffs[:, 1:3] ** 2)
    second = np.mean(coeffs[:, 3:6] ** 2)
    tilt_vk = zernike_variance(1, d_m=D_M, r0_m=r0_m, L0_m=75.0)
    tilt_kolmogorov = 0.448 * (D_M / r0_m) ** (5 / 3)
    second_vk = zernike_variance(2, d_m=D_M, r0_m=r0_m, L0_m=75.0)
    assert tilt == pytest.approx(tilt_vk, rel=0.2)
    assert tilt < 0.5 * tilt_kolmogorov
    assert second == pytest.approx(second_vk, rel=0.2)


@pytest.mark.parametrize("direction_rad", [0.0, math.pi / 4])
def test_extended_screen_structure_function(direction_rad: float) -> None:
    # Sample the autoregressive extension far beyond the initial screen, at
    # integer-pixel shifts (no interpolation): 120 windows 40 px apart. Measured
    # ratios 1.00-1.02 (direction 0) and 1.01-1.04 (pi/4) at 1-16 px; the
    # tolerance is 12 %.
    rng = np.random.default_rng(7)
    n = 48
    pixel_m = D_M / n
    shift_px = 40
    speed = shift_px * pixel_m * math.hypot(1.0, math.tan(direction_rad))  # m per "second"
    atm = LayeredAtmosphere(one_layer(speed, direction_rad), pupil_px=n, pixel_m=pixel_m, rng=rng)
    to_rad = 2 * math.pi / 500e-9
    acc = np.zeros(LAGS_PX.size)
    n_samples = 120
    for k in range(n_samples):
        acc += structure_function(atm.opd_m(float(k + 2)) * to_rad)
    theory = von_karman_structure_function(LAGS_PX * pixel_m, r0_m=0.165, L0_m=75.0)
    np.testing.assert_allclose(acc / n_samples / theory, 1.0, atol=0.12)


@pytest.mark.parametrize(
    ("vx_px", "vy_px"), [(3, 0), (-2, 0), (2, 1), (-1, 2), (-3, -2), (0, -2), (1, -1)]
)
def test_frozen_flow_is_an_exact_shift(vx_px: int, vy_px: int) -> None:
    # Integer shifts per step (no interpolation): opd(t + dt)(x) = opd(t)(x - v dt),
    # over 150 steps that move far past the initial screen (every new column
    # or row is an extension, so continuity across extensions is tested too).
    n = 40
    pixel_m = D_M / n
    rng = np.random.default_rng(3)
    speed = math.hypot(vx_px, vy_px) * pixel_m
    atm = LayeredAtmosphere(
        one_layer(speed, math.atan2(vy_px, vx_px)), pupil_px=n, pixel_m=pixel_m, rng=rng
    )
    series = atm.opd_series_m(0.0, 150, 1.0)
    sy, sx = vy_px, vx_px
    later = series[1:, max(sy, 0) : n + min(sy, 0), max(sx, 0) : n + min(sx, 0)]
    earlier = series[:-1, max(-sy, 0) : n + min(-sy, 0), max(-sx, 0) : n + min(-sx, 0)]
    np.testing.assert_allclose(later, earlier, rtol=0, atol=1e-6 * np.abs(series).max())
    assert np.std(series[-1] - series[0]) > 0.1 * np.std(series[0])  # it did move


def test_subpixel_position_is_bilinear() -> None:
    # Along x alone, half a pixel is the mean of the two neighbouring pixels.
    n = 32
    pixel_m = D_M / n
    atm = LayeredAtmosphere(
        one_layer(pixel_m, 0.0), pupil_px=n, pixel_m=pixel_m, rng=np.random.default_rng(1)
    )
    a, half, b = atm.opd_m(10.0), atm.opd_m(10.5), atm.opd_m(11.0)
    np.testing.assert_allclose(half, 0.5 * (a + b), rtol=0, atol=1e-6 * np.abs(a).max())


def test_no_wrap_around_over_long_runs() -> None:
    # After the wind has carried the screen by many screen widths, and in
    # particular by exactly the FFT period of the initial screen (where a
    # periodic screen would repeat itself), the OPD is unrelated to the start:
    # mean((a - b)^2) / (var a + var b) is ~1 for independent maps, 0 for a
    # repeat. Nearby times stay correlated.
    n = 48
    pixel_m = D_M / n
    rng = np.random.default_rng(9)
    atm = LayeredAtmosphere(one_layer(pixel_m, 0.0), pupil_px=n, pixel_m=pixel_m, rng=rng)
    proj = ModeProjector(basis=zernike_basis([1, 2, 3], n_px=n), weights=np.ones((n, n)))

    def decorrelation(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
        a, b = proj.remove(a), proj.remove(b)
        return float(np.mean((a - b) ** 2) / (np.var(a) + np.var(b)))

    n_fft = 128  # next power of two >= 2 x (48 + 5) px
    start = atm.opd_m(0.0)
    assert decorrelation(start, atm.opd_m(1.0)) < 0.15
    far = [atm.opd_m(float(n_fft * k)) for k in (1, 2, 3)]  # 1 px/s along x
    assert min(decorrelation(start, f) for f in far) > 0.6


def test_time_must_not_go_back_and_series_matches_single_calls() -> None:
    n = 32
    pixel_m = D_M / n
    cfg = AtmosphereConfig()
    a = LayeredAtmosphere(cfg, pupil_px=n, pixel_m=pixel_m, rng=np.random.default_rng(2))
    b = LayeredAtmosphere(cfg, pupil_px=n, pixel_m=pixel_m, rng=np.random.default_rng(2))
    series = a.opd_series_m(0.5, 4, 0.01)
    singles = np.stack([b.opd_m(0.5 + 0.01 * k) for k in range(4)])
    np.testing.assert_allclose(series, singles, rtol=1e-6, atol=0)
    assert series.dtype == np.float32 and singles.dtype == np.float64
    with pytest.raises(ValueError, match="time must not go back"):
        a.opd_m(0.1)
    # OPD is metres at every wavelength: r0 = 0.165 m over 11 m gives ~um RMS.
    assert 0.3e-6 < float(np.std(series[0])) < 5e-6


def test_long_run_stays_stationary() -> None:
    # 30,000 px (6.8 km at 23 cm pixels) of extension: the screen neither
    # decays nor grows. The last 100 of 200 windows, 150 px apart, keep the
    # von Karman structure function within 15 % at 2-16 px (measured 1.02).
    n = 48
    pixel_m = D_M / n
    atm = LayeredAtmosphere(
        one_layer(150 * pixel_m, 0.0), pupil_px=n, pixel_m=pixel_m, rng=np.random.default_rng(21)
    )
    to_rad = 2 * math.pi / 500e-9
    late = [structure_function(atm.opd_m(float(k)) * to_rad) for k in range(200)][100:]
    theory = von_karman_structure_function(LAGS_PX * pixel_m, r0_m=0.165, L0_m=75.0)
    np.testing.assert_allclose(np.mean(late, axis=0)[1:] / theory[1:], 1.0, atol=0.15)
