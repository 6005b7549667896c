"""Truth-log reading, the exposure stream's discard steps and the random-walk drift.

Added for the 2026-12-15 mutation audit of sim_bench (round 1), findings 6 (L14:
``read_truth_log`` skips a
partial last line), 7 (S3: ``ExposureStream`` runs its ``discard_steps`` at construction)
and 8 (D2 and D4: the random-walk drift reflects at its altitude bounds and is interpolated
between its steps).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bench.drift import (
    LAYER_MAX_M,
    LAYER_MIN_M,
    DriftConfig,
    DriftKind,
    RandomWalkDrift,
    make_drift,
)
from sim_bench.scenarios import scenario
from sim_bench.stream import ExposureStream
from sim_bench.truthlog import TruthLog, read_truth_log

# ------------------------------------------------------------------- truth log (6, L14)


def test_read_truth_log_skips_a_partial_last_line(tmp_path: Path) -> None:
    """A bench killed mid-write leaves a cut last row; the demo's report must still read the log.

    Kept, the cut row would make the rows ragged and the report raise.
    """
    path = tmp_path / "truth.csv"
    with path.open("w", newline="") as f:
        log = TruthLog(f)
        log.write(time_s=10.0, sodium_focus_nm=300.0, offset_nm=50.0, seq=0)
        log.write(time_s=10.1, sodium_focus_nm=301.0, offset_nm=60.0, seq=1)
        f.write("12.5,100.0,3")  # cut after three of five columns, no newline
    rows = read_truth_log(path)
    np.testing.assert_array_equal(rows.seq, [0, 1])
    np.testing.assert_allclose(rows.t, [10.0, 10.1])
    np.testing.assert_allclose(rows.sodium_focus_nm, [300.0, 301.0])
    np.testing.assert_allclose(rows.offset_nm, [50.0, 60.0])
    np.testing.assert_allclose(rows.residual_focus_nm, [250.0, 241.0])


# ------------------------------------------------------------------- discard steps (7, S3)


def test_stream_runs_its_discard_steps_before_the_first_exposure() -> None:
    """The first live frame comes after the scenario's discard steps, from a converged loop.

    Without the discard the first frames would carry the unconverged AO loop (nearly the full
    atmosphere) that the scenario's discard exists to skip.
    """
    cfg = scenario("S4")
    per_exposure = cfg.camera.steps_per_exposure
    assert cfg.discard_steps > 0 and cfg.discard_steps % per_exposure == 0
    _frame, first = ExposureStream(config=cfg, seed=0).next_exposure(0.0)
    assert first["step"] == cfg.discard_steps
    assert first["time_s"] == pytest.approx(cfg.discard_steps * cfg.loop_dt_s)
    # the same loop without a discard: its exposure number discard/per_exposure is the
    # stream's first one (same loop state, so the same diversity-mode coefficient)
    raw = ExposureStream(config=cfg.model_copy(update={"discard_steps": 0}), seed=0)
    raw_truth = [raw.next_exposure(0.0)[1] for _ in range(cfg.discard_steps // per_exposure + 1)]
    assert raw_truth[0]["step"] == 0.0
    assert first["astig_nm"] == raw_truth[-1]["astig_nm"]
    # and the discarded start is the unconverged one: further from the bench's diversity
    div = cfg.camera.diversity_nm
    assert abs(raw_truth[0]["astig_nm"] - div) > abs(first["astig_nm"] - div)


# ------------------------------------------------------------------- random walk (8, D2, D4)


def _walk(start_km: float, *, step_s: float = 1.0, seed: int = 0) -> RandomWalkDrift:
    drift = make_drift(
        DriftConfig(
            kind=DriftKind.RANDOM_WALK,
            start_km=start_km,
            sigma_km_per_sqrt_hour=20.0,
            step_s=step_s,
        ),
        rng=np.random.default_rng(seed),
    )
    assert isinstance(drift, RandomWalkDrift)
    return drift


@pytest.mark.parametrize("start_km", [81.0, 99.0])
def test_random_walk_is_reflected_into_the_layer(start_km: float) -> None:
    """A fast walk (20 km/sqrt(h)) near a limit, sampled for 10 h, never leaves 80-100 km.

    A long demo at high time compression must not walk the layer out of the sky.
    """
    w = _walk(start_km)
    t = np.arange(0.0, 10 * 3600.0, 0.5)  # on the steps and half-way between them
    alt = np.array([w.altitude_m(float(x)) for x in t])
    assert alt.min() >= LAYER_MIN_M and alt.max() <= LAYER_MAX_M
    # the walk did reach the near limit (so the reflection was exercised) and moved freely
    near = LAYER_MIN_M if start_km < 90.0 else LAYER_MAX_M
    assert np.abs(alt - near).min() < 100.0
    assert alt.max() - alt.min() > 10e3


def test_random_walk_is_interpolated_between_its_steps() -> None:
    """Between two steps the altitude (and so the focus) moves linearly, not as a staircase."""
    w = _walk(90.0, step_s=10.0)
    a0, a10, a20 = w.altitude_m(0.0), w.altitude_m(10.0), w.altitude_m(20.0)
    assert a10 != a0 and a20 != a10
    assert w.altitude_m(5.0) == pytest.approx((a0 + a10) / 2, abs=1e-6)
    assert w.altitude_m(12.5) == pytest.approx(0.75 * a10 + 0.25 * a20, abs=1e-6)
    focus = [w.focus_nm(float(x)) for x in np.linspace(0.0, 10.0, 11)]
    assert len(set(focus)) == 11  # every sample within the step differs
    assert np.all(np.diff(focus) > 0) or np.all(np.diff(focus) < 0)
