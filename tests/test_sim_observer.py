"""The ideal observer (sim_bench.observer, sim_bench.bound, ``sim-bench bound``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.stats import norm

import sim_bench.observer as observer_mod
from service.fitsread import split_directory
from service.sodium import sodium_focus_nm
from sim_bench.cli import main
from sim_bench.exposure import simulate_batch
from sim_bench.observer import (
    ObserverGrid,
    focus_log_prior,
    frames_to_electrons,
    gaussian_log_likelihood,
    observe_batch,
    summarise,
    summarise_posterior,
)
from sim_bench.scenarios import ScenarioConfig, scenario

SODIUM_M = (88e3, 92e3)
FAST_GRID = ObserverGrid(coarse_step_nm=50.0, fine_step_nm=10.0)


def _short(name: str, *, exposures: int, **kw: Any) -> ScenarioConfig:
    """Scenario ``name`` cut to batches of ``exposures`` exposures (fast)."""
    base = scenario(name)
    steps = base.discard_steps + exposures * base.camera.steps_per_exposure
    return base.model_copy(update={"steps_per_batch": steps, **kw})


def test_prior_is_the_density_of_the_labels() -> None:
    f_lo, f_hi = float(sodium_focus_nm(92e3)), float(sodium_focus_nm(88e3))
    grid = np.linspace(f_lo, f_hi, 20001)
    density = np.exp(focus_log_prior(grid, SODIUM_M))
    assert np.trapezoid(density, grid) == pytest.approx(1.0, rel=1e-6)
    # uniform in altitude: the density goes as h^2, so it is (92/88)^2 higher at 92 km
    assert density[0] / density[-1] == pytest.approx((92 / 88) ** 2, rel=1e-9)
    assert np.all(np.isneginf(focus_log_prior(np.array([f_lo - 1, f_hi + 1]), SODIUM_M)))
    # the labels the simulator draws follow it
    labels = sodium_focus_nm(np.random.default_rng(0).uniform(*SODIUM_M, 400_000))
    counts, edges = np.histogram(labels, bins=8, range=(f_lo, f_hi))
    centres = 0.5 * (edges[1:] + edges[:-1])
    expected = np.exp(focus_log_prior(centres, SODIUM_M)) * (edges[1] - edges[0]) * labels.size
    assert counts == pytest.approx(expected, rel=0.01)


def test_log_likelihood_is_the_normal_density_of_poisson_plus_floor() -> None:
    rng = np.random.default_rng(1)
    mean = rng.uniform(0, 30, (2, 5, 6))
    frame = rng.normal(10, 5, (5, 6))
    floor = 25.0
    got = gaussian_log_likelihood(frame, mean, floor)
    sd = np.sqrt(mean + floor)
    exact = norm.logpdf(frame, mean, sd).sum(axis=(-2, -1)) + 0.5 * frame.size * np.log(2 * np.pi)
    np.testing.assert_allclose(got, exact, rtol=1e-12)
    # without photon noise the variance is the floor alone, whatever the model's flux
    flat = gaussian_log_likelihood(frame, mean, floor, photon_noise=False)
    exact_flat = norm.logpdf(frame, mean, np.sqrt(floor)).sum(axis=(-2, -1))
    np.testing.assert_allclose(flat, exact_flat + 0.5 * frame.size * np.log(2 * np.pi), rtol=1e-12)
    with pytest.raises(ValueError, match="floor_var_e2"):
        gaussian_log_likelihood(frame, mean, 0.0)


def test_posterior_summary_of_two_known_modes() -> None:
    grid = np.arange(-1000.0, 1000.1, 1.0)
    # 30 % of the mass at -500 nm, 70 % at +500 nm, same width
    post = 0.3 * norm.pdf(grid, -500, 20) + 0.7 * norm.pdf(grid, 500, 20)
    with np.errstate(divide="ignore"):
        s = summarise_posterior(grid, np.log(post) + 1234.0)  # the scale must not matter
    assert s.mean_nm == pytest.approx(0.3 * -500 + 0.7 * 500, abs=1e-6)
    assert s.p_negative == pytest.approx(0.3, abs=1e-9)
    assert s.map_nm == 500.0
    with pytest.raises(ValueError, match="zero everywhere"):
        summarise_posterior(grid, np.full(grid.shape, -np.inf))


def test_summary_figures_on_known_errors() -> None:
    truth = np.array([800.0, -900.0, 100.0, -100.0])
    mean = truth + np.array([10.0, 1800.0, -10.0, 10.0])  # one sign confusion
    got = summarise(truth, mean, np.sign(mean) * np.abs(truth), rng=np.random.default_rng(0))
    assert got["rmse_nm"] == pytest.approx(np.sqrt((3 * 100 + 1800**2) / 4))
    assert got["gross_fraction"] == 0.25
    assert got["sign_error_fraction_beyond_700_nm"] == 0.5
    lo, hi = got["rmse_ci95_nm"]  # type: ignore[misc]
    assert lo <= got["rmse_nm"] <= hi  # type: ignore[operator]
    near = summarise(truth[2:], mean[2:], mean[2:], rng=np.random.default_rng(0))
    assert near["sign_error_fraction_beyond_700_nm"] is None  # no exposure that far out
    with pytest.raises(ValueError, match="1-D"):
        summarise(truth, mean[:2], mean[:2], rng=np.random.default_rng(0))


def test_grid_validation() -> None:
    with pytest.raises(ValueError, match="fine_step_nm"):
        ObserverGrid(coarse_step_nm=10.0, fine_step_nm=20.0)


def test_observer_sees_the_frames_of_the_data_set(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = _short("S8", exposures=2)
    seen: list[np.ndarray] = []
    real = observer_mod.observe

    def spy(renderer: Any, residual_m: Any, frame_e: Any, **kw: Any) -> Any:
        seen.append(np.array(frame_e))
        return real(renderer, residual_m, frame_e, **kw)

    monkeypatch.setattr(observer_mod, "observe", spy)
    got = observe_batch(cfg, batch_index=2, seed=7, n_keep=1, grid=FAST_GRID)
    ref = simulate_batch(cfg, batch_index=2, seed=7)
    np.testing.assert_array_equal(got.truth_nm, ref.table["FOCUSNM"][:1])
    np.testing.assert_array_equal(np.stack(seen), frames_to_electrons(cfg.camera, ref.frames[:1]))
    with pytest.raises(ValueError, match="n_keep"):
        observe_batch(cfg, batch_index=0, seed=7, n_keep=3, grid=FAST_GRID)


def test_more_photons_give_a_smaller_error() -> None:
    """The observer's error shrinks as the star brightens, and is small for a bright one."""
    errors = {}
    for mag in (9.0, 15.0):
        cam = scenario("S8").camera.model_copy(update={"magnitude": mag})
        # a perfect loop and a coarser pupil grid: the photon budget is the point here
        cfg = _short("S8", exposures=6, residual="none", camera=cam, pupil_px=80)
        got = observe_batch(cfg, batch_index=0, seed=3, n_keep=6, grid=FAST_GRID)
        assert np.all(np.abs(got.p_negative - (got.truth_nm < 0)) < 0.5)  # the sign is read
        errors[mag] = float(np.sqrt(np.mean((got.mean_nm - got.truth_nm) ** 2)))
    assert errors[9.0] < 5.0
    assert errors[9.0] < errors[15.0] / 3


