"""Small contracts of sim_bench: the sodium training range, ExposureStream's seed, replay progress.

Low findings of the 2026-12-15 mutation audit of sim_bench (round 1): D9 (``in_sodium_range`` has an
upper altitude limit), S1 (``ExposureStream`` refuses both ``rng`` and ``seed``) and
R5 (replay's ``progress`` callback gets the number of frames sent, 1..n).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from service.outgoing import OutgoingFrame
from service.protocol import FrameKind
from service.sodium import SODIUM_MAX_M, SODIUM_MIN_M, sodium_focus_nm
from sim_bench.drift import in_sodium_range
from sim_bench.replay import Clock, ReplayConfig, replay
from sim_bench.scenarios import scenario
from sim_bench.stream import ExposureStream


@pytest.mark.parametrize(
    ("altitude_m", "inside"),
    [
        (SODIUM_MIN_M - 1000.0, False),
        (SODIUM_MIN_M + 100.0, True),
        (90e3, True),
        (SODIUM_MAX_M - 100.0, True),
        (SODIUM_MAX_M + 1000.0, False),
        (100e3, False),
    ],
)
def test_in_sodium_range_is_bounded_on_both_sides(altitude_m: float, inside: bool) -> None:
    """Above 92 km (negative focus) is outside the training range too.

    The bench warns when the layer leaves the range the model was trained on;
    without the upper limit a high layer would pass as trained.
    """
    assert in_sodium_range(float(sodium_focus_nm(altitude_m))) is inside


def test_exposure_stream_refuses_both_rng_and_seed() -> None:
    """Exactly one source of randomness: given both, which one wins would be a guess.

    A bench started with ``seed=`` expects that seed's frames; silently using
    the ``rng`` instead would make the run irreproducible from its settings.
    """
    cfg = scenario("S4")
    with pytest.raises(ValueError, match="exactly one"):
        ExposureStream(config=cfg, rng=np.random.default_rng(0), seed=0)
    with pytest.raises(ValueError, match="exactly one"):
        ExposureStream(config=cfg)


class _FakeClock(Clock):
    """Time that moves only when the replay sleeps (no real waiting)."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def time(self) -> float:
        return self.now_s

    def monotonic(self) -> float:
        return self.now_s

    def sleep(self, seconds: float, stop: threading.Event) -> bool:
        self.now_s += max(seconds, 0.0)
        return stop.is_set()


def _frames(n: int) -> list[OutgoingFrame]:
    return [
        OutgoingFrame(
            pixels=np.full((4, 5), 1000 + i, dtype=np.uint16),
            kind=FrameKind.OBJECT,
            band="K",
            pixscale_arcsec=0.05,
            exptime_s=0.5,
            focus_nm=float(i),
            origin=f"f.fits[{i}]",
        )
        for i in range(n)
    ]


def test_replay_progress_counts_the_frames_sent() -> None:
    """``progress(n_sent)`` after each frame: 1..n, ending at the returned count.

    That is the documented contract; a caller that shows the count ("n of N
    frames sent") would be one frame short at the end of a directory.
    """
    sent: list[list[bytes]] = []
    counts: list[int] = []
    cfg = ReplayConfig(rate_hz=10.0, startup_delay_s=0.0)
    n = replay(
        _frames(4),
        config=cfg,
        send=sent.append,
        stop=threading.Event(),
        clock=_FakeClock(),
        progress=counts.append,
    )
    assert n == len(sent) == 4
    assert counts == [1, 2, 3, 4]


def test_replay_progress_keeps_counting_across_loops() -> None:
    """Looping, the count goes on past the directory's length up to the stop."""
    stop = threading.Event()
    counts: list[int] = []

    def progress(n_sent: int) -> None:
        counts.append(n_sent)
        if n_sent == 7:
            stop.set()

    cfg = ReplayConfig(rate_hz=10.0, startup_delay_s=0.0, loop=True)
    n = replay(
        _frames(3),
        config=cfg,
        send=lambda parts: None,
        stop=stop,
        clock=_FakeClock(),
        progress=progress,
    )
    assert counts == list(range(1, 8))
    assert n == 7


def test_a_difference_message_quotes_short_values_only() -> None:
    """A range is quoted as a number is; a long list (a plan's batches) is only named."""
    from sim_bench.outdir import MAX_VALUE_CHARS, difference_message

    old = {"scenario": {"diversity_range_nm": [150.0, 150.0], "batches": list(range(40))}}
    new = {"scenario": {"diversity_range_nm": [150.0, 250.0], "batches": list(range(40))}}
    assert difference_message(old, new, "dataset.json") == (
        "scenario.diversity_range_nm differs from dataset.json: [150.0, 150.0] there, "
        "[150.0, 250.0] now"
    )
    long_new = {"scenario": {**old["scenario"], "batches": list(range(41))}}
    assert len(str(list(range(40)))) > MAX_VALUE_CHARS
    assert difference_message(old, long_new, "dataset.json") == (
        "scenario.batches differs from dataset.json"
    )
    # a string is quoted whatever its length, as before lists were quoted at all
    name_old, name_new = {"scenario": {"name": "a" * 50}}, {"scenario": {"name": "b" * 50}}
    assert difference_message(name_old, name_new, "dataset.json").endswith(
        f'"{"a" * 50}" there, "{"b" * 50}" now'
    )
