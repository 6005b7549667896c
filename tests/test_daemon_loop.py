"""The focus loop state machine with a fake clock: integration, guards, holds."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from service.config import LoopConfig
from service.loop import (
    MAX_FRAMES_PER_UPDATE,
    FocusLoop,
    LoopParams,
    Update,
    sigma_clipped_mean,
)
from service.protocol import LoopState


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _params(**over: float) -> LoopParams:
    base = {
        "gain": 0.5,
        "frames_per_update": 5,
        "step_limit_nm": 100.0,
        "offset_limit_nm": 300.0,
        "min_valid_fraction": 0.5,
        "stale_after_s": 2.0,
        "clip_sigma": 3.0,
        "clip_iters": 5,
    }
    base.update(over)
    return LoopParams.model_validate(base)


def _loop(state: LoopState = LoopState.CLOSED, **over: float) -> tuple[FocusLoop, FakeClock]:
    clock = FakeClock()
    return FocusLoop(_params(**over), clock=clock, state=state), clock


def _feed(loop: FocusLoop, values: list[float], start: int = 0) -> list[Update]:
    out = []
    for i, v in enumerate(values):
        u = loop.add(start + i, v, reason=None, clipped=False)
        if u is not None:
            out.append(u)
    return out


def test_sigma_clipped_mean_rejects_outliers() -> None:
    rng = np.random.default_rng(1)
    v = [*rng.normal(50.0, 5.0, 400), 5000.0, -4000.0, 3000.0]
    mean, err, n = sigma_clipped_mean(v, sigma=3.0, iters=5)
    assert n <= 400
    assert abs(mean - 50.0) < 4 * err + 1e-9
    assert err == pytest.approx(5.0 / np.sqrt(n), rel=0.15)
    naive = float(np.mean(v))
    assert abs(naive - 50.0) > abs(mean - 50.0)
    assert sigma_clipped_mean([], sigma=3, iters=5) == (0.0, 0.0, 0)
    assert sigma_clipped_mean([7.0], sigma=3, iters=5) == (7.0, 0.0, 1)


def test_closed_loop_converges_with_the_sign_convention() -> None:
    # The bench: residual = true focus - applied offset (conventions.md).
    loop, _ = _loop(gain=0.5, step_limit_nm=1000.0, offset_limit_nm=2000.0)
    rng = np.random.default_rng(2)
    true_nm = 400.0
    seq = 0
    for _ in range(25):
        resid = true_nm - loop.offset_nm
        upd = _feed(loop, list(resid + rng.normal(0, 10, 5)), seq)
        seq += 5
        assert len(upd) == 1 and upd[0].state is LoopState.CLOSED
    assert abs(true_nm - loop.offset_nm) < 15.0


def test_update_fields_and_open_state() -> None:
    loop, _ = _loop(LoopState.OPEN)
    (u,) = _feed(loop, [10.0, 12.0, 8.0, 10.0, 10.0], start=40)
    assert (u.first_frame_seq, u.last_frame_seq, u.frames_used, u.frames_rejected) == (40, 44, 5, 0)
    assert u.estimate_nm == pytest.approx(10.0)
    assert u.estimate_err_nm == pytest.approx(np.std([10, 12, 8, 10, 10], ddof=1) / np.sqrt(5))
    assert u.delta_nm == 0.0 and u.offset_nm == 0.0 and u.state is LoopState.OPEN
    assert u.seq == 1
    loop.command(LoopState.CLOSED)
    (u2,) = _feed(loop, [10.0] * 5, start=45)
    assert u2.seq == 2 and u2.delta_nm == pytest.approx(5.0) and u2.offset_nm == pytest.approx(5.0)


def test_step_and_offset_limits() -> None:
    loop, _ = _loop()
    (u,) = _feed(loop, [500.0] * 5)
    assert u.delta_nm == 100.0 and "step_limit" in u.guards
    (u,) = _feed(loop, [-500.0] * 5)
    assert u.delta_nm == -100.0 and u.offset_nm == 0.0
    for _ in range(3):
        (u,) = _feed(loop, [500.0] * 5)
    assert u.offset_nm == 300.0 and "offset_limit" not in u.guards
    (u,) = _feed(loop, [500.0] * 5)
    assert u.offset_nm == 300.0 and u.delta_nm == 0.0 and "offset_limit" in u.guards
    (u,) = _feed(loop, [150.0] * 5)
    assert u.guards == ("offset_limit",)  # 75 nm step, but the offset stays at the limit


def test_range_clip_is_reported_per_update() -> None:
    loop, _ = _loop()
    for i in range(4):
        assert loop.add(i, 10.0, reason=None, clipped=False) is None
    u = loop.add(4, 600.0, reason=None, clipped=True)
    assert u is not None and u.guards[0] == "range_clip"


def test_invalid_window_holds_then_returns_to_commanded_state() -> None:
    for mode in (LoopState.CLOSED, LoopState.OPEN):
        loop, _ = _loop(mode)
        loop.offset_nm = 50.0
        out = []
        for i in range(10):  # 10 = 5 / 0.5 object frames, 2 accepted
            reason = None if i < 2 else "low_flux"
            u = loop.add(i, 20.0 if reason is None else None, reason=reason, clipped=False)
            if u is not None:
                out.append(u)
        assert len(out) == 1
        held = out[0]
        assert held.state is LoopState.HOLD and held.guards == ("low_flux",)
        assert (held.frames_used, held.frames_rejected, held.delta_nm) == (2, 8, 0.0)
        assert held.offset_nm == 50.0 and loop.state is LoopState.HOLD
        (u,) = _feed(loop, [20.0] * 5, start=10)
        assert u.state is mode and loop.state is mode
        assert u.delta_nm == (10.0 if mode is LoopState.CLOSED else 0.0)


def test_saturation_dominated_window_is_flagged_saturated() -> None:
    loop, _ = _loop()
    out = [loop.add(i, None, reason="saturated", clipped=False) for i in range(10)]
    (u,) = [x for x in out if x is not None]
    assert u.guards == ("saturated",) and u.estimate_nm == 0.0 and u.frames_used == 0


def test_operator_hold_is_not_cleared_by_valid_frames() -> None:
    loop, _ = _loop()
    loop.command(LoopState.HOLD)
    (u,) = _feed(loop, [50.0] * 5)
    assert u.state is LoopState.HOLD and u.delta_nm == 0.0
    loop.command(LoopState.CLOSED)
    (u,) = _feed(loop, [50.0] * 5)
    assert u.state is LoopState.CLOSED and u.delta_nm == 25.0


def test_stale_hold_once_then_clears() -> None:
    loop, clock = _loop()
    _feed(loop, [10.0] * 3)
    clock.t += 1.9
    assert loop.tick() is None
    clock.t += 0.2
    u = loop.tick()
    assert u is not None and u.guards == ("stale",) and u.state is LoopState.HOLD
    assert u.frames_used == 0
    clock.t += 10
    assert loop.tick() is None  # announced once
    # the interrupted window was dropped: 5 fresh frames make the next update
    (u,) = _feed(loop, [10.0] * 5, start=3)
    assert u.state is LoopState.CLOSED and u.frames_used == 5


def test_set_params_refuses_and_keeps_old_values() -> None:
    loop, _ = _loop()
    with pytest.raises(ValidationError):
        loop.set_params(gain=0.2, frames_per_update=0)
    assert (loop.params.gain, loop.params.frames_per_update) == (0.5, 5)
    # the same bound as the config file's, so `set` cannot reach what a restart refuses
    with pytest.raises(ValidationError):
        loop.set_params(frames_per_update=MAX_FRAMES_PER_UPDATE + 1)
    assert loop.params.frames_per_update == 5
    with pytest.raises(ValidationError):
        LoopConfig(frames_per_update=MAX_FRAMES_PER_UPDATE + 1)
    loop.set_params(frames_per_update=2)
    assert len(_feed(loop, [1.0] * 4)) == 2


def test_reset_and_final_update() -> None:
    loop, _ = _loop()
    _feed(loop, [40.0] * 5)
    loop.add(5, 30.0, reason=None, clipped=False)
    fin = loop.final()
    assert fin.delta_nm == 0.0 and fin.offset_nm == 20.0 and fin.frames_used == 1
    loop.reset()
    assert loop.offset_nm == 0.0


def _normal_quantiles(n: int = 100) -> list[float]:
    """n values spread as a unit normal (deterministic: its quantiles)."""
    from statistics import NormalDist

    return [NormalDist().inv_cdf((i + 0.5) / n) for i in range(n)]


def test_sigma_clipping_is_three_sigma_about_the_median_until_nothing_changes() -> None:
    base = _normal_quantiles()
    # +6 survives the first pass (the +40 inflates the spread) and goes in the
    # second: two passes, at 3 sigma (6 sigma would keep it)
    v = [*base, 6.0, 40.0]
    assert sigma_clipped_mean(v, sigma=3.0, iters=5)[2] == 100
    assert sigma_clipped_mean(v, sigma=3.0, iters=1)[2] == 101
    assert sigma_clipped_mean(v, sigma=6.0, iters=5)[2] == 101
    # no iterations: no clipping
    mean, _, n = sigma_clipped_mean([1.0, 2.0, 3.0, 100.0], sigma=3.0, iters=0)
    assert (mean, n) == (26.5, 4)
    # ten frames at +8 lie 3.15 sigma from the median but 2.9 sigma from the
    # mean, which they pull: the centre must be the median
    assert sigma_clipped_mean([*base, *([8.0] * 10)], sigma=3.0, iters=5)[2] == 100


def test_a_stale_hold_drops_the_interrupted_window() -> None:
    loop, clock = _loop()
    _feed(loop, [1000.0] * 3)
    clock.t += 2.0  # exactly stale_after_s: stale
    u = loop.tick()
    assert u is not None and u.guards == ("stale",)
    (u,) = _feed(loop, [10.0] * 5, start=3)
    assert (u.first_frame_seq, u.last_frame_seq) == (3, 7)
    assert u.estimate_nm == pytest.approx(10.0)


def test_the_hold_cause_is_the_majority_of_the_rejections() -> None:
    for n_sat, cause in ((3, "low_flux"), (6, "saturated"), (5, "low_flux")):
        loop, _ = _loop()
        reasons = ["saturated"] * n_sat + ["low_flux"] * (10 - n_sat)
        out = [loop.add(i, None, reason=r, clipped=False) for i, r in enumerate(reasons)]
        (u,) = [x for x in out if x is not None]
        assert u.guards == (cause,), (n_sat, u.guards)


def test_a_step_exactly_at_the_limit_is_not_flagged() -> None:
    loop, _ = _loop()
    (u,) = _feed(loop, [200.0] * 5)  # gain 0.5: a step of exactly 100 nm
    assert u.delta_nm == 100.0 and "step_limit" not in u.guards
