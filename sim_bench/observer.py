"""The ideal observer: (approximately) the lowest per-frame focus error any estimator can reach.

An observer that is told everything the simulator drew for an exposure but
its focus (the loop residual of all its steps, the star's position and flux,
the diversity, the detector) and that computes the posterior of the focus
under the labels' prior. With the exact likelihood, its posterior mean
would be the minimum-mean-square-error estimate, and conditioning on more
information cannot raise the Bayes risk: so, in expectation,
``sqrt(mean((posterior mean - truth)^2))`` over a scenario's exposures
bounds from below the per-frame RMSE of the network (or of anything else)
on that scenario, and what is left between the two is what not knowing the
residual, the centring and the flux costs. Two approximations make it a
close estimate of that bound rather than a strict one: the Gaussian
likelihood and the focus grid; and a finite sample of exposures only
estimates the expectation (hence the bootstrap interval).

The likelihood is the Gaussian approximation of Poisson plus read noise
(variance = expected electrons + background + read noise^2 + gain^2/12,
the quantisation), over the whole frame; saturated frames are refused. The
posterior is evaluated on a coarse focus grid over the prior's support and
refined where it is not negligible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.sodium import focus_range_nm, sodium_altitude_m
from sim_bench.detector import ADU_MAX
from sim_bench.exposure import ExposureRenderer, shared_pupil, start_batch
from sim_bench.scenarios import CameraConfig, ScenarioConfig

# Coarse grid points whose log posterior is this far below the best are not
# refined: exp(-30) of the peak's mass is beyond any RMSE's last digit.
REFINE_BELOW_PEAK: Final = 30.0
# The thresholds of docs/results.md: errors beyond 250 nm are gross, and the
# sign is scored where the focus exceeds 700 nm (the diversity's reach).
GROSS_ERROR_NM: Final = 250.0
SIGN_TEST_ABOVE_NM: Final = 700.0


class ObserverGrid(BaseModel):
    """The focus grids of the posterior.

    Attributes
    ----------
    coarse_step_nm
        Spacing of the grid over the whole prior support, nm RMS. It picks
        the regions to refine, so it must not be much coarser than the
        posterior's width (about 15 nm at H = 15; noiseless frames are
        sharper, but there the best coarse point is next to the truth).
    fine_step_nm
        Spacing of the refined grid, nm RMS; it must resolve the
        posterior's width. At least 0.1 nm, which keeps the grid to some
        tens of thousands of points.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    coarse_step_nm: float = Field(default=20.0, ge=1.0, le=200)
    fine_step_nm: float = Field(default=4.0, ge=0.1)

    @model_validator(mode="after")
    def _fine_within_coarse(self) -> ObserverGrid:
        if self.fine_step_nm > self.coarse_step_nm:
            # worded for either flag: the user may have set only one of them
            raise ValueError(
                f"the fine step ({self.fine_step_nm:g} nm) must not exceed "
                f"the coarse step ({self.coarse_step_nm:g} nm)"
            )
        return self


class FrameModel(Protocol):
    """What the observer needs of a renderer (:class:`~sim_bench.exposure.ExposureRenderer`)."""

    @property
    def camera(self) -> CameraConfig: ...

    def electrons(self, residual_m: npt.NDArray[Any], focus_nm: float) -> npt.NDArray[Any]: ...


class SaturatedFrameError(ValueError):
    """A frame reached the detector's full scale: its likelihood would be wrong."""


def focus_log_prior(
    focus_nm: npt.NDArray[np.float64], sodium_range_m: tuple[float, float]
) -> npt.NDArray[np.float64]:
    """Log density (per nm) of the focus labels; -inf outside the sodium range.

    The altitude h is uniform in ``sodium_range_m`` (m) and the focus is
    linear in 1/h, so the density of the focus is ``h(f)^2 / (c (h_hi - h_lo))``
    with ``c = df / d(1/h)`` (nm m): (92/88)^2, about 9 %, higher at
    -1045 nm (92 km) than at +1092 nm (88 km) for the default range.
    """
    lo_m, hi_m = sodium_range_m
    f = np.asarray(focus_nm, dtype=np.float64)
    f_lo, f_hi = focus_range_nm(sodium_range_m)
    c_nm_m = (f_hi - f_lo) / (1.0 / lo_m - 1.0 / hi_m)
    inside = (f >= f_lo) & (f <= f_hi)
    h = sodium_altitude_m(np.where(inside, f, 0.0))
    with np.errstate(divide="ignore"):
        return np.where(inside, np.log(h**2 / (c_nm_m * (hi_m - lo_m))), -np.inf)


