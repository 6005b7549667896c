"""Bringing frames of another band or pixel scale to a model's sampling (service.sampling)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.sampling import (
    BAND_CENTRE_M,
    Resampling,
    SamplingError,
    rebin_matrix,
    rebin_windows,
    resampling_for,
)
from service.window import preprocess, preprocess_batch

H_MODEL_PIXSCALE = 0.04673878749648791  # the shipped model: 1/3 Nyquist in H, arcsec/px


def _k_frames_for_h_model() -> Resampling:
    """TRICK's K frames (50 mas) for the shipped H model (46.7 mas, 32 px)."""
    return resampling_for(
        model_band="H",
        model_pixscale_arcsec=H_MODEL_PIXSCALE,
        frame_band="K",
        frame_pixscale_arcsec=0.05,
        window_px=32,
    )


def test_band_centres_are_the_conventions() -> None:
    assert BAND_CENTRE_M == {"H": 1.654e-6, "K": 2.179e-6, "Ks": 2.157e-6}


def test_k_frames_for_the_h_model() -> None:
    res = _k_frames_for_h_model()
    # one model pixel is 1.5 lambda_H/D; in K at 50 mas that is 1.2315 frame pixels
    assert res.zoom == pytest.approx(H_MODEL_PIXSCALE * 2.179 / (0.05 * 1.654), rel=1e-12)
    assert res.zoom == pytest.approx(1.2315, abs=1e-4)
    assert res.focus_scale == pytest.approx(2.179 / 1.654, rel=1e-12)
    # the window's span (39.4 px) plus margin, same parity as the window
    assert res.source_px >= math.ceil(32 * res.zoom)
    assert (res.source_px - 32) % 2 == 0
    assert not res.is_identity


def test_same_camera_is_the_identity() -> None:
    res = resampling_for(
        model_band="K",
        model_pixscale_arcsec=0.05,
        frame_band="K",
        frame_pixscale_arcsec=0.05,
        window_px=16,
    )
    assert res == Resampling(zoom=1.0, focus_scale=1.0, window_px=16, source_px=16)
    assert res.is_identity


