"""On-bench focus ramps: the light each step sees, its step count and its file names.

Tests added after the 2026-12-15 mutation audit of sim_bench (round 1; findings 1, 2 and 3;
ids RA1, RA3,
RA4, RA5 and RW1): the bench's focus offset reaches the light but not the label, each step draws
its own diversity and records it, the weak residual has the RMS it is configured with, the last
step of a ramp is not lost to float rounding, and step files sort in ramp order past 1000 steps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

import sim_bench.ramp
from service.fitsread import read_frame_file
from sim_bench.execution import ExecutionConfig
from sim_bench.exposure import ExposureRenderer, shared_pupil
from sim_bench.ramp import (
    MAX_RAMP_STEPS,
    RampConfig,
    ramp_focus_values_nm,
    ramp_preset,
    ramp_step_count,
    ramp_step_diversity_nm,
    simulate_ramp_step,
)
from sim_bench.ramp_writer import generate_ramp, ramp_plan, step_file_name
from sim_bench.scenarios import CameraConfig
from sim_bench.zernike import ModeProjector, polar_grid, zernike_basis

IN_PROCESS = ExecutionConfig(workers=1, in_process=True)
PUPIL_PX = 32  # small grid: these checks compare the simulator with itself, not with the sky
RESIDUAL_MODES = tuple(range(5, 22))  # Z5..Z21, the bench residual's modes


def noiseless_trick() -> CameraConfig:
    """TRICK in K as in the T1 preset, with no noise: frames are expected ADU (float32)."""
    cam = ramp_preset("T1").camera
    return cam.model_validate(
        cam.model_dump() | {"photon_noise": False, "read_noise_e": 0.0, "background_e_per_px": 0.0}
    )


def small_ramp(**kw: Any) -> RampConfig:
    """A 5-step -40..40 nm ramp on a small pupil grid; ``kw`` overrides any field."""
    fields: dict[str, Any] = {
        "name": "TEST",
        "camera": noiseless_trick(),
        "start_nm": -40.0,
        "stop_nm": 40.0,
        "step_nm": 20.0,
        "shots_per_step": 2,
        "n_background": 1,
        "pupil_px": PUPIL_PX,
    }
    return RampConfig(**(fields | kw))


def expected_adu(
    camera: CameraConfig, focus_nm: float, *, pupil_px: int = PUPIL_PX
) -> npt.NDArray[np.float64]:
    """Noiseless ADU of a shot with no residual and no NCPA at TRICK focus ``focus_nm``."""
    renderer = ExposureRenderer(camera=camera, pupil=shared_pupil(pupil_px))
    zeros = np.zeros((camera.steps_per_exposure, pupil_px, pupil_px), dtype=np.float32)
    e = renderer.electrons(zeros, focus_nm).astype(np.float64)
    return e / camera.gain_e_per_adu + camera.bias_adu


# ---- finding 1: ramp physics (RA3, RA4, RA5) -------------------------------------------------


def test_bench_focus_offset_shifts_the_light_but_not_the_label() -> None:
    """RA3: TRICK sees commanded focus + the bench offset; the label stays the commanded focus.

    The uncalibrated offset is what the paper's mean removal absorbs; a ramp rendered
    without it would be 20 nm off its light and bias every validity score made on it.
    """
    cfg = small_ramp(ncpa_nm=(), residual_rms_nm=0.0)
    assert cfg.focus_offset_nm == 20.0
    focus = ramp_focus_values_nm(cfg)
    for step in (0, 3):
        shots, label = simulate_ramp_step(cfg, step_index=step, seed=1)
        assert label == focus[step]
        truth = expected_adu(cfg.camera, float(focus[step]) + cfg.focus_offset_nm)
        for shot in shots:
            np.testing.assert_allclose(shot, truth, rtol=1e-5, atol=1e-4)
        # the check can tell: the light at the commanded focus alone is different
        commanded = expected_adu(cfg.camera, float(focus[step]))
        assert np.abs(commanded - truth).max() > 100 * (1e-5 * truth.max() + 1e-4)


def test_offset_ramp_equals_a_shifted_ramp_without_offset() -> None:
    """RA3 with the bench's NCPA and residual on: an offset of 20 nm is a ramp 20 nm later.

    Same step index and seed means the same residual and detector draws, so the frames
    of commanded f with offset 20 must be those of commanded f + 20 with no offset.
    """
    cfg = small_ramp(focus_offset_nm=20.0)
    shifted = small_ramp(focus_offset_nm=0.0, start_nm=-20.0, stop_nm=60.0)
    for step in (1, 4):
        shots, label = simulate_ramp_step(cfg, step_index=step, seed=5)
        other, other_label = simulate_ramp_step(shifted, step_index=step, seed=5)
        assert other_label == label + 20.0
        np.testing.assert_allclose(shots, other, rtol=1e-5, atol=1e-4)


def test_each_step_draws_its_own_diversity_from_the_range() -> None:
    """RA4: with a diversity range, steps of one seed get different diversities in range.

    A ramp made to validate a model trained on a range must sample that range over
    its steps, not repeat one draw.
    """
    cfg = small_ramp(diversity_range_nm=(100.0, 300.0), start_nm=-90.0, stop_nm=90.0)
    assert cfg.n_steps == 10
    draws = [ramp_step_diversity_nm(cfg, step_index=i, seed=11) for i in range(cfg.n_steps)]
    assert len(set(draws)) == len(draws)
    assert all(100.0 <= d <= 300.0 for d in draws)
    assert max(draws) - min(draws) > 50.0  # spread over the 200 nm range, not clustered
    again = [ramp_step_diversity_nm(cfg, step_index=i, seed=11) for i in range(cfg.n_steps)]
    assert again == draws  # deterministic in (config, step, seed)
    # without a range every step has the camera's diversity
    fixed = small_ramp()
    assert ramp_step_diversity_nm(fixed, step_index=3, seed=11) == fixed.camera.diversity_nm


def test_step_files_record_the_diversity_their_light_was_rendered_with(tmp_path: Path) -> None:
    """RA4: each step file's DIVERSNM is the step's draw, and its frames show that diversity.

    A label that disagrees with the light (or one diversity for all steps) would make
    every diversity-dependent validity score meaningless.
    """
    cfg = small_ramp(
        diversity_range_nm=(100.0, 300.0), ncpa_nm=(), residual_rms_nm=0.0, shots_per_step=1
    )
    plan = ramp_plan(cfg, seed=4)
    generate_ramp(plan, tmp_path, execution=IN_PROCESS, progress=False)
    focus = ramp_focus_values_nm(cfg)
    recorded = []
    for i in range(cfg.n_steps):
        f = read_frame_file(tmp_path / plan.file_name(i))
        div = f.table["DIVERSNM"]
        assert np.all(div == div[0])
        assert div[0] == ramp_step_diversity_nm(cfg, step_index=i, seed=plan.step_seed(i))
        recorded.append(float(div[0]))
        cam = cfg.camera.model_copy(update={"diversity_nm": float(div[0])})
        truth = expected_adu(cam, float(focus[i]) + cfg.focus_offset_nm)
        np.testing.assert_allclose(f.data[0], truth, rtol=1e-5, atol=1e-4)
    assert len(set(recorded)) == cfg.n_steps


def test_residual_rms_is_split_over_its_seventeen_modes(monkeypatch: pytest.MonkeyPatch) -> None:
    """RA5: ``residual_rms_nm`` is the residual's total RMS, each of Z5..Z21 holding 1/sqrt(17).

    The bench residual is meant to be weak (10 nm); not splitting it over its modes makes
    it 41 nm, and the ramp's frames are then blurrier than the bench they stand for.
    """
    seen: list[npt.NDArray[np.float64]] = []

    class RecordingRenderer(ExposureRenderer):
        def electrons(
            self, residual_m: npt.NDArray[Any], focus_nm: float
        ) -> npt.NDArray[np.float32]:
            seen.append(np.array(residual_m, dtype=np.float64))
            return super().electrons(residual_m, focus_nm)

    monkeypatch.setattr(sim_bench.ramp, "ExposureRenderer", RecordingRenderer)
    cfg = small_ramp(ncpa_nm=(), residual_rms_nm=10.0, shots_per_step=20)
    simulate_ramp_step(cfg, step_index=2, seed=3)
    maps = np.concatenate(seen)  # (shots * loop steps, n, n), m; no NCPA: residual alone
    assert maps.shape[0] == cfg.shots_per_step * cfg.camera.steps_per_exposure
    rho, _ = polar_grid(n_px=PUPIL_PX)
    disk = (rho <= 1.0).astype(np.float64)
    basis = zernike_basis(RESIDUAL_MODES, n_px=PUPIL_PX)
    coeff_nm = ModeProjector(basis=basis, weights=disk).coefficients(maps) * 1e9
    per_mode = cfg.residual_rms_nm / np.sqrt(len(RESIDUAL_MODES))  # 2.43 nm
    assert np.std(coeff_nm) == pytest.approx(per_mode, rel=0.1)
    assert np.abs(coeff_nm.mean(axis=0)).max() < 0.5 * per_mode  # zero-mean draws
    # each loop step's residual has the configured total RMS
    total_rms = np.sqrt(np.mean(np.sum(coeff_nm**2, axis=1)))
    assert total_rms == pytest.approx(cfg.residual_rms_nm, rel=0.1)


# ---- finding 2: step count and float rounding (RA1) ------------------------------------------


def test_step_count_keeps_the_last_step_despite_float_rounding() -> None:
    """RA1: 0..0.3 by 0.1 is 4 steps; 0.3 / 0.1 is 2.9999999999999996 in floats.

    Both ends are documented as included: a ramp that silently drops its last step
    misses the end of the range it was asked to cover.
    """
    assert ramp_step_count(0.0, 0.3, 0.1) == 4.0
    assert ramp_step_count(-0.3, 0.0, 0.1) == 4.0
    cfg = small_ramp(start_nm=0.0, stop_nm=0.3, step_nm=0.1)
    values = ramp_focus_values_nm(cfg)
    assert cfg.n_steps == 4 and len(values) == 4
    assert values[0] == 0.0
    assert values[-1] == pytest.approx(cfg.stop_nm)
    assert len(ramp_plan(cfg, seed=0).focus_nm) == 4
    # the exact presets are unchanged: -300..300 by 10 is 61 steps
    assert ramp_step_count(-300.0, 300.0, 10.0) == 61.0


# ---- finding 3: step file names past 1000 steps (RW1) ----------------------------------------


@pytest.mark.parametrize("n_steps", [1001, MAX_RAMP_STEPS])
def test_step_names_sort_in_ramp_order_beyond_a_thousand_steps(n_steps: int) -> None:
    """RW1: replay sends files in sorted-name order, so names must sort in step order.

    With a fixed 3-digit index, step_1000 would sort before step_101 and a long ramp
    would be replayed out of order.
    """
    focus = -5000.0 + 10.0 * np.arange(n_steps)
    names = [step_file_name(i, float(f), n_steps) for i, f in enumerate(focus)]
    assert sorted(names) == names
    assert len(set(names)) == n_steps
    width = len(str(n_steps - 1))
    assert names[0] == f"step_{0:0{width}d}_m5000nm.fits"
    assert names[1000].startswith(f"step_{1000:0{width}d}_")


def test_long_ramp_plan_names_its_files_in_ramp_order() -> None:
    """RW1 through the plan: a 1001-step ramp's manifest lists its files in sorted order."""
    cfg = small_ramp(start_nm=-5000.0, stop_nm=5000.0, step_nm=10.0)
    plan = ramp_plan(cfg, seed=0)
    assert len(plan.focus_nm) == 1001
    files = [s["file"] for s in plan.manifest()["steps"]]
    assert sorted(files) == files
    assert files[101] == "step_0101_m3990nm.fits" and files[1000] == "step_1000_p5000nm.fits"
