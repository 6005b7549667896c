"""The focus loop: a pure state machine over per-frame estimates (injected clock).

Every ``frames_per_update`` accepted object frames the loop takes a robust
(sigma-clipped) mean of their estimates and, when ``closed``, integrates it:
``offset += gain * mean`` (conventions.md: applying the offset leaves the
residual ``e - offset``, so the closed loop drives the residual to 0), with
the change limited to ``step_limit_nm`` and the offset to
``+-offset_limit_nm``.

States (``protocol.LoopState``): ``open`` estimates without correcting,
``closed`` corrects, ``hold`` freezes the offset. A hold is either
*commanded* (the operator's ``hold``: it stays until ``open`` or ``close``)
or *automatic*: a window in which fewer than ``min_valid_fraction`` of the
object frames were accepted (guard ``low_flux`` or ``saturated``) or no
frame for ``stale_after_s`` (guard ``stale``). An automatic hold clears by
itself at the next valid window: the loop returns to the commanded state
(``open`` or ``closed``) and that window's update applies as usual.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from service.control_protocol import GAIN_MAX, GAIN_MIN, MIN_FRAMES_PER_UPDATE
from service.frames import NONFINITE_ESTIMATE, SATURATED
from service.protocol import Guard, LoopState

# the guards' names are the protocol's (service.protocol.Guard), defined there once
RANGE_CLIP = Guard.RANGE_CLIP
STEP_LIMIT = Guard.STEP_LIMIT
OFFSET_LIMIT = Guard.OFFSET_LIMIT
LOW_FLUX_GUARD = Guard.LOW_FLUX
SATURATED_GUARD = Guard.SATURATED
STALE = Guard.STALE

# the window's values are held in memory; the config file and ``set`` share the bound
MAX_FRAMES_PER_UPDATE = 100_000
# An offset beyond this is no sodium layer's (20000 nm RMS is a layer at 64 km,
# -20000 one at 154 km), and near -48065 nm the altitude itself diverges
# (service.sodium): the bound keeps sodium_km finite and meaningful.
MAX_OFFSET_LIMIT_NM = 20_000.0


class LoopParams(BaseModel):
    """Parameters of the loop (see ``service.config.LoopConfig`` for meanings and units)."""

    # finite floats only, as the config's sections: a NaN limit would pass every guard
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    gain: float = Field(gt=GAIN_MIN, le=GAIN_MAX)
    frames_per_update: int = Field(ge=MIN_FRAMES_PER_UPDATE, le=MAX_FRAMES_PER_UPDATE)
    step_limit_nm: float = Field(gt=0)
    offset_limit_nm: float = Field(gt=0, le=MAX_OFFSET_LIMIT_NM)
    min_valid_fraction: float = Field(gt=0.0, le=1.0)
    stale_after_s: float = Field(gt=0)
    clip_sigma: float = Field(gt=0)
    clip_iters: int = Field(ge=0)


@dataclass(frozen=True, slots=True)
class Update:
    """One loop update: the content of a ``focus.offset`` message, less ``t`` and ``model``."""

    seq: int
    state: LoopState
    estimate_nm: float
    estimate_err_nm: float
    frames_used: int
    frames_rejected: int
    first_frame_seq: int
    last_frame_seq: int
    delta_nm: float
    offset_nm: float
    guards: tuple[str, ...]
    # (reason, count) of the window's rejected frames, most frequent first: an
    # invalid window's guard says only low_flux or saturated, these say why
    rejected_by: tuple[tuple[str, int], ...] = ()


def sigma_clipped_mean(
    values_nm: Sequence[float], *, sigma: float, iters: int
) -> tuple[float, float, int]:
    """Sigma-clipped mean of estimates and its standard error.

    Values further than ``sigma`` standard deviations from the median are
    dropped, repeatedly (at most ``iters`` times, until nothing changes), so a
    few frames hit by a cosmic ray or a glitch do not drag the update.

    Returns
    -------
    mean_nm, stderr_nm, n_used
        ``stderr_nm`` is ``std(ddof=1) / sqrt(n)`` (0 for fewer than 2 values);
        all three are 0 for no values.
    """
    v = np.asarray(values_nm, dtype=np.float64)
    if v.size == 0:
        return 0.0, 0.0, 0
    keep = np.ones(v.size, dtype=bool)
    for _ in range(iters):
        kept = v[keep]
        sd = float(kept.std())
        if kept.size < 3 or sd == 0.0:
            break
        new = np.abs(v - float(np.median(kept))) <= sigma * sd
        if not new.any() or np.array_equal(new, keep):
            break
        keep = new
    kept = v[keep]
    n = int(kept.size)
    err = float(kept.std(ddof=1)) / math.sqrt(n) if n >= 2 else 0.0
    return float(kept.mean()), err, n


class FocusLoop:
    """The loop's state: offset, commanded state, automatic hold and the current window.

    Parameters
    ----------
    params
        Loop parameters.
    clock
        Monotonic clock, s (injected), for the stale guard.
    state
        Commanded state at start.
    offset_nm
        Offset at start (restored from the state file), nm RMS.
    update_seq
        ``seq`` of the last update already published.
    """

    def __init__(
        self,
        params: LoopParams,
        *,
        clock: Callable[[], float],
        state: LoopState = LoopState.OPEN,
        offset_nm: float = 0.0,
        update_seq: int = 0,
    ) -> None:
        self.params = params
        self._clock = clock
        self._mode = state
        self._auto_hold: str | None = None
        self.offset_nm = float(offset_nm)
        self.update_seq = int(update_seq)
        self._last_frame_s = clock()
        self._last_seq = -1
        self._clear_window()

    # ----------------------------------------------------------------- state

    @property
    def state(self) -> LoopState:
        """The effective state: ``hold`` during any hold, else the commanded state."""
        return LoopState.HOLD if self._auto_hold is not None else self._mode

    @property
    def commanded_state(self) -> LoopState:
        """The operator's state (what an automatic hold returns to)."""
        return self._mode

    @property
    def auto_hold(self) -> str | None:
        """The guard holding the loop automatically, or None."""
        return self._auto_hold

    def command(self, state: LoopState) -> None:
        """Operator ``open``, ``close`` or ``hold``; clears any automatic hold."""
        self._mode = state
        self._auto_hold = None

    def reset(self) -> None:
        """Operator ``reset``: the offset goes back to 0."""
        self.offset_nm = 0.0

    def set_params(
        self, *, gain: float | None = None, frames_per_update: int | None = None
    ) -> None:
        """Operator ``set``; validation errors leave the parameters unchanged."""
        upd: dict[str, float | int] = {}
        if gain is not None:
            upd["gain"] = gain
        if frames_per_update is not None:
            upd["frames_per_update"] = frames_per_update
        # model_validate re-checks the ranges; model_copy(update=) would not
        self.params = LoopParams.model_validate({**self.params.model_dump(), **upd})

    # ---------------------------------------------------------------- frames

    def _clear_window(self) -> None:
        self._values: list[float] = []
        self._n_clipped = 0
        self._reasons: Counter[str] = Counter()
        self._first_seq: int | None = None

    def touch(self) -> None:
        """Any frame arrived (object, background or invalid): not stale."""
        self._last_frame_s = self._clock()

    def add(
        self, frame_seq: int, estimate_nm: float | None, *, reason: str | None, clipped: bool
    ) -> Update | None:
        """Add one object frame: its guarded estimate, or the reason it was rejected.

        Returns the update when this frame completes a window. A NaN or
        infinite estimate counts as rejected (``nonfinite_estimate``): one
        would make the mean, and with it the offset, NaN for good.
        """
        self.touch()
        if self._first_seq is None:
            self._first_seq = frame_seq
        self._last_seq = frame_seq
        if reason is None and estimate_nm is not None and not math.isfinite(estimate_nm):
            reason = NONFINITE_ESTIMATE
        if reason is None and estimate_nm is not None:
            self._values.append(float(estimate_nm))
            self._n_clipped += int(clipped)
        else:
            self._reasons[reason or "rejected"] += 1
        n_acc = len(self._values)
        n_all = n_acc + sum(self._reasons.values())
        p = self.params
        if n_acc >= p.frames_per_update:
            return self._update(valid=True)
        # the window can no longer reach the valid fraction: it is invalid
        if n_all >= math.ceil(p.frames_per_update / p.min_valid_fraction - 1e-9):
            return self._update(valid=False)
        return None

    def tick(self) -> Update | None:
        """Check the stale guard; returns the update announcing a stale hold, once."""
        if self._auto_hold == STALE:
            return None
        if self._clock() - self._last_frame_s < self.params.stale_after_s:
            return None
        self._auto_hold = STALE
        # frames of the interrupted window are too old to be averaged with new ones
        self._clear_window()
        return self._emit(0.0, 0.0, 0, 0, 0.0, (STALE,))

    def final(self) -> Update:
        """A last update at shutdown: the current offset and window, no correction."""
        mean, err, _ = self._mean()
        return self._emit(mean, err, len(self._values), sum(self._reasons.values()), 0.0, ())

    # ---------------------------------------------------------------- update

    def _mean(self) -> tuple[float, float, int]:
        p = self.params
        return sigma_clipped_mean(self._values, sigma=p.clip_sigma, iters=p.clip_iters)

    def _update(self, *, valid: bool) -> Update:
        p = self.params
        mean, err, _ = self._mean()
        guards: list[str] = [RANGE_CLIP] if self._n_clipped else []
        delta = 0.0
        if not valid:
            # saturation is the actionable cause when it dominates; otherwise the star is
            # too faint or missing (low flux, zero flux, or frames the model cannot take)
            sat = self._reasons.get(SATURATED, 0)
            cause = SATURATED_GUARD if sat * 2 > sum(self._reasons.values()) else LOW_FLUX_GUARD
            self._auto_hold = cause
            guards.append(cause)
        else:
            self._auto_hold = None  # a valid window ends any automatic hold
            if self._mode is LoopState.CLOSED:
                delta = p.gain * mean
                if abs(delta) > p.step_limit_nm:
                    delta = math.copysign(p.step_limit_nm, delta)
                    guards.append(STEP_LIMIT)
                new = self.offset_nm + delta
                if abs(new) > p.offset_limit_nm:
                    new = math.copysign(p.offset_limit_nm, new)
                    delta = new - self.offset_nm
                    guards.append(OFFSET_LIMIT)
                self.offset_nm = new
        upd = self._emit(
            mean, err, len(self._values), sum(self._reasons.values()), delta, tuple(guards)
        )
        self._clear_window()
        return upd

    def _emit(
        self,
        mean_nm: float,
        err_nm: float,
        used: int,
        rejected: int,
        delta_nm: float,
        guards: tuple[str, ...],
    ) -> Update:
        """The next update (``seq`` + 1) of the current window and offset."""
        self.update_seq += 1
        first = self._first_seq if self._first_seq is not None else self._last_seq
        return Update(
            seq=self.update_seq,
            state=self.state,
            estimate_nm=mean_nm,
            estimate_err_nm=err_nm,
            frames_used=used,
            frames_rejected=rejected,
            first_frame_seq=first,
            last_frame_seq=self._last_seq,
            delta_nm=delta_nm,
            offset_nm=self.offset_nm,
            guards=guards,
            rejected_by=tuple(self._reasons.most_common()),
        )