def test_nyquist_h_frames_bin_three_by_three() -> None:
    res = resampling_for(
        model_band="H",
        model_pixscale_arcsec=H_MODEL_PIXSCALE,
        frame_band="H",
        frame_pixscale_arcsec=H_MODEL_PIXSCALE / 3,
        window_px=32,
    )
    assert res.zoom == pytest.approx(3.0, rel=1e-12)
    assert res.focus_scale == 1.0
    rng = np.random.default_rng(3)
    img = rng.normal(size=(1, res.source_px, res.source_px)).astype(np.float32)
    out = rebin_windows(img, res)[0]
    # output pixel j covers input pixels 3j .. 3j+2 (centre 16 <-> centre 49)
    off = res.source_px // 2 - 3 * 16 - 1
    binned = img[0, off : off + 96, off : off + 96].reshape(32, 3, 32, 3).sum(axis=(1, 3))
    np.testing.assert_allclose(out, binned, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("zoom", [0.5, 1.0, 1.2315, 2.5])
def test_rebin_weights_conserve_flux_and_centre(zoom: float) -> None:
    n_out = 16
    n_in = math.ceil(n_out * zoom) + 4
    a = rebin_matrix(n_out, n_in, zoom)
    assert a.shape == (n_out, n_in)
    assert (a >= 0).all()
    # every output pixel inside the input integrates exactly zoom input pixels
    np.testing.assert_allclose(a.sum(axis=1), zoom, rtol=1e-12)
    # each input pixel is shared out at most whole
    assert (a.sum(axis=0) <= 1.0 + 1e-12).all()
    # the output centre pixel's centroid is the input centre pixel
    row = a[n_out // 2]
    assert float((row * np.arange(n_in)).sum() / row.sum()) == pytest.approx(n_in // 2, abs=1e-9)
    if zoom == 1.0:
        np.testing.assert_array_equal(a[:, (n_in - n_out) // 2 : (n_in + n_out) // 2], np.eye(16))


def _moment_px(img: np.ndarray, axis: int) -> float:
    """RMS width of an image along an axis, pixels."""
    prof = img.sum(axis=1 - axis)
    x = np.arange(prof.size)
    mu = (prof * x).sum() / prof.sum()
    return float(np.sqrt((prof * (x - mu) ** 2).sum() / prof.sum()))


def _spot(n: int, sigma_px: float, sub: int = 8) -> np.ndarray:
    """A Gaussian spot integrated over n x n pixels (``sub`` samples a pixel), centred on n // 2."""
    x = (np.arange(n * sub) + 0.5) / sub - 0.5 - n // 2
    g = np.exp(-(x**2) / (2 * sigma_px**2))
    fine = np.outer(g, g)
    return fine.reshape(n, sub, n, sub).sum(axis=(1, 3))


def test_a_diffraction_scaled_spot_lands_at_the_models_size() -> None:
    """A spot whose width scales with lambda looks the same to the model in H and K.

    Width 1.3 lambda/D: in H at the model's 46.7 mas that is 0.867 px; in K at 50 mas
    it is 1.067 px. Rebinned with the K -> H resampling, the K spot must have the
    H spot's width in model pixels, up to the extra pixel integration of the rebinning.
    """
    lam_over_d_h_arcsec = BAND_CENTRE_M["H"] / 10.949 * 206264.80625
    lam_over_d_k_arcsec = BAND_CENTRE_M["K"] / 10.949 * 206264.80625
    res = _k_frames_for_h_model()
    width = 1.3 * 4  # four times wider than a core, so pixel integration is a small part
    h = _spot(32, width * lam_over_d_h_arcsec / H_MODEL_PIXSCALE)
    k = _spot(res.source_px, width * lam_over_d_k_arcsec / 0.05)
    k_on_model = rebin_windows(k[np.newaxis].astype(np.float32), res)[0]
    # box integration adds (pixel^2 / 12) to the variance: remove it from both
    var_h = _moment_px(h, 0) ** 2 - 1 / 12
    var_k = _moment_px(k_on_model, 0) ** 2 - 1 / 12 - 1 / (12 * res.zoom**2)
    assert math.sqrt(var_k) == pytest.approx(math.sqrt(var_h), rel=0.01)
    # and without the rebinning it would be 1.23 times wider
    assert _moment_px(k[4:-4, 4:-4], 0) / _moment_px(h, 0) > 1.2


def test_refusals_name_the_problem() -> None:
    kw = dict(model_band="H", model_pixscale_arcsec=0.05, window_px=32)
    with pytest.raises(SamplingError, match="zoom of 50"):
        resampling_for(frame_band="H", frame_pixscale_arcsec=0.001, **kw)  # type: ignore[arg-type]
    with pytest.raises(SamplingError, match="band must be"):
        resampling_for(frame_band="J", frame_pixscale_arcsec=0.05, **kw)  # type: ignore[arg-type]
    with pytest.raises(SamplingError, match="pixel scales must be > 0"):
        resampling_for(frame_band="H", frame_pixscale_arcsec=0.0, **kw)  # type: ignore[arg-type]
    res = resampling_for(frame_band="K", frame_pixscale_arcsec=0.05, **kw)  # type: ignore[arg-type]
    with pytest.raises(SamplingError, match="px square"):
        rebin_windows(np.zeros((1, 10, 10), np.float32), res)
    with pytest.raises(SamplingError, match="resampling is for a 32 px window"):
        preprocess(np.zeros((64, 64), np.float32), window_px=16, resampling=res)


def test_preprocess_batch_resampled_matches_per_frame() -> None:
    rng = np.random.default_rng(7)
    res = _k_frames_for_h_model()
    frames = rng.poisson(20.0, size=(6, 48, 48)).astype(np.float32)
    frames[:, 20:27, 18:26] += 500.0 * rng.random((6, 7, 8)).astype(np.float32)
    bg = np.full((48, 48), 20.0, np.float32)
    batch = preprocess_batch(frames, window_px=32, background=bg, resampling=res)
    assert batch.shape == (6, 1, 32, 32)
    for i in range(6):
        one = preprocess(frames[i], window_px=32, background=bg, resampling=res)
        np.testing.assert_array_equal(batch[i, 0], one)
    # the flux the window covers is kept (the star lies well inside)
    plain = preprocess_batch(frames, window_px=40, background=bg)
    np.testing.assert_allclose(batch.sum(axis=(1, 2, 3)), plain.sum(axis=(1, 2, 3)), rtol=0.02)
