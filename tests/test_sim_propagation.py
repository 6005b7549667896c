"""PSF formation: energy, agreement with HCIPy, sampling, and the diversity sign."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bench.propagation import (
    ARCSEC_PER_RAD,
    MFTPropagator,
    nyquist_pixscale_arcsec,
    pixscale_for_sampling_arcsec,
    subpixels_per_pixel,
)
from sim_bench.pupil import Pupil, keck_pupil
from sim_bench.zernike import zernike_basis

H_M = 1.654e-6
D_M = 10.949


@pytest.fixture(scope="module")
def pupil():  # type: ignore[no-untyped-def]
    return keck_pupil()


def test_sampling_conversions() -> None:
    nyq = nyquist_pixscale_arcsec(H_M, D_M)
    assert math.isclose(nyq, 0.01558, rel_tol=1e-3)  # conventions.md: 15.6 mas in H
    assert math.isclose(pixscale_for_sampling_arcsec(1 / 3, H_M, D_M), 3 * nyq)
    assert subpixels_per_pixel(nyq, H_M, D_M, 1.0) == 1
    assert subpixels_per_pixel(3 * nyq, H_M, D_M, 1.0) == 3
    assert subpixels_per_pixel(0.05, 2.179e-6, D_M, 1.0) == 3  # TRICK in K


def test_energy_over_alias_period_is_what_the_grid_can_hold(pupil) -> None:  # type: ignore[no-untyped-def]
    # A window as large as the alias period lambda/dx holds sum(A^2)/sum(A) of the
    # collected light, with or without aberrations (Parseval): the rest is what the
    # aperture's sharp edges scatter beyond the period (about 1.5 % at 160 px).
    period_arcsec = H_M / pupil.pixel_m * ARCSEC_PER_RAD
    n = 320
    prop = MFTPropagator(
        pupil=pupil, wavelength_m=H_M, pixscale_arcsec=period_arcsec / n, frame_shape=(n, n)
    )
    amp = pupil.amplitude.astype(np.float64)
    held = float(np.sum(amp**2) / np.sum(amp))
    assert 0.98 < held < 0.99
    assert abs(prop.window_fraction - held) < 1e-4
    rng = np.random.default_rng(0)
    opd = rng.normal(0.0, 150e-9, size=(2, pupil.n_px, pupil.n_px))
    np.testing.assert_allclose(prop.psf(opd).sum(axis=(1, 2)), held, atol=1e-4)
    # The exposure sum is the sum of the steps' PSFs; one map gives one PSF. The
    # propagator works in float32 and BLAS blocks a batch of one differently from
    # a batch of two (by CPU), so the two agree to float32 rounding, not exactly.
    batch = prop.psf(opd)
    atol = 1e-5 * float(batch.max())
    np.testing.assert_allclose(prop.psf_sum(opd), batch.sum(axis=0), rtol=1e-5, atol=atol)
    np.testing.assert_allclose(prop.psf(opd[1]), batch[1], rtol=1e-5, atol=atol)


def test_window_fraction_of_small_window(pupil) -> None:  # type: ignore[no-untyped-def]
    # A 1.5 arcsec window at Nyquist holds most but not all of the energy; a
    # larger window holds more (the wings are not lost to aliasing).
    nyq = nyquist_pixscale_arcsec(H_M, D_M)
    small = MFTPropagator(pupil=pupil, wavelength_m=H_M, pixscale_arcsec=nyq, frame_shape=(97, 97))
    big = MFTPropagator(pupil=pupil, wavelength_m=H_M, pixscale_arcsec=nyq, frame_shape=(193, 193))
    assert 0.97 < small.window_fraction < big.window_fraction < 0.985


def _grey_disk(n_px: int = 160, supersample: int = 16) -> Pupil:
    """An unobstructed circular pupil of diameter D_M with area-fraction edges."""
    pix = D_M / n_px
    sub = ((np.arange(n_px * supersample) + 0.5) / supersample - n_px / 2) * pix
    yy, xx = np.meshgrid(sub, sub, indexing="ij")
    inside = np.hypot(xx, yy) <= D_M / 2
    amp = inside.reshape(n_px, supersample, n_px, supersample).mean(axis=(1, 3))
    return Pupil(amplitude=amp.astype(np.float32), pixel_m=pix, diameter_m=D_M)


def _airy(u: np.ndarray) -> np.ndarray:
    """(2 J1(pi u) / (pi u))^2, u in lambda/D."""
    from scipy.special import j1

    x = np.pi * np.asarray(u, dtype=np.float64)
    out = np.ones_like(x)
    nz = np.abs(x) > 1e-12
    out[nz] = (2.0 * j1(x[nz]) / x[nz]) ** 2
    return out


def test_circular_pupil_gives_the_airy_pattern_at_its_absolute_level() -> None:
    disk = _grey_disk()
    lod_arcsec = H_M / D_M * ARCSEC_PER_RAD
    step_arcsec = lod_arcsec / 20
    n = 161
    prop = MFTPropagator(
        pupil=disk, wavelength_m=H_M, pixscale_arcsec=step_arcsec, frame_shape=(n, n)
    )
    assert prop.q == 1  # point samples: the pattern itself
    psf = prop.psf(np.zeros((disk.n_px, disk.n_px), dtype=np.float32)).astype(np.float64)
    c = n // 2
    # the peak: (area / lambda^2) per steradian, times the pixel's solid angle
    dtheta_rad = step_arcsec / ARCSEC_PER_RAD
    peak = math.pi * D_M**2 / 4 * dtheta_rad**2 / H_M**2
    assert abs(psf[c, c] / peak - 1.0) < 1e-3
    # the shape along both axes out to 4 lambda/D
    u = (np.arange(n) - c) / 20
    near = np.abs(u) <= 4
    for cut in (psf[c, :], psf[:, c]):
        assert np.max(np.abs(cut / psf[c, c] - _airy(u))[near]) < 2e-4
    # encircled energy at the first three dark rings: 1 - J0^2 - J1^2 (Born & Wolf)
    from scipy.special import j0, j1

    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(yy - c, xx - c) / 20
    for ring in (1.2197, 2.2331, 3.2383):
        x = math.pi * ring
        theory = 1.0 - j0(x) ** 2 - j1(x) ** 2
        assert abs(psf[r <= ring].sum() / theory - 1.0) < 2e-3, ring


def test_matches_hcipy(pupil) -> None:  # type: ignore[no-untyped-def]
    hcipy = pytest.importorskip("hcipy")
    n_det = 41
    pix = nyquist_pixscale_arcsec(H_M, D_M) / 2  # finer than Nyquist: q = 1 point samples
    prop = MFTPropagator(
        pupil=pupil,
        wavelength_m=H_M,
        pixscale_arcsec=pix,
        frame_shape=(n_det, n_det),
        subpixel_per_nyquist=1.0,
    )
    assert prop.q == 1
    pgrid = hcipy.make_pupil_grid(pupil.n_px, pupil.diameter_m)
    fgrid = hcipy.make_uniform_grid([n_det, n_det], n_det * pix / ARCSEC_PER_RAD)
    fraunhofer = hcipy.FraunhoferPropagator(pgrid, fgrid, focal_length=1.0)
    basis = zernike_basis([4, 6], n_px=pupil.n_px)
    for a4_nm, a6_nm in ((0.0, 0.0), (300.0, 200.0)):
        opd = (a4_nm * basis[0] + a6_nm * basis[1]) * 1e-9
        ours = prop.psf(opd).astype(np.float64)
        field = pupil.amplitude.astype(np.float64) * np.exp(2j * np.pi * opd / H_M)
        wf = hcipy.Wavefront(hcipy.Field(field.ravel(), pgrid), H_M)
        theirs = fraunhofer(wf).power.shaped
        ours /= ours.max()
        theirs = theirs / theirs.max()
        assert np.max(np.abs(ours - theirs)) < 1e-3


def test_sampling_one_binned_equals_one_third(pupil) -> None:  # type: ignore[no-untyped-def]
    nyq = nyquist_pixscale_arcsec(H_M, D_M)
    opd = zernike_basis([4, 6], n_px=pupil.n_px)
    opd = (250e-9 * opd[0] + 200e-9 * opd[1]).astype(np.float32)
    fine = MFTPropagator(pupil=pupil, wavelength_m=H_M, pixscale_arcsec=nyq, frame_shape=(99, 99))
    binned = fine.psf(opd).reshape(33, 3, 33, 3).sum(axis=(1, 3))
    # Same sub-pixels (Nyquist): identical up to float32 rounding.
    coarse = MFTPropagator(
        pupil=pupil, wavelength_m=H_M, pixscale_arcsec=3 * nyq, frame_shape=(33, 33)
    )
    assert coarse.q == 3
    peak = binned.max()
    assert np.max(np.abs(coarse.psf(opd) - binned)) < 1e-4 * peak
    # Finer sub-pixels (q = 6) change the result only by the midpoint-rule
    # error of Nyquist sub-pixels: measured 1.9 % of the peak.
    dense = MFTPropagator(
        pupil=pupil,
        wavelength_m=H_M,
        pixscale_arcsec=3 * nyq,
        frame_shape=(33, 33),
        subpixel_per_nyquist=2.0,
    )
    assert dense.q == 6
    diff = np.max(np.abs(dense.psf(opd) - binned)) / peak
    assert 1e-4 < diff < 0.04
    assert abs(dense.psf(opd).sum() - binned.sum()) < 1e-3
    # At sampling 1, q = 1 point-samples the pixel; q = 2 adds most of the
    # pixel MTF: measured 5.9 % of the peak, the cost of the cheap default.
    point = MFTPropagator(pupil=pupil, wavelength_m=H_M, pixscale_arcsec=nyq, frame_shape=(97, 97))
    integ = MFTPropagator(
        pupil=pupil,
        wavelength_m=H_M,
        pixscale_arcsec=nyq,
        frame_shape=(97, 97),
        subpixel_per_nyquist=2.0,
    )
    assert (point.q, integ.q) == (1, 2)
    p_img, i_img = point.psf(opd), integ.psf(opd)
    diff1 = np.max(np.abs(p_img - i_img)) / i_img.max()
    assert 0.01 < diff1 < 0.10
    assert p_img.max() > i_img.max()  # pixel integration blurs the core


def _second_moments(img: np.ndarray) -> tuple[float, float]:
    ny, nx = img.shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(np.float64)
    w = img / img.sum()
    cy, cx = (w * yy).sum(), (w * xx).sum()
    return float((w * (xx - cx) ** 2).sum()), float((w * (yy - cy) ** 2).sum())


def test_diversity_sign_elongation(pupil) -> None:  # type: ignore[no-untyped-def]
    # Z6 = sqrt(6) rho^2 cos 2theta adds curvature along x and removes it along
    # y. With +200 nm Z6, +focus adds to the x curvature -> the PSF is
    # elongated along x (<x^2> > <y^2>); -focus -> elongated along y.
    nyq = nyquist_pixscale_arcsec(H_M, D_M)
    prop = MFTPropagator(
        pupil=pupil, wavelength_m=H_M, pixscale_arcsec=3 * nyq, frame_shape=(33, 33)
    )
    z4, z6 = zernike_basis([4, 6], n_px=pupil.n_px)
    plus = prop.psf((500e-9 * z4 + 200e-9 * z6).astype(np.float32))
    minus = prop.psf((-500e-9 * z4 + 200e-9 * z6).astype(np.float32))
    xx_p, yy_p = _second_moments(plus)
    xx_m, yy_m = _second_moments(minus)
    assert xx_p > 1.2 * yy_p
    assert yy_m > 1.2 * xx_m


def test_bad_input(pupil) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="pixscale_arcsec"):
        MFTPropagator(pupil=pupil, wavelength_m=H_M, pixscale_arcsec=0.0, frame_shape=(9, 9))
    prop = MFTPropagator(pupil=pupil, wavelength_m=H_M, pixscale_arcsec=0.05, frame_shape=(9, 9))
    with pytest.raises(ValueError, match="opd_m"):
        prop.psf(np.zeros((10, 10)))


def test_pixel_integration_against_the_airy_integral_over_a_pixel() -> None:
    # A 1/3-Nyquist pixel (1.5 lambda/D) centred on an Airy pattern holds the
    # integral of the pattern over the square; the midpoint rule of the default
    # 3 x 3 sub-pixels overestimates the sharp core (docs/simulator.md states
    # by how much), and 9 x 9 sub-pixels bring it within 1 %.
    disk = _grey_disk()
    half = 0.75  # the pixel's half side, lambda/D
    g = (np.arange(600) + 0.5) / 600 * 2 * half - half  # midpoints, 400 per lambda/D
    uu = np.hypot(*np.meshgrid(g, g, indexing="ij"))
    # the Airy pattern normalised to unit energy: (pi/4) airy(u) per (lambda/D)^2
    exact = float(math.pi / 4 * _airy(uu.ravel()).sum() * (2 * half / 600) ** 2)
    assert abs(exact - 0.7668) < 1e-3
    zero = np.zeros((disk.n_px, disk.n_px), dtype=np.float32)
    pix = 3 * nyquist_pixscale_arcsec(H_M, D_M)
    centre = {}
    for density in (1.0, 3.0):
        prop = MFTPropagator(
            pupil=disk,
            wavelength_m=H_M,
            pixscale_arcsec=pix,
            frame_shape=(33, 33),
            subpixel_per_nyquist=density,
        )
        centre[prop.q] = float(prop.psf(zero)[16, 16])
    assert 0.03 < centre[3] / exact - 1.0 < 0.06  # the default: measured +4.3 %
    assert abs(centre[9] / exact - 1.0) < 0.01
