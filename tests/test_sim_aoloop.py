"""The closed LGS AO loop: WFS, DM, reconstructor and the loop's physics."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest
from pydantic import ValidationError

from sim_bench.aoloop import AOLoop, AOLoopConfig, calibrate, slope_noise_rad, time_loop
from sim_bench.atmosphere import AtmosphereConfig, LayeredAtmosphere
from sim_bench.dm import DeformableMirror
from sim_bench.pupil import Pupil, keck_pupil
from sim_bench.wfs import ShackHartmann
from sim_bench.zernike import ModeProjector, zernike_basis

H_BAND_M = 1.654e-6
N_PX = 160
N_STEPS = 500
SETTLE = 100  # steps discarded while the loop closes (integrator time ~4 steps)


@dataclass(frozen=True)
class ClosedLoopRun:
    pupil: Pupil
    residual_m: npt.NDArray[np.float32]  # (N_STEPS, n, n), PTT removed
    open_loop_m: npt.NDArray[np.float32]  # the same atmosphere, same times
    loop: AOLoop


@pytest.fixture(scope="module")
def run() -> ClosedLoopRun:
    pupil = keck_pupil(n_px=N_PX)
    cfg = AtmosphereConfig()
    atm = LayeredAtmosphere(cfg, pupil_px=N_PX, pixel_m=pupil.pixel_m, rng=np.random.default_rng(4))
    loop = AOLoop(AOLoopConfig(), atmosphere=atm, pupil=pupil, rng=np.random.default_rng(5))
    residual = loop.run(N_STEPS)
    # Same seed, same times: the open-loop OPD the loop saw.
    replay = LayeredAtmosphere(
        cfg, pupil_px=N_PX, pixel_m=pupil.pixel_m, rng=np.random.default_rng(4)
    )
    open_loop = replay.opd_series_m(0.0, N_STEPS, loop.dt_s)
    return ClosedLoopRun(pupil=pupil, residual_m=residual, open_loop_m=open_loop, loop=loop)


def weighted_rms(opd: npt.NDArray[np.floating], weights: npt.NDArray[np.floating]) -> float:
    """Pupil-weighted RMS over all maps of a stack (m)."""
    w = weights / weights.sum()
    return float(np.sqrt(np.mean(np.sum(np.asarray(opd, np.float64) ** 2 * w, axis=(-2, -1)))))


def test_config_requires_fried_geometry() -> None:
    with pytest.raises(ValidationError, match="Fried"):
        AOLoopConfig(n_actuators=20)
    with pytest.raises(ValidationError, match="gain"):
        AOLoopConfig(gain=0.0)


def test_wfs_measures_gradients_exactly() -> None:
    pupil = keck_pupil(n_px=80)
    wfs = ShackHartmann(
        amplitude=pupil.amplitude, pixel_m=pupil.pixel_m, n_lenslets=20, valid_threshold=0.5
    )
    yy, xx = np.mgrid[:80, :80] * pupil.pixel_m
    # A plane: every valid subaperture sees its gradient (rad = m/m).
    s = wfs.slopes((3e-7 * xx - 1e-7 * yy).astype(np.float32))
    np.testing.assert_allclose(s[: wfs.n_valid], 3e-7, rtol=1e-4)
    np.testing.assert_allclose(s[wfs.n_valid :], -1e-7, rtol=1e-4)
    # A parabola: the mean x-gradient over a fully lit subaperture is 2a x at
    # its centre (pixels 4s..4s+3, centre 4s + 1.5).
    centre_m = (4 * np.arange(20) + 1.5) * pupil.pixel_m
    expect = np.broadcast_to(2 * 1e-7 * centre_m[None, :], (20, 20)).ravel()[wfs.valid]
    full = wfs.illumination.ravel()[wfs.valid] > 0.999
    got = wfs.slopes_stack((1e-7 * xx**2)[None])[0, : wfs.n_valid]
    assert full.sum() > 40  # gaps and spiders grey most subapertures
    np.testing.assert_allclose(got[full], expect[full], rtol=1e-3)
    # Invalid (dark) subapertures are left out: the Keck hexagon lights ~250 of 400.
    assert 200 < wfs.n_valid < 320


def test_dm_influence_and_fried_geometry() -> None:
    n = 160
    d_m = 10.949 / 20
    dm = DeformableMirror(n_px=n, pixel_m=10.949 / n, n_actuators=21, pitch_m=d_m, coupling=0.15)
    poke = np.zeros(441)
    poke[10 * 21 + 10] = 1.0  # the central actuator, at the grid centre
    surface = dm.surface_m(poke)
    x_m = (np.arange(n) - (n - 1) / 2) * 10.949 / n
    # Peak 1 at the actuator, 15 % one pitch away (sampled at pixel centres).
    centre = np.argmin(np.abs(x_m))
    one_pitch = np.argmin(np.abs(x_m - d_m))
    expected = 0.15 ** ((x_m[one_pitch] / d_m) ** 2) * 0.15 ** ((x_m[centre] / d_m) ** 2)
    assert surface[centre, one_pitch] == pytest.approx(expected, rel=1e-5)
    assert surface.max() == pytest.approx(0.15 ** (2 * (x_m[centre] / d_m) ** 2), rel=1e-5)
    # Separable product == explicit sum of 2-D influence functions.
    rng = np.random.default_rng(0)
    c = rng.normal(size=441)
    b = dm.basis_1d
    explicit = np.einsum("ya,xb,ab->yx", b, b, c.reshape(21, 21))
    np.testing.assert_allclose(surface := dm.surface_m(c), explicit, rtol=0, atol=1e-5)
    assert surface.dtype == np.float32


def test_reconstructor_inverts_dm_shapes_and_ignores_low_orders(run: ClosedLoopRun) -> None:
    loop = run.loop
    rng = np.random.default_rng(1)
    modes = zernike_basis([2, 3, 4], n_px=N_PX)
    recon = loop._gain_recon.astype(np.float64) / loop.config.gain
    # Tip, tilt and focus produce no command at all.
    low_slopes = loop.wfs.slopes_stack(modes * 1e-7)
    low_cmd = recon @ low_slopes.T
    assert np.max(np.abs(low_cmd)) < 1e-6 * 1e-7
    # A smooth high-order DM shape inside the pupil is reconstructed: the
    # surface rebuilt from the reconstructed commands matches it to < 15 %.
    w = run.pupil.amplitude
    grid = rng.normal(0, 50e-9, size=(21, 21))
    kernel = np.exp(-0.5 * (np.arange(-3, 4) / 1.5) ** 2)
    for axis in (0, 1):
        grid = np.apply_along_axis(np.convolve, axis, grid, kernel, mode="same")
    ay, ax = np.mgrid[:21, :21] - 10
    c = np.where(np.hypot(ay, ax) <= 7, grid, 0.0).ravel()
    overlaps = loop.dm.mode_overlaps(zernike_basis([1, 2, 3, 4], n_px=N_PX) * w)
    c -= np.linalg.pinv(overlaps) @ (overlaps @ c)
    shape = loop.dm.surface_m(c)
    back = loop.dm.surface_m(recon @ loop.wfs.slopes(shape).astype(np.float64))
    err = weighted_rms(back - shape, w) / weighted_rms(shape, w)
    assert err < 0.15
    # Commands stay orthogonal (pupil-weighted) to piston, tip, tilt and focus.
    assert np.max(np.abs(overlaps @ loop.commands_m)) < 1e-4 * np.max(
        np.abs(overlaps) @ np.abs(loop.commands_m)
    )


def test_lag_one_applies_a_measurement_two_steps_later() -> None:
    pupil = keck_pupil(n_px=80)
    calibration = calibrate(AOLoopConfig(), pupil)  # shared: lag is not part of it
    for lag, first_nonzero in ((0, 1), (1, 2), (3, 4)):
        atm = LayeredAtmosphere(
            AtmosphereConfig(), pupil_px=80, pixel_m=pupil.pixel_m, rng=np.random.default_rng(0)
        )
        loop = AOLoop(
            AOLoopConfig(lag_steps=lag, wfs_noise=False),
            atmosphere=atm,
            pupil=pupil,
            rng=np.random.default_rng(0),
            calibration=calibration,
        )
        # commands_m after k steps are the commands the DM holds at step k.
        held: list[bool] = []
        for _ in range(first_nonzero + 1):
            held.append(bool(np.any(loop.commands_m != 0)))
            loop.step()
        held.append(bool(np.any(loop.commands_m != 0)))
        assert held.index(True) == first_nonzero


def test_calibration_is_checked_against_config_and_pupil() -> None:
    pupil = keck_pupil(n_px=80)
    calibration = calibrate(AOLoopConfig(), pupil)
    atm = LayeredAtmosphere(
        AtmosphereConfig(), pupil_px=80, pixel_m=pupil.pixel_m, rng=np.random.default_rng(0)
    )
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="svd_rcond"):
        AOLoop(
            AOLoopConfig(svd_rcond=0.1),
            atmosphere=atm,
            pupil=pupil,
            rng=rng,
            calibration=calibration,
        )
    other = Pupil(
        amplitude=np.ones((80, 80), np.float32), pixel_m=pupil.pixel_m, diameter_m=pupil.diameter_m
    )
    with pytest.raises(ValueError, match="another pupil"):
        AOLoop(AOLoopConfig(), atmosphere=atm, pupil=other, rng=rng, calibration=calibration)


def test_slope_noise_follows_the_photon_budget() -> None:
    pupil = keck_pupil(n_px=80)
    wfs = ShackHartmann(
        amplitude=pupil.amplitude, pixel_m=pupil.pixel_m, n_lenslets=20, valid_threshold=0.5
    )
    bright = slope_noise_rad(AOLoopConfig(lgs_magnitude=8.0), wfs)
    faint = slope_noise_rad(AOLoopConfig(lgs_magnitude=13.0), wfs)
    # 5 magnitudes = 100x fewer photons = 10x the centroid noise.
    np.testing.assert_allclose(faint / bright, 10.0, rtol=1e-9)
    # A full subaperture at magnitude 8: N = 9e9 * 10^-3.2 * 0.2997 m^2 * 0.5 / 1000 = 851
    # photons; spot FWHM hypot(1.0", 589 nm / 0.547 m = 0.222") = 1.024"; sigma = 0.435"
    # / sqrt(851) = 0.0149" = 7.2e-8 rad.
    full = wfs.subaperture_area_m2 == wfs.subaperture_area_m2.max()
    assert bright[full][0] == pytest.approx(0.01491 * math.pi / 180 / 3600, rel=0.01)


def test_closed_loop_residual_rms_is_in_the_error_budget(run: ClosedLoopRun) -> None:
    # Expected high-order residual (focus, piston, tip and tilt removed):
    # fitting 0.23-0.28 (d/r0)^(5/3) rad^2 -> 103-114 nm (d = 0.547 m, r0 =
    # 0.165 m); aliasing 40-60 nm; servo lag (f_G = 43 Hz at 500 nm vs a
    # ~40 Hz error-rejection bandwidth, only partly within the DM's band)
    # 40-85 nm; photon noise at magnitude 8, 20-30 nm. In quadrature: 120-160 nm;
    # the test allows 105-175 nm. Measured: 134-137 nm (3 seeds, 900 steps).
    w = run.pupil.amplitude
    proj = ModeProjector(basis=zernike_basis([1, 2, 3, 4], n_px=N_PX), weights=w)
    closed = weighted_rms(proj.remove(run.residual_m[SETTLE:]), w)
    open_ = weighted_rms(proj.remove(run.open_loop_m[SETTLE:]), w)
    assert 105e-9 < closed < 175e-9
    assert open_ > 4 * closed  # the high orders are strongly reduced


def test_focus_is_left_uncorrected(run: ClosedLoopRun) -> None:
    w = run.pupil.amplitude
    ptt_focus = ModeProjector(basis=zernike_basis([1, 2, 3, 4], n_px=N_PX), weights=w)
    closed_all = ptt_focus.coefficients(run.residual_m)
    closed = closed_all[:, 3]
    open_ = ptt_focus.coefficients(run.open_loop_m)[:, 3]
    # Piston, tip and tilt are gone from the residual; focus is not touched.
    assert np.max(np.abs(closed_all[:, :3])) < 1e-3 * float(np.sqrt(np.mean(open_**2)))
    # Step by step the residual focus is the atmosphere's (the DM shape is
    # orthogonal to focus); hence the same RMS, while the loop is closed.
    rms_open = float(np.sqrt(np.mean(open_**2)))
    np.testing.assert_allclose(closed, open_, rtol=0, atol=0.01 * rms_open)
    assert float(np.sqrt(np.mean(closed**2))) == pytest.approx(rms_open, rel=0.02)
    # Astigmatism and coma, by contrast, are corrected by > 3x.
    mid = ModeProjector(basis=zernike_basis(range(1, 11), n_px=N_PX), weights=w)
    c_closed = mid.coefficients(run.residual_m[SETTLE:])[:, 4:10]
    c_open = mid.coefficients(run.open_loop_m[SETTLE:])[:, 4:10]
    assert np.sqrt(np.mean(c_open**2)) > 3 * np.sqrt(np.mean(c_closed**2))


def test_long_exposure_strehl_of_the_residual_through_the_propagator(run: ClosedLoopRun) -> None:
    # The H-band long-exposure Strehl of the focus-free residual, 40 frames spread
    # over the run, imaged by the simulator's own propagator (the on-axis pixel,
    # point-sampled, against the unaberrated one). It must equal the exact
    # on-axis value |sum A exp(i phi)|^2 / (sum A)^2 of each frame: that checks
    # the propagator on the loop's real residuals. The error budget (previous
    # test) puts it at 0.3-0.9, a partially corrected H-band PSF; and a
    # near-Gaussian residual follows Marechal exp(-sigma^2) to within a few %
    # (measured ratio 1.002-1.005, 3 seeds), which fails for a residual
    # dominated by a few large modes (the uncorrected low orders).
    from sim_bench.propagation import MFTPropagator, nyquist_pixscale_arcsec

    w = run.pupil.amplitude.astype(np.float64)
    proj = ModeProjector(basis=zernike_basis([1, 2, 3, 4], n_px=N_PX), weights=w)
    frames = proj.remove(run.residual_m[SETTLE::10].astype(np.float64))
    prop = MFTPropagator(
        pupil=run.pupil,
        wavelength_m=H_BAND_M,
        pixscale_arcsec=nyquist_pixscale_arcsec(H_BAND_M, run.pupil.diameter_m) / 2,
        frame_shape=(5, 5),
    )
    assert prop.q == 1
    perfect = float(prop.psf(np.zeros((N_PX, N_PX), dtype=np.float32))[2, 2])
    per_frame = prop.psf(frames.astype(np.float32))[:, 2, 2].astype(np.float64) / perfect
    phasor = np.exp(2j * np.pi * frames / H_BAND_M)
    exact = np.abs((w * phasor).sum(axis=(1, 2))) ** 2 / w.sum() ** 2
    np.testing.assert_allclose(per_frame, exact, rtol=2e-3)
    strehl = float(per_frame.mean())
    assert 0.3 < strehl < 0.9
    sigma2_rad2 = (2 * np.pi * weighted_rms(frames, w) / H_BAND_M) ** 2
    assert strehl == pytest.approx(math.exp(-sigma2_rad2), rel=0.04)


def test_time_loop_times_exactly_the_requested_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    # a clock that reads the number of loop steps taken: one "second" per step, so
    # the result is 1 exactly when the 20 warm-up steps stay outside the timed part
    steps = {"n": 0}
    real = AOLoop._advance

    def counted(self: AOLoop, out: npt.NDArray[np.float32]) -> None:
        steps["n"] += 1
        real(self, out)

    monkeypatch.setattr(AOLoop, "_advance", counted)
    assert time_loop(80, 5, clock=lambda: float(steps["n"])) == 1.0
    assert steps["n"] == 20 + 5
    with pytest.raises(ValueError, match="n_steps"):
        time_loop(80, 0)