def gaussian_log_likelihood(
    frame_e: npt.NDArray[Any],
    expected_e: npt.NDArray[Any],
    floor_var_e2: float,
    *,
    photon_noise: bool = True,
) -> npt.NDArray[np.float64]:
    """Log likelihood of ``frame_e`` under each of ``expected_e`` (..., ny, nx), e-.

    Gaussian with per-pixel variance ``expected + floor_var_e2`` (e-^2):
    Poisson's variance plus the noise that does not depend on the star;
    without ``photon_noise``, ``floor_var_e2`` alone (a variance that grew
    with the model's own flux would then favour dimmer models). The
    constant ``-n/2 log(2 pi)`` is dropped.
    """
    if not floor_var_e2 > 0:
        raise ValueError(f"floor_var_e2 must be > 0, got {floor_var_e2}")
    mean = np.asarray(expected_e, dtype=np.float64)
    var = floor_var_e2 + (np.clip(mean, 0.0, None) if photon_noise else np.zeros_like(mean))
    resid2 = (np.asarray(frame_e, dtype=np.float64) - mean) ** 2
    return -0.5 * np.sum(resid2 / var + np.log(var), axis=(-2, -1))


@dataclass(frozen=True)
class Posterior:
    """What the observer reports for one exposure (nm RMS of focus)."""

    mean_nm: float
    map_nm: float
    p_negative: float


def summarise_posterior(
    grid_nm: npt.NDArray[np.float64], log_post: npt.NDArray[np.float64]
) -> Posterior:
    """Mean, maximum and P(focus < 0) of a posterior sampled on a uniform grid."""
    finite = np.isfinite(log_post)
    if not finite.any():
        raise ValueError("the posterior is zero everywhere on the grid")
    w = np.exp(log_post - log_post[finite].max(), where=finite, out=np.zeros_like(log_post))
    w /= w.sum()
    return Posterior(
        mean_nm=float(np.dot(w, grid_nm)),
        map_nm=float(grid_nm[int(np.argmax(np.where(finite, log_post, -np.inf)))]),
        p_negative=float(w[grid_nm < 0].sum()),
    )


def noise_floor_e2(camera: CameraConfig) -> float:
    """Per-pixel variance that does not depend on the star, e-^2.

    Background electrons (Poisson), read noise, and the quantisation of
    one ADU (uniform: gain^2/12). Noiseless frames are not quantised; there
    the gain^2/12 is only a floor that keeps the likelihood finite.
    """
    var = camera.read_noise_e**2 + camera.gain_e_per_adu**2 / 12.0
    if camera.photon_noise:
        var += camera.background_e_per_px
    return var


