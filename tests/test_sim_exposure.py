"""Scenarios, batches, ramps and the live stream: labels, photometry, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from service.sodium import sodium_focus_nm
from service.window import preprocess
from sim_bench.exposure import ExposureRenderer, shared_pupil, simulate_batch
from sim_bench.ramp import (
    ramp_focus_values_nm,
    ramp_preset,
    simulate_ramp_background,
    simulate_ramp_step,
)
from sim_bench.scenarios import SCENARIOS, CameraConfig, ScenarioConfig, scenario
from sim_bench.stream import ExposureStream
from sim_bench.zernike import ModeProjector, zernike_basis


def _perfect(name: str, **kw: object) -> ScenarioConfig:
    """Scenario ``name`` with a perfect AO loop and short batches (fast)."""
    base = scenario(name)
    args = {"residual": "none", "steps_per_batch": 80, "discard_steps": 0} | kw
    return base.model_copy(update=args)


def test_table2() -> None:
    assert SCENARIOS == ("S1", "S2", "S3", "S4", "S5", "S6", "S7", "S8")
    for name in SCENARIOS:
        s = scenario(name)
        i = int(name[1])
        assert s.n_exposures == (13_500 if i <= 4 else 8_800)
        assert s.camera.band == "H" and s.camera.magnitude == (13.0 if i <= 4 else 15.0)
        noisy = i % 2 == 0
        assert s.camera.photon_noise is noisy and s.camera.read_noise_e == (5.0 if noisy else 0)
        assert s.camera.sampling_nyquist == pytest.approx(1.0 if i in (1, 2, 5, 6) else 1 / 3)
        assert s.exposures_per_batch == 100
        ny, nx = s.camera.frame_shape
        assert ny == nx and ny % 2 == 1 and ny * s.camera.pixel_arcsec >= 1.5
    with pytest.raises(ValueError, match="S1, S2"):
        scenario("S9")


def test_camera_validation() -> None:
    with pytest.raises(ValueError, match="exactly one"):
        CameraConfig(
            magnitude=13,
            photon_noise=False,
            read_noise_e=0,
            sampling_nyquist=1,
            pixscale_arcsec=0.05,
        )
    with pytest.raises(ValueError, match=r"1\.5 arcsec"):
        CameraConfig(
            magnitude=13, photon_noise=False, read_noise_e=0, pixscale_arcsec=0.05, frame_px=21
        )
    with pytest.raises(ValueError, match="multiple"):
        scenario("S1").model_copy(update={}).model_validate(
            scenario("S1").model_dump() | {"steps_per_batch": 1035}
        )


@pytest.mark.parametrize("mode", [0, 1, 2, 3, 4])
def test_camera_refuses_a_removed_diversity_mode(mode: int) -> None:
    # Noll 1-4 are fitted and removed (focus is the label); a diversity there
    # would leave the label projector's basis degenerate.
    base = {"magnitude": 13, "photon_noise": False, "read_noise_e": 0, "sampling_nyquist": 1}
    with pytest.raises(ValidationError) as err:
        CameraConfig.model_validate(base | {"diversity_mode": mode})
    (error,) = err.value.errors()
    assert error["loc"] == ("diversity_mode",)
    assert "not removed, Noll j >= 5" in error["msg"] and "\n" not in error["msg"]
    assert CameraConfig.model_validate(base | {"diversity_mode": 5}).diversity_mode == 5


def test_batch_labels_and_determinism() -> None:
    cfg = _perfect("S4")
    a = simulate_batch(cfg, batch_index=3, seed=11)
    b = simulate_batch(cfg, batch_index=3, seed=11)
    c = simulate_batch(cfg, batch_index=4, seed=11)
    assert a.frames.shape == (8, 33, 33) and a.frames.dtype == np.uint16
    assert a.backgrounds.shape == (cfg.backgrounds_per_batch, 33, 33)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.table["FOCUSNM"], b.table["FOCUSNM"])
    assert not np.array_equal(a.table["FOCUSNM"], c.table["FOCUSNM"])
    t = a.table
    assert set(t) >= {"FOCUSNM", "ASTIGNM", "SODIUMKM", "BATCH", "SEED", "TIME"}
    assert np.all((t["SODIUMKM"] >= 88) & (t["SODIUMKM"] <= 92))
    np.testing.assert_allclose(t["FOCUSNM"], sodium_focus_nm(t["SODIUMKM"] * 1e3))
    np.testing.assert_allclose(t["ASTIGNM"], 200.0)
    assert np.all(t["BATCH"] == 3) and np.all(t["SEED"] == 11)
    np.testing.assert_allclose(np.diff(t["TIME"]), 0.01)
    h = a.header
    assert h.imagetyp == "OBJECT" and h.band == "H" and h.exptime_s == 0.01
    assert h.pixscale_arcsec == pytest.approx(cfg.camera.pixel_arcsec)
    assert h.mag == 13.0 and h.rdnoise_e == 5.0 and h.gain_e_per_adu == 2.0


def test_astig_label_is_the_diversity_plus_the_residuals_own() -> None:
    """ASTIGNM: the diversity mode's coefficient seen by the camera, mean over the steps."""
    cfg = scenario("S4")
    pupil = shared_pupil(cfg.pupil_px)
    renderer = ExposureRenderer(camera=cfg.camera, pupil=pupil)
    k = cfg.camera.steps_per_exposure
    z = zernike_basis([1, 3, 4, 6, 7], n_px=pupil.n_px, diameter_m=pupil.diameter_m)
    zero = np.zeros((k, pupil.n_px, pupil.n_px))
    assert renderer.diversity_mode_nm(zero) == pytest.approx(200.0, abs=1e-9)
    # 30 nm of Z6 on average (ramping 0..60 nm over the steps) with piston, tilt,
    # focus and coma beside it: only the Z6 part counts
    steps = np.stack(
        [
            (60e-9 * i / (k - 1)) * z[3] + 1e-7 * z[0] + 5e-8 * z[1] + 2e-7 * z[2] + 4e-8 * z[4]
            for i in range(k)
        ]
    )
    assert renderer.diversity_mode_nm(steps) == pytest.approx(230.0, abs=0.05)
    # on a closed-loop batch the label scatters around the diversity
    res = simulate_batch(cfg.model_copy(update={"steps_per_batch": 230}), batch_index=0, seed=2)
    astig = res.table["ASTIGNM"]
    assert astig.std() > 1.0 and abs(astig.mean() - 200.0) < 30.0


