"""Scenario checks the 2026-12-15 mutation audit of sim_bench (round 2) found untested.

Findings A8, SC4 and P1:

- A8: ``--sodium-range-km`` refuses a HI above 110 km in ``generate`` and ``bound``.
- SC4: the window side is odd for any ``--sampling``, so the star sits on the central pixel.
- P1: ``derive_seed`` gives the ramp's background and each of its steps a seed of its own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import one_line_error

from sim_bench.arguments import resolve_ramp, resolve_scenario
from sim_bench.cli import main
from sim_bench.exposure import simulate_batch
from sim_bench.planning import DatasetError, derive_seed
from sim_bench.ramp_writer import ramp_plan

# --- A8: the sodium layer lies between 70 and 110 km -------------------------------------------


@pytest.mark.parametrize("hi_km", ["120", "920", "110.5"])
def test_generate_refuses_a_sodium_range_above_110_km(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], in_process: None, hi_km: str
) -> None:
    """``88 920`` is a typing error: labels far beyond any sodium focus must not be written."""
    out = tmp_path / "out"
    argv = ["generate", "--scenario", "S4", "--exposures", "1", "--workers", "1", "--quiet"]
    assert main([*argv, "--sodium-range-km", "88", hi_km, "--out", str(out)]) == 2
    line = one_line_error(capsys)
    assert "--sodium-range-km" in line and "110" in line
    assert not out.exists()


def test_bound_refuses_a_sodium_range_above_110_km(
    capsys: pytest.CaptureFixture[str], in_process: None
) -> None:
    """``bound`` takes the same overrides as ``generate``, and the same limits."""
    argv = ["bound", "--scenario", "S8", "--exposures", "1", "--workers", "1", "--quiet"]
    grid = ["--coarse-step-nm", "50", "--fine-step-nm", "10"]
    assert main([*argv, *grid, "--sodium-range-km", "88", "120"]) == 2
    assert "--sodium-range-km" in one_line_error(capsys)


def test_sodium_range_limits_are_inclusive_at_110_km() -> None:
    """HI = 110 km is allowed (the help says HI <= 110); anything above is refused."""
    cfg = resolve_scenario("S4", sodium_range_km=(88.0, 110.0))
    assert cfg.sodium_range_m == (88e3, 110e3)
    with pytest.raises(DatasetError, match="--sodium-range-km"):
        resolve_scenario("S4", sodium_range_km=(88.0, 110.001))


# --- SC4: odd windows -------------------------------------------------------------------------


def test_frame_side_is_odd_for_any_sampling() -> None:
    """An even side puts the optical axis on a pixel corner, not the central pixel."""
    assert resolve_scenario("S5", sampling=0.6).camera.frame_shape == (59, 59)
    for sampling in (0.25, 1 / 3, 0.45, 0.5, 0.6, 0.7, 0.9, 1.0, 1.3, 2.0):
        camera = resolve_scenario("S5", sampling=sampling).camera
        ny, nx = camera.frame_shape
        assert ny == nx and ny % 2 == 1, (sampling, ny)
        assert ny * camera.pixel_arcsec >= 1.5  # the window still covers 1.5 arcsec
        assert (ny - 2) * camera.pixel_arcsec < 1.5  # and is the smallest odd one that does


def test_star_sits_on_the_central_pixel_at_an_even_raw_side() -> None:
    """Sampling 0.6 needs 58 px for 1.5 arcsec: the frame is 59 px and the star at (29, 29)."""
    cfg = resolve_scenario("S7", sampling=0.6)  # noiseless camera
    assert cfg.camera.noiseless
    small = cfg.model_copy(update={"residual": "none", "steps_per_batch": 10, "discard_steps": 0})
    frame = np.asarray(simulate_batch(small, batch_index=0, seed=1).frames[0], dtype=np.float64)
    assert frame.shape == (59, 59)
    star = frame - np.median(frame)
    y, x = np.indices(star.shape)
    centre = (frame.shape[0] - 1) / 2
    # focus and astigmatic diversity are even modes: the PSF stays centred on the axis
    assert (star * y).sum() / star.sum() == pytest.approx(centre, abs=0.05)
    assert (star * x).sum() / star.sum() == pytest.approx(centre, abs=0.05)
    assert np.unravel_index(int(star.argmax()), star.shape) == (centre, centre)


# --- P1: distinct task seeds ------------------------------------------------------------------


def test_background_and_step_seeds_are_distinct() -> None:
    """The ramp seeds its background with ``(s, 0)`` and step i with ``(s, 1, i)``.

    Equal seeds would make the background's noise and a step's noise one stream,
    which the background subtraction would then partly cancel.
    """
    for seed in (0, 7, 12345):
        background = derive_seed(seed, 0)
        steps = [derive_seed(seed, 1, i) for i in range(50)]
        assert background not in steps
        assert len({background, *steps}) == 51
        assert derive_seed(seed, 1, 0) != derive_seed(seed, 0)
        # the path's every element counts, not only its last
        assert derive_seed(seed, 2, 0) != derive_seed(seed, 1, 0)
    assert derive_seed(7, 1, 3) == derive_seed(7, 1, 3)  # and it is reproducible


def test_ramp_plan_gives_its_background_a_seed_of_its_own() -> None:
    """What the ramp writer uses: no step shares the background's seed."""
    plan = ramp_plan(resolve_ramp("T1"), seed=7)
    steps = [plan.step_seed(i) for i in range(len(plan.focus_nm))]
    assert len(steps) > 1 and len(set(steps)) == len(steps)
    assert plan.background_seed not in steps