def test_noiseless_frames_fix_the_focus_to_the_grid() -> None:
    """Without noise the frame determines the focus: the error is the fine grid's."""
    cfg = _short("S7", exposures=2, residual="none", pupil_px=80)
    grid = ObserverGrid(coarse_step_nm=20.0, fine_step_nm=1.0)
    got = observe_batch(cfg, batch_index=0, seed=2, n_keep=2, grid=grid)
    assert np.all(np.abs(got.mean_nm - got.truth_nm) <= 0.5 + 1e-6)


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--scenario", "S9"], "--scenario"),
        (["--scenario", "S8", "--exposures", "0"], "--exposures"),
        (["--scenario", "S8", "--seed", "-1"], "--seed"),
        (["--scenario", "S8", "--workers", "0"], "--workers"),
        (["--scenario", "S8", "--magnitude", "-2"], "--magnitude"),
        (["--scenario", "S8", "--diversity-range-nm", "250", "150"], "--diversity-range-nm"),
        (["--scenario", "S8", "--sodium-range-km", "92", "88"], "--sodium-range-km"),
        (["--scenario", "S8", "--sampling", "zero"], "--sampling"),
        (["--scenario", "S8", "--coarse-step-nm", "0"], "--coarse-step-nm"),
        (["--scenario", "S8", "--fine-step-nm", "50"], "--fine-step-nm"),
        (["--scenario", "S8", "--out", "/nonexistent/dir/b.json"], "--out"),
        (["--scenario", "S8", "--plot", "/nonexistent/dir/b.png"], "--plot"),
        (["--scenario", "S8", "--plot", "/"], "--plot"),
        (["--scenario", "S8", "--plot", "/tmp/bound.xyz"], "--plot"),
        (["--scenario", "S8", "--fine-step-nm", "1e-9"], "--fine-step-nm"),
        (
            ["--scenario", "S8", "--magnitude", "3", "--exposures", "1", "--workers", "1"],
            "--magnitude",
        ),
    ],
)
def test_bound_bad_input(capsys: pytest.CaptureFixture[str], argv: list[str], flag: str) -> None:
    assert main(["bound", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0], err


@pytest.mark.parametrize(
    "overrides",
    [[], ["--magnitude", "14", "--diversity-range-nm", "150", "250"]],
    ids=["scenario", "overridden"],
)
def test_bound_cli_observes_the_exposures_generate_writes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], overrides: list[str]
) -> None:
    common = ["--scenario", "S8", "--exposures", "3", "--seed", "5", "--workers", "1", *overrides]
    report_path = tmp_path / "bound.json"
    argv = ["bound", *common, "--coarse-step-nm", "50", "--fine-step-nm", "10"]
    plot = tmp_path / "bound.png"
    assert main([*argv, "--quiet", "--out", str(report_path), "--plot", str(plot)]) == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    brief = json.loads(capsys.readouterr().out)
    assert brief["summary"]["n_exposures"] == 3 and brief["scenario"] == "S8"
    assert brief["magnitude"] == (14.0 if overrides else 15.0)
    assert brief["diversity_range_nm"] == ([150.0, 250.0] if overrides else None)
    report = json.loads(report_path.read_text())
    assert report["summary"] == brief["summary"]
    assert main(["generate", *common, "--quiet", "--out", str(tmp_path / "ds")]) == 0
    _, objs = split_directory(tmp_path / "ds")
    truth = np.concatenate([o.table["FOCUSNM"] for o in objs])
    np.testing.assert_allclose(report["exposures"]["truth_nm"], truth, atol=1e-3)
    err = np.array(report["exposures"]["mean_nm"]) - truth
    assert brief["summary"]["rmse_nm"] == pytest.approx(np.sqrt(np.mean(err**2)), abs=0.01)


