"""The live bench and the replay when the simulator falls behind its schedule.

Added for the 2026-12-15 mutation audit of sim_bench (round 1), finding 4 (L11 in
``sim_bench/live.py``,
R2 and R3 in ``sim_bench/replay.py``). A fake clock whose monotonic time advances by three
frame periods for each slow frame stands in for a simulator that cannot keep up for a while
(a hiccup). Once behind by more than a frame, both publishers must restart their schedule
from "now": no burst of back-to-back frames to catch up (the daemon's staleness guard and
window logic assume the configured rate), no sleep with a zero or negative wait, and the
"cannot keep up" warning logged once, not per frame and not never.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, cast

import numpy as np
import numpy.typing as npt
import pytest
from test_e2e_support import OracleStream

from service.outgoing import OutgoingFrame
from service.protocol import FrameKind, decode_frame
from sim_bench.drift import ConstantDrift
from sim_bench.live import LiveBench, LiveConfig
from sim_bench.live_sockets import BenchSockets
from sim_bench.replay import ReplayConfig, replay

RATE_HZ = 100.0
PERIOD_S = 1.0 / RATE_HZ
LAG_PERIODS = 3.0  # a slow frame takes this many periods: behind by more than one
FAST, SLOW, AFTER = 5, 10, 20  # frames on time, frames of the hiccup, frames after it
N_FRAMES = FAST + SLOW + AFTER
TOL_S = 1e-6  # header times are wall-clock floats near 1.7e9 s (ulp 2.4e-7 s)


class _FakeClock:
    """Monotonic time that moves only when the test says so or the code sleeps.

    ``sleeps`` records every wait asked for after the start-up delay.
    """

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []
        self.started = False

    def time(self) -> float:
        return 1.7e9 + self.now

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float, stop: threading.Event) -> bool:
        if self.started:
            self.sleeps.append(seconds)
        self.started = True  # the first sleep is the start-up delay
        self.now += max(seconds, 0.0)
        return stop.is_set()

    def work(self, frame_index: int) -> None:
        """Time spent making frame ``frame_index``: three periods during the hiccup."""
        if FAST <= frame_index < FAST + SLOW:
            self.now += LAG_PERIODS * PERIOD_S


class _SlowStream(OracleStream):
    """The oracle stream, with each exposure taking the fake clock's ``work`` time."""

    def __init__(self, clock: _FakeClock) -> None:
        super().__init__(np.random.default_rng(0))
        self._clock = clock
        self.n = 0

    def next_exposure(self, focus_nm: float) -> tuple[npt.NDArray[np.uint16], dict[str, Any]]:
        self._clock.work(self.n)
        self.n += 1
        return super().next_exposure(focus_nm)


class _Frames:
    """The frames PUB socket: records each frame's header time; stops after ``N_FRAMES``."""

    def __init__(self, stop: threading.Event) -> None:
        self.t: list[float] = []
        self._stop = stop

    def send_multipart(self, parts: list[bytes]) -> None:
        header, _pixels = decode_frame(parts)
        self.t.append(header.t)
        if len(self.t) >= N_FRAMES:
            self._stop.set()

    def close(self, linger: int | None = None) -> None:
        pass


def _warnings(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.levelno == logging.WARNING and text in r.getMessage()
    ]


def _assert_paced(t: list[float], clock: _FakeClock) -> None:
    """Frames at least one period apart, and exactly one period apart after the hiccup."""
    gaps = np.diff(np.array(t))
    assert len(t) == N_FRAMES
    assert gaps.min() >= PERIOD_S - TOL_S, gaps  # no burst to catch up
    np.testing.assert_allclose(gaps[FAST + SLOW :], PERIOD_S, atol=TOL_S)  # back to the rate
    assert all(s > 0.0 for s in clock.sleeps), clock.sleeps  # never a zero or negative wait


def test_live_bench_behind_schedule_resets_instead_of_bursting(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """After a slow spell the bench publishes at its rate again, and says once it lagged."""
    clock = _FakeClock()
    stop = threading.Event()
    frames = _Frames(stop)
    bench = LiveBench(
        config=LiveConfig(
            rate_hz=RATE_HZ, startup_delay_s=0.0, offsets_endpoint=None, control_endpoint=None
        ),
        stream=_SlowStream(clock),
        drift=ConstantDrift(altitude_m=90_000.0),
        sockets=BenchSockets(frames=cast(Any, frames), offsets=None, control=None),
        clock=cast(Any, clock),
    )
    with caplog.at_level(logging.WARNING, logger="sim_bench.live"):
        assert bench.run(stop) == N_FRAMES
    _assert_paced(frames.t, clock)
    # the slow frames are spaced by the time they took, not squeezed
    np.testing.assert_allclose(
        np.diff(frames.t)[FAST : FAST + SLOW], LAG_PERIODS * PERIOD_S, atol=TOL_S
    )
    assert len(_warnings(caplog, "cannot keep up")) == 1


def test_replay_behind_schedule_resets_instead_of_bursting(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A replay whose sends stall for a while resumes at its rate, and warns once."""
    clock = _FakeClock()
    stop = threading.Event()
    sent_t: list[float] = []
    frame = OutgoingFrame(
        pixels=np.zeros((4, 4), dtype=np.uint16),
        kind=FrameKind.OBJECT,
        band="K",
        pixscale_arcsec=0.05,
        exptime_s=0.01,
    )

    def send(parts: list[bytes]) -> None:
        header, _pixels = decode_frame(parts)
        clock.work(len(sent_t))  # the send of frame i takes the hiccup's time
        sent_t.append(header.t)

    config = ReplayConfig(rate_hz=RATE_HZ, startup_delay_s=0.0, loop=False)
    with caplog.at_level(logging.WARNING, logger="sim_bench.replay"):
        n = replay([frame] * N_FRAMES, config=config, send=send, stop=stop, clock=cast(Any, clock))
    assert n == N_FRAMES
    _assert_paced(sent_t, clock)
    assert len(_warnings(caplog, "cannot keep up")) == 1