def test_diversity_range_draws_one_diversity_per_batch() -> None:
    fixed = _perfect("S4")
    cfg = fixed.model_copy(update={"diversity_range_nm": (130.0, 230.0)})
    a = simulate_batch(cfg, batch_index=3, seed=11)
    b = simulate_batch(cfg, batch_index=4, seed=11)
    d_a = a.table["DIVERSNM"]
    assert np.all(d_a == d_a[0]) and 130.0 <= d_a[0] <= 230.0
    assert b.table["DIVERSNM"][0] != d_a[0]
    # a perfect loop has no Z6 of its own: the label is the batch's diversity
    np.testing.assert_allclose(a.table["ASTIGNM"], d_a, atol=1e-6)
    # the other draws are those of the fixed-diversity batch; only the optics differ
    ref = simulate_batch(fixed, batch_index=3, seed=11)
    assert "DIVERSNM" not in ref.table
    np.testing.assert_array_equal(a.table["FOCUSNM"], ref.table["FOCUSNM"])
    assert not np.array_equal(a.frames, ref.frames)
    # and the same diversity as a fixed camera gives the same frames
    same = fixed.model_copy(
        update={"camera": fixed.camera.model_copy(update={"diversity_nm": float(d_a[0])})}
    )
    np.testing.assert_array_equal(simulate_batch(same, batch_index=3, seed=11).frames, a.frames)


def test_frames_hold_the_photometric_flux() -> None:
    # Noiseless: frame - bias, in e-, sums to photons * window fraction.
    cfg = _perfect("S3")
    res = simulate_batch(cfg, batch_index=0, seed=1)
    cam = cfg.camera
    assert res.frames.dtype == np.float32
    renderer = ExposureRenderer(camera=cam, pupil=shared_pupil(cfg.pupil_px))
    frac = renderer.window_fraction
    flux_e = (res.frames.astype(np.float64) - cam.bias_adu).sum(axis=(1, 2)) * cam.gain_e_per_adu
    # Defocus moves a little light out of the window, never into it.
    assert np.all(flux_e <= cam.photons_per_exposure * 1.0001)
    assert np.all(flux_e > 0.9 * cam.photons_per_exposure * frac)
    np.testing.assert_allclose(res.backgrounds, cam.bias_adu)
    # The label is exact: frame i is the PSF of exactly its FOCUSNM.
    i = 2
    steps = np.zeros((cam.steps_per_exposure, cfg.pupil_px, cfg.pupil_px), dtype=np.float32)
    e = renderer.electrons(steps, float(res.table["FOCUSNM"][i]))
    np.testing.assert_allclose(res.frames[i], e / cam.gain_e_per_adu + cam.bias_adu, rtol=1e-5)