def test_telling_the_residual_helps_in_a_closed_loop() -> None:
    """The observer told the residual errs less than the one that is not (the bound's point)."""
    # 16 exposures: on 4 the comparison is a coin toss at the 10 nm grid (measured
    # 20.6 against 33.3 nm RMS here, and 19.0 against 474.9 nm with seed 3)
    cfg = _short("S8", exposures=16, pupil_px=80)
    told = observe_batch(cfg, batch_index=0, seed=2, n_keep=16, grid=FAST_GRID)
    untold = observe_batch(
        cfg, batch_index=0, seed=2, n_keep=16, grid=FAST_GRID, residual_known=False
    )
    assert np.abs(told.mean_nm - untold.mean_nm).max() > 10.0  # the residual is used

    def rmse(b: observer_mod.ObservedBatch) -> float:
        return float(np.sqrt(np.mean((b.mean_nm - b.truth_nm) ** 2)))

    assert rmse(told) < rmse(untold)


class _TwoModes:
    """A fake renderer whose posterior has a narrow mode at each sign, 700 nm from 0."""

    camera = scenario("S8").camera  # photon noise on

    def electrons(self, residual_m: Any, focus_nm: float) -> np.ndarray:
        # pixel 0 reads |focus| sharply, pixel 1 reads its sign weakly
        return np.array([[1e4 + 2e3 * (abs(focus_nm) - 700.0) / 10.0, 100.0 + 0.004 * focus_nm]])


def test_refined_posterior_equals_the_brute_force_one() -> None:
    renderer = _TwoModes()
    frame = renderer.electrons(None, 703.0)
    floor = 25.0
    grid = ObserverGrid(coarse_step_nm=20.0, fine_step_nm=0.5)
    got = observer_mod.observe(
        renderer, np.zeros(1), frame, sodium_range_m=SODIUM_M, grid=grid, floor_var_e2=floor
    )
    f_lo, f_hi = float(sodium_focus_nm(92e3)), float(sodium_focus_nm(88e3))
    dense = np.arange(np.ceil(f_lo / 0.5), np.floor(f_hi / 0.5) + 1) * 0.5
    expected = np.stack([renderer.electrons(None, float(f)) for f in dense])
    log_post = gaussian_log_likelihood(frame, expected, floor) + focus_log_prior(dense, SODIUM_M)
    ref = summarise_posterior(dense, log_post)
    assert 0.05 < ref.p_negative < 0.5  # both modes matter
    assert got.mean_nm == pytest.approx(ref.mean_nm, abs=1e-6)
    assert got.p_negative == pytest.approx(ref.p_negative, abs=1e-9)


def test_saturated_frames_are_refused() -> None:
    cam = scenario("S8").camera.model_copy(update={"magnitude": 3.0})
    cfg = _short("S8", exposures=1, residual="none", camera=cam, pupil_px=80)
    with pytest.raises(observer_mod.SaturatedFrameError, match="full scale"):
        observe_batch(cfg, batch_index=0, seed=0, n_keep=1, grid=FAST_GRID)
    assert "full scale" in str(observer_mod.saturation_problem(cfg))
    # S8's own star is far from it
    assert observer_mod.saturation_problem(_short("S8", exposures=1, pupil_px=80)) is None


def test_untold_residual_is_the_perfect_loop() -> None:
    """With a perfect loop, telling the observer the residual changes nothing."""
    cfg = _short("S8", exposures=2, residual="none", pupil_px=80)
    told = observe_batch(cfg, batch_index=1, seed=4, n_keep=2, grid=FAST_GRID)
    untold = observe_batch(
        cfg, batch_index=1, seed=4, n_keep=2, grid=FAST_GRID, residual_known=False
    )
    np.testing.assert_allclose(untold.mean_nm, told.mean_nm, atol=1e-3)
    np.testing.assert_allclose(untold.p_negative, told.p_negative, atol=1e-6)