def frames_to_electrons(camera: CameraConfig, frames_adu: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """Detector frames (ADU) back to star electrons: bias and background removed."""
    adu = np.asarray(frames_adu, dtype=np.float64)
    return (adu - camera.bias_adu) * camera.gain_e_per_adu - camera.background_e_per_px


def observe(
    renderer: FrameModel,
    residual_m: npt.NDArray[Any],
    frame_e: npt.NDArray[Any],
    *,
    sodium_range_m: tuple[float, float],
    grid: ObserverGrid,
    floor_var_e2: float,
) -> Posterior:
    """The posterior of one exposure's focus, its residual known.

    Parameters
    ----------
    renderer
        Renders the expected star electrons of the exposure at a focus.
    residual_m
        The exposure's loop residual, ``(k, n, n)`` OPD maps, m.
    frame_e
        The frame, star electrons per pixel (:func:`frames_to_electrons`).
    sodium_range_m
        The labels' sodium altitudes, m: the prior's support.
    grid
        The coarse and fine focus grids.
    floor_var_e2
        The star-independent pixel variance, e-^2 (:func:`noise_floor_e2`).

    Returns
    -------
    Posterior
        Posterior mean, maximum (nm RMS) and probability of a negative focus.

    Notes
    -----
    The coarse grid spans the prior's support; each coarse point within
    :data:`REFINE_BELOW_PEAK` of the best, and the best of each sign, is
    refined to ``fine_step_nm`` over +-one coarse step; the posterior is
    summarised on the union (one lattice, so no quadrature weights).
    """
    f_lo, f_hi = focus_range_nm(sodium_range_m)

    def log_post(focus_nm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        expected = np.stack([renderer.electrons(residual_m, float(f)) for f in focus_nm])
        ll = gaussian_log_likelihood(
            frame_e, expected, floor_var_e2, photon_noise=renderer.camera.photon_noise
        )
        return ll + focus_log_prior(focus_nm, sodium_range_m)

    step, fine_step = grid.coarse_step_nm, grid.fine_step_nm
    coarse = np.arange(np.floor(f_lo / step) * step, f_hi + step, step)
    coarse = coarse[(coarse >= f_lo) & (coarse <= f_hi)]
    if coarse.size == 0:  # a sodium range narrower than the coarse step
        coarse = np.array([f_lo, f_hi])
    lp = log_post(coarse)
    keep = lp > lp.max() - REFINE_BELOW_PEAK
    # the other sign's best too: its mode may fall between coarse points
    for side in (coarse < 0, coarse >= 0):
        if side.any():
            keep[np.flatnonzero(side)[np.argmax(lp[side])]] = True
    spans = [
        np.arange(np.ceil((c - step) / fine_step), np.floor((c + step) / fine_step) + 1)
        for c in coarse[keep]
    ]
    fine = np.unique(np.concatenate(spans)) * fine_step
    fine = fine[(fine >= f_lo) & (fine <= f_hi)]
    if fine.size == 0:
        raise ValueError(f"no {fine_step:g} nm grid point lies in the focus range {f_lo}..{f_hi}")
    return summarise_posterior(fine, log_post(fine))


def saturation_problem(config: ScenarioConfig) -> str | None:
    """Why ``config``'s frames would saturate (None: they should not), checked before a run.

    The brightest frame is a perfect loop's at zero focus; its peak pixel,
    plus five standard deviations of its noise, must stay below the
    detector's full scale. The check in :func:`observe_batch` still catches
    the rare frame that reaches it anyway.
    """
    cam = config.camera
    renderer = ExposureRenderer(camera=cam, pupil=shared_pupil(config.pupil_px))
    n_px = config.pupil_px
    peak_e = float(renderer.electrons(np.zeros((1, n_px, n_px), np.float32), 0.0).max())
    peak_e += cam.background_e_per_px
    sigma_e = np.sqrt(peak_e * cam.photon_noise + cam.read_noise_e**2)
    full_e = (ADU_MAX - cam.bias_adu) * cam.gain_e_per_adu
    if peak_e + 5 * sigma_e >= full_e:
        return (
            f"a {cam.band} = {cam.magnitude:g} star peaks at {peak_e:.0f} e- per pixel, "
            f"within 5 sigma of the detector's full scale ({full_e:.0f} e-) or beyond; "
            "the observer needs unsaturated frames (a fainter star)"
        )
    return None


@dataclass(frozen=True)
class ObservedBatch:
    """The observer's results for one batch: truth and posterior per exposure (nm)."""

    truth_nm: npt.NDArray[np.float64]
    mean_nm: npt.NDArray[np.float64]
    map_nm: npt.NDArray[np.float64]
    p_negative: npt.NDArray[np.float64]


def observe_batch(
    config: ScenarioConfig,
    *,
    batch_index: int,
    seed: int,
    n_keep: int,
    grid: ObserverGrid,
    residual_known: bool = True,
) -> ObservedBatch:
    """The observer on the first ``n_keep`` exposures of a batch.

    Parameters
    ----------
    config
        The scenario (as :func:`sim_bench.exposure.simulate_batch` takes it).
    batch_index, seed
        The batch and its seed: the same pair gives the same exposures as
        ``simulate_batch``, frames included (the whole batch's noise is
        drawn as there, and the frames are cut afterwards).
    n_keep
        Exposures to observe, from the batch's first.
    grid
        The focus grids of the posterior.
    residual_known
        False tells the observer nothing of the loop residual: its
        likelihood uses the PSF of a perfect loop (still at the known star
        position and flux). That observer is an estimator, not a bound: it
        shows what a model-based estimator that ignores the atmosphere reaches.

    Returns
    -------
    ObservedBatch
        Truth and posterior summaries, nm RMS, per observed exposure.

    Raises
    ------
    SaturatedFrameError
        A kept frame reaches the detector's full scale.
    """
    start = start_batch(config, batch_index=batch_index, seed=seed)
    cam, n_exp = start.camera, config.exposures_per_batch
    if not 1 <= n_keep <= n_exp:
        raise ValueError(f"n_keep must be in 1..{n_exp}, got {n_keep}")
    residuals = []
    electrons = np.empty((n_exp, *cam.frame_shape), dtype=np.float32)
    for i, (steps, expected_e) in enumerate(start.exposures()):
        electrons[i] = expected_e
        if i < n_keep:
            residuals.append(steps)
    frames = start.object_frames(electrons)
    saturated = np.flatnonzero((frames[:n_keep] >= ADU_MAX).any(axis=(1, 2)))
    if saturated.size:
        # a clipped pixel is not a Gaussian draw: the posterior, and the bound, would be wrong
        raise SaturatedFrameError(
            f"{saturated.size} of {n_keep} frames of batch {batch_index} reach the detector's "
            f"{ADU_MAX} ADU full scale; the observer assumes unsaturated frames (a fainter star)"
        )
    frame_e = frames_to_electrons(cam, frames)
    floor = noise_floor_e2(cam)
    if not residual_known:
        # one step of zero residual renders the perfect loop's exposure (1 PSF, not 10)
        n_px = start.renderer.pupil.n_px
        residuals = [np.zeros((1, n_px, n_px), dtype=np.float32)] * n_keep
    posts = [
        observe(
            start.renderer,
            residuals[i],
            frame_e[i],
            sodium_range_m=config.sodium_range_m,
            grid=grid,
            floor_var_e2=floor,
        )
        for i in range(n_keep)
    ]
    return ObservedBatch(
        truth_nm=np.asarray(start.focus_nm[:n_keep], dtype=np.float64),
        mean_nm=np.array([p.mean_nm for p in posts]),
        map_nm=np.array([p.map_nm for p in posts]),
        p_negative=np.array([p.p_negative for p in posts]),
    )


def summarise(
    truth_nm: npt.NDArray[np.float64],
    mean_nm: npt.NDArray[np.float64],
    map_nm: npt.NDArray[np.float64],
    *,
    rng: np.random.Generator,
    n_boot: int = 2000,
) -> dict[str, float | int | list[float] | None]:
    """The bound's figures (nm RMS), with a bootstrap 95 % interval of the RMSE.

    Parameters
    ----------
    truth_nm, mean_nm, map_nm
        True focus, posterior mean and posterior maximum per exposure, nm RMS.
    rng
        Draws the bootstrap resamples (by exposure).
    n_boot
        Number of bootstrap resamples.

    Returns
    -------
    dict
        ``rmse_nm``, ``rmse_ci95_nm``, ``map_rmse_nm``, ``median_abs_error_nm``
        and ``gross_fraction`` (error beyond 250 nm) of the posterior mean;
        ``sign_error_fraction_beyond_700_nm`` of the posterior maximum (the
        observer's decision), None when no exposure is beyond 700 nm.

    Notes
    -----
    The RMSE rests on a few sign confusions, so its interval is wide unless
    thousands of exposures are observed.
    """
    t, m = np.asarray(truth_nm, dtype=np.float64), np.asarray(mean_nm, dtype=np.float64)
    if t.shape != m.shape or t.ndim != 1 or t.size == 0:
        raise ValueError(
            f"truth and mean must be equal, non-empty 1-D arrays: {t.shape}, {m.shape}"
        )
    err2 = (m - t) ** 2
    boot = np.array([np.sqrt(err2[rng.integers(0, t.size, t.size)].mean()) for _ in range(n_boot)])
    big = np.abs(t) > SIGN_TEST_ABOVE_NM
    wrong = np.sign(np.asarray(map_nm)) != np.sign(t)
    return {
        "n_exposures": int(t.size),
        "rmse_nm": float(np.sqrt(err2.mean())),
        "rmse_ci95_nm": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
        "map_rmse_nm": float(np.sqrt(np.mean((np.asarray(map_nm) - t) ** 2))),
        "median_abs_error_nm": float(np.median(np.sqrt(err2))),
        "gross_fraction": float(np.mean(err2 > GROSS_ERROR_NM**2)),
        # None (JSON null) when no exposure is that far out of focus
        f"sign_error_fraction_beyond_{SIGN_TEST_ABOVE_NM:g}_nm": (
            float(wrong[big].mean()) if big.any() else None
        ),
    }