def test_noisy_photon_count_matches_formula() -> None:
    cfg = _perfect("S2", steps_per_batch=400)
    res = simulate_batch(cfg, batch_index=0, seed=5)
    cam = cfg.camera
    flux_e = (res.frames.astype(np.float64) - res.backgrounds.mean()).sum(axis=(1, 2))
    flux_e *= cam.gain_e_per_adu
    frac = ExposureRenderer(camera=cam, pupil=shared_pupil(160)).window_fraction
    # Poisson + read noise over 97^2 px: about 2 % per frame, 0.3 % on the mean of 40.
    assert abs(flux_e.mean() / (cam.photons_per_exposure * frac) - 1) < 0.03


def test_focus_substitution_replaces_residual_focus() -> None:
    cam = scenario("S3").camera
    pupil = shared_pupil(160)
    renderer = ExposureRenderer(camera=cam, pupil=pupil)
    js = [1, 2, 3, 4, 6, 7]
    z = zernike_basis(js, n_px=160)
    residual = 50e-9 * z[0] + 80e-9 * z[1] + 300e-9 * z[3] + 40e-9 * z[5]
    opd = renderer.aberrated_opd_m(residual[np.newaxis].astype(np.float32), -150.0)
    coeffs = ModeProjector(basis=z, weights=pupil.amplitude).coefficients(opd[0]) * 1e9
    # Piston and x tilt gone, focus exactly the substituted value, diversity
    # added, coma kept; the y tilt that coma carries on the obscured pupil is
    # removed with tip/tilt (tip and tilt are removed from the simulation).
    np.testing.assert_allclose(coeffs[[0, 1, 3, 4, 5]], [0.0, 0.0, -150.0, 200.0, 40.0], atol=0.05)
    assert abs(coeffs[2]) > 1.0


def test_polychromatic_fills_the_dark_ring() -> None:
    # Over the H band the rings of the Airy-like pattern scale with lambda and
    # blur: the first dark ring of the monochromatic PSF fills in, while the
    # light in the window stays the star's.
    mono = scenario("S1").camera
    poly = mono.model_copy(update={"n_wavelengths": 5})
    assert poly.wavelengths_m[2] == pytest.approx(mono.wavelength_m)
    assert poly.wavelengths_m[-1] - poly.wavelengths_m[0] == pytest.approx(0.8 * 0.29e-6)
    zeros = np.zeros((1, 160, 160), dtype=np.float32)
    cuts = []
    for cam in (mono, poly):
        cam = cam.model_copy(update={"diversity_nm": 0.0})
        renderer = ExposureRenderer(camera=cam, pupil=shared_pupil(160))
        img = renderer.electrons(zeros, 0.0)
        c = img.shape[0] // 2
        cuts.append(img[c, c : c + 9] / img[c, c])  # along +x from the peak
        # the star's light that falls in the window (noiseless frames: exactly)
        assert 0.97 < renderer.window_fraction < 0.985
        assert img.sum() == pytest.approx(
            cam.photons_per_exposure * renderer.window_fraction, rel=1e-4
        )
    dark = 2 + int(np.argmin(cuts[0][2:]))  # the darkest pixel of the first rings
    assert cuts[1][dark] > 2.0 * cuts[0][dark]
    with pytest.raises(ValueError, match="odd"):
        mono.model_validate(mono.model_dump() | {"n_wavelengths": 2})


