"""One source for guard names and loop-parameter bounds; requests checked before sending.

Style audit findings 2, 3 and 17.
"""

from __future__ import annotations

import pytest
from pydantic import ValidationError
from test_ops_client import FakeRep, client_for, daemon_like

from service import control_protocol as CP
from service import protocol as P
from service.config import LoopConfig
from service.loop import FocusLoop, LoopParams


class _Clock:
    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s


def _loop(clock: _Clock) -> FocusLoop:
    params = LoopParams(
        gain=1.0, frames_per_update=2, step_limit_nm=100.0, offset_limit_nm=150.0,
        min_valid_fraction=0.5, stale_after_s=1.0, clip_sigma=3.0, clip_iters=0,
    )  # fmt: skip
    return FocusLoop(params, clock=clock, state=P.LoopState.CLOSED)


def test_every_guard_the_loop_emits_is_a_protocol_guard() -> None:
    """Drive FocusLoop through each of its guards: they are ``protocol.GUARDS``, all of them."""
    clock = _Clock()
    loop = _loop(clock)
    emitted: set[str] = set()
    seq = 0

    def add(estimate_nm: float | None, reason: str | None = None, clipped: bool = False) -> None:
        nonlocal seq
        upd = loop.add(seq, estimate_nm, reason=reason, clipped=clipped)
        seq += 1
        if upd is not None:
            emitted.update(upd.guards)

    for _ in range(2):
        add(500.0, clipped=True)  # range_clip, step_limit (500 > 100)
    for _ in range(2):
        add(500.0)  # offset 200 > 150: offset_limit
    for _ in range(4):
        add(None, reason="low_flux")  # an invalid window: low_flux
    for _ in range(4):
        add(None, reason="saturated")  # saturated
    clock.t_s += 2.0
    stale = loop.tick()
    assert stale is not None
    emitted.update(stale.guards)
    assert emitted == set(P.GUARDS)
    assert tuple(str(g) for g in P.Guard) == P.GUARDS


def test_loop_parameter_bounds_are_the_protocols() -> None:
    """The config's loop section, LoopParams and decode_request share GAIN_MAX and its kin."""
    good = dict(
        frames_per_update=1, step_limit_nm=1.0, offset_limit_nm=1.0,
        min_valid_fraction=0.5, stale_after_s=1.0, clip_sigma=3.0, clip_iters=0,
    )  # fmt: skip
    LoopParams.model_validate({**good, "gain": CP.GAIN_MAX})
    LoopConfig(gain=CP.GAIN_MAX, frames_per_update=CP.MIN_FRAMES_PER_UPDATE)
    for gain in (CP.GAIN_MIN, CP.GAIN_MAX * 1.01):
        with pytest.raises(ValidationError):
            LoopParams.model_validate({**good, "gain": gain})
        with pytest.raises(ValidationError):
            LoopConfig(gain=gain)
        with pytest.raises(P.ProtocolError, match="gain must satisfy 0 < gain <= 1"):
            CP.encode_request(CP.ControlRequest(cmd=CP.Command.SET, gain=gain))
    with pytest.raises(ValidationError):
        LoopConfig(frames_per_update=CP.MIN_FRAMES_PER_UPDATE - 1)


@pytest.mark.parametrize(
    "request_",
    [
        CP.ControlRequest(cmd=CP.Command.SET, gain=5.0),
        CP.ControlRequest(cmd=CP.Command.SET, frames_per_update=0),
        CP.ControlRequest(cmd=CP.Command.SET),
        CP.ControlRequest(cmd=CP.Command.BACKGROUND, frames=0),
        CP.ControlRequest(cmd=CP.Command.BACKGROUND),
        CP.ControlRequest(cmd=CP.Command.BACKGROUND, frames=10**23),  # beyond MessagePack
    ],
)
def test_encode_request_checks_as_decode_request_does(request_: CP.ControlRequest) -> None:
    with pytest.raises(P.ProtocolError) as info:
        CP.encode_request(request_)
    assert info.value.reason in ("value", "missing")


def test_client_set_out_of_range_raises_before_sending() -> None:
    """``ControlClient.set(gain=5.0)`` put an invalid request on the wire."""
    server = FakeRep(daemon_like)
    try:
        with client_for(server.endpoint) as c:
            with pytest.raises(P.ProtocolError, match="gain must satisfy"):
                c.set(gain=5.0)
            assert c.set(gain=0.5)["gain"] == 0.5  # the socket is still usable
        assert len(server.requests) == 1
    finally:
        server.stop()


def test_the_cli_refuses_an_unencodable_request_in_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The diff review: ``background --frames 10**23`` traced back (OverflowError)."""
    from service.clitools import run_cli

    argv = ["background", "--frames", str(10**23), "--endpoint", "tcp://127.0.0.1:1"]
    assert run_cli("focusloop", "", ["service.commands.control"], argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"focusloop: error: not sent: frames {10**23} is beyond 64-bit integers"