def test_ramp_presets_and_steps() -> None:
    t1, t2 = ramp_preset("T1"), ramp_preset("T2")
    assert (t1.camera.band, t1.camera.magnitude, t2.camera.magnitude) == ("K", 11.2, 12.3)
    assert t1.camera.pixel_arcsec == 0.05
    values = ramp_focus_values_nm(t1)
    assert len(values) == 61 and values[0] == -300 and values[-1] == 300
    assert len(ramp_focus_values_nm(t1.model_copy(update={"step_nm": 20.0}))) == 31
    with pytest.raises(ValueError, match="T1, T2"):
        ramp_preset("T3")
    cfg = t1.model_copy(update={"shots_per_step": 3})
    shots, focus = simulate_ramp_step(cfg, step_index=0, seed=2)
    again, _ = simulate_ramp_step(cfg, step_index=0, seed=2)
    assert shots.shape == (3, 41, 41) and shots.dtype == np.uint16 and focus == -300.0
    np.testing.assert_array_equal(shots, again)
    bg = simulate_ramp_background(cfg, seed=2)
    assert bg.shape == (30, 41, 41)
    # Background: bias + 5 e- / 2 e-/ADU.
    assert abs(bg.mean() - (1000 + 2.5)) < 0.1
    with pytest.raises(ValueError, match="step_index"):
        simulate_ramp_step(cfg, step_index=61, seed=2)


def test_ramp_ends_elongate_perpendicular() -> None:
    cfg = ramp_preset("T1").model_copy(update={"shots_per_step": 4})
    bg = simulate_ramp_background(cfg, seed=0).astype(np.float64).mean(axis=0)

    def moments(step: int) -> tuple[float, float]:
        img = simulate_ramp_step(cfg, step_index=step, seed=0)[0].astype(np.float64).mean(0)
        # moments within the central 1.5 arcsec (31 px), where the star is:
        # clipped noise of the outer pixels would swamp the elongation
        img = np.clip(preprocess(img, window_px=31, background=bg), 0, None).astype(np.float64)
        yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
        w = img / img.sum()
        cy, cx = (w * yy).sum(), (w * xx).sum()
        return float((w * (xx - cx) ** 2).sum()), float((w * (yy - cy) ** 2).sum())

    xx_m, yy_m = moments(0)  # -300 nm
    xx_p, yy_p = moments(60)  # +300 nm
    assert xx_p > yy_p and yy_m > xx_m


def test_stream_continues_and_substitutes_focus() -> None:
    cfg = _perfect("S3")
    stream = ExposureStream(config=cfg, seed=3)
    assert (stream.band, stream.exptime_s, stream.frame_shape) == ("H", 0.01, (33, 33))
    assert stream.pixscale_arcsec == pytest.approx(cfg.camera.pixel_arcsec)
    f1, t1 = stream.next_exposure(250.0)
    f2, t2 = stream.next_exposure(-250.0)
    assert t1["focus_nm"] == 250.0 and t2["time_s"] - t1["time_s"] == pytest.approx(0.01)
    # Noiseless and a perfect loop: each frame is exactly the PSF of its focus.
    cam = cfg.camera
    renderer = ExposureRenderer(camera=cam, pupil=shared_pupil(cfg.pupil_px))
    zeros = np.zeros((cam.steps_per_exposure, 160, 160), dtype=np.float32)
    for frame, focus in ((f1, 250.0), (f2, -250.0)):
        expected = renderer.electrons(zeros, focus) / cam.gain_e_per_adu + cam.bias_adu
        np.testing.assert_allclose(frame, expected, rtol=1e-5)
    assert not np.allclose(f1, f2, rtol=1e-3)
    noisy = ExposureStream(config=_perfect("S4"), rng=np.random.default_rng(1))
    frame, _ = noisy.next_exposure(0.0)
    assert frame.dtype == np.uint16 and noisy.background().shape == (33, 33)
    with pytest.raises(ValueError, match="exactly one"):
        ExposureStream(config=cfg)
    with pytest.raises(ValueError, match="focus_nm"):
        stream.next_exposure(float("nan"))


def test_closed_loop_batch_runs() -> None:
    # With engineer B's loop: frames differ from the perfect loop's, and the
    # Strehl-like peak drops but stays a star (not diverged).
    cfg = scenario("S3").model_copy(update={"steps_per_batch": 230, "discard_steps": 30})
    loop = simulate_batch(cfg, batch_index=0, seed=1)
    perfect = simulate_batch(cfg.model_copy(update={"residual": "none"}), batch_index=0, seed=1)
    np.testing.assert_array_equal(loop.table["FOCUSNM"], perfect.table["FOCUSNM"])
    ratio = loop.frames.max(axis=(1, 2)).mean() / perfect.frames.max(axis=(1, 2)).mean()
    assert 0.05 < ratio < 1.0
