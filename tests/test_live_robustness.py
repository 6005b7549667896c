"""The live bench and its commands survive bad input: offsets, profiles, flags, ramp sizes.

Most tests drive the real :meth:`LiveBench.run` loop with in-memory sockets
and a fake clock (no sleeping, no ports), so they are fast and exact: the
offset socket is fed from the frame socket's send hook, which places each
message between two known frames.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import zmq
from conftest import one_line_error
from pydantic import ValidationError
from test_e2e_support import OracleStream, loopback
from test_live_bench import _offset

import sim_bench.live as live
from service.control_protocol import Command, ControlRequest, decode_reply, encode_request
from service.protocol import TOPIC_FRAME, FrameHeader, FrameKind, OffsetMsg, decode_frame
from service.sodium import sodium_focus_nm
from sim_bench.cli import main as sim_bench_main
from sim_bench.drift import ConstantDrift, read_profile
from sim_bench.live import MAX_OFFSET_NM, LiveBench, LiveConfig
from sim_bench.live_sockets import BenchSockets, open_sockets
from sim_bench.planning import DatasetError
from sim_bench.ramp import MAX_RAMP_STEPS, RampConfig, ramp_preset
from sim_bench.truthlog import TruthLog, read_truth_log

REPO = Path(__file__).resolve().parents[1]
ALTITUDE_M = 89_500.0
SODIUM_NM = float(sodium_focus_nm(ALTITUDE_M))  # about 267 nm, constant
GOOD_NM = 250.0


# ------------------------------------------------------------------- in-memory fakes


class _Inbox:
    """The offsets SUB socket: messages queued by the test, read by the bench."""

    def __init__(self, messages: Sequence[list[bytes]] = ()) -> None:
        self.queue: deque[list[bytes]] = deque(messages)

    def poll(self, timeout: int = 0) -> int:
        return zmq.POLLIN if self.queue else 0

    def recv_multipart(self) -> list[bytes]:
        return self.queue.popleft()

    def close(self, linger: int | None = None) -> None:
        pass


class _Outbox:
    """The frames PUB socket: decodes what is sent, and after frame N queues ``script[N]``."""

    def __init__(self, inbox: _Inbox, script: Mapping[int, Sequence[list[bytes]]]) -> None:
        self.frames: list[FrameHeader] = []
        self._inbox = inbox
        self._script = script

    def send_multipart(self, parts: list[bytes]) -> None:
        header, _pixels = decode_frame(parts)
        self.frames.append(header)
        self._inbox.queue.extend(self._script.get(len(self.frames), ()))

    def close(self, linger: int | None = None) -> None:
        pass


class _Rep:
    """The control REP socket holding one request."""

    def __init__(self, request: ControlRequest) -> None:
        self._request: bytes | None = encode_request(request)
        self.replies: list[dict[str, Any]] = []

    def poll(self, timeout: int = 0) -> int:
        return zmq.POLLIN if self._request is not None else 0

    def recv(self) -> bytes:
        assert self._request is not None
        raw, self._request = self._request, None
        return raw

    def send(self, raw: bytes) -> None:
        self.replies.append(decode_reply(raw))

    def close(self, linger: int | None = None) -> None:
        pass


class _Clock:
    """Monotonic time that advances only by sleeping: the run loop never waits."""

    def __init__(self) -> None:
        self.now = 100.0

    def time(self) -> float:
        return 1.7e9 + self.now

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float, stop: threading.Event) -> bool:
        self.now += max(seconds, 0.0)
        return stop.is_set()


def _run_bench(
    tmp_path: Path,
    script: Mapping[int, Sequence[list[bytes]]],
    *,
    stream: Any = None,
    n_frames: int = 30,
) -> tuple[LiveBench, list[FrameHeader], Any]:
    """Run the bench for ``n_frames`` frames at 100 Hz; returns it, its frames and its truth log."""
    inbox = _Inbox()
    outbox = _Outbox(inbox, script)
    config = LiveConfig(
        rate_hz=100.0,
        duration_s=(n_frames - 0.5) / 100.0,
        startup_delay_s=0.0,
        control_endpoint=None,
    )
    sockets = BenchSockets(frames=cast(Any, outbox), offsets=cast(Any, inbox), control=None)
    truth_path = tmp_path / "truth.csv"
    with truth_path.open("w", newline="") as f:
        bench = LiveBench(
            config=config,
            stream=stream if stream is not None else OracleStream(np.random.default_rng(0)),
            drift=ConstantDrift(altitude_m=ALTITUDE_M),
            sockets=sockets,
            truth=TruthLog(f),
            clock=cast(Any, _Clock()),
        )
        published = bench.run(threading.Event())
    assert published == len(outbox.frames) == n_frames
    return bench, outbox.frames, read_truth_log(truth_path)


def _focus(frames: Sequence[FrameHeader]) -> np.ndarray:
    return np.array([h.focus_nm for h in frames], dtype=np.float64)


# ------------------------------------------------------------------- offsets


@pytest.mark.parametrize(
    ("bad_nm", "kind"),
    [
        (1e308, "out-of-range"),
        (-1e308, "out-of-range"),
        (1e6, "out-of-range"),
        (-1e6, "out-of-range"),
        (MAX_OFFSET_NM + 0.5, "out-of-range"),
        (math.nan, "non-finite"),
        (math.inf, "non-finite"),
        (-math.inf, "non-finite"),
    ],
)
def test_a_bad_offset_is_ignored_and_the_bench_keeps_publishing(
    tmp_path: Path, bad_nm: float, kind: str
) -> None:
    # the bad offset arrives after frame 5, a good one after frame 15
    bench, frames, truth = _run_bench(tmp_path, {5: [_offset(bad_nm)], 15: [_offset(GOOD_NM)]})
    focus = _focus(frames)
    np.testing.assert_allclose(focus[:15], SODIUM_NM)  # the bad one was not applied
    np.testing.assert_allclose(focus[15:], SODIUM_NM - GOOD_NM)  # the good one was
    np.testing.assert_array_equal(truth.offset_nm[:15], 0.0)
    np.testing.assert_array_equal(truth.offset_nm[15:], GOOD_NM)
    assert bench.offset_nm == GOOD_NM and bench.offsets_received == 1
    assert dict(bench.offsets_ignored) == {kind: 1}


def test_offsets_at_the_bound_are_applied(tmp_path: Path) -> None:
    script = {3: [_offset(MAX_OFFSET_NM)], 6: [_offset(-MAX_OFFSET_NM)]}
    bench, frames, _ = _run_bench(tmp_path, script, n_frames=9)
    focus = _focus(frames)
    np.testing.assert_allclose(focus[3:6], SODIUM_NM - MAX_OFFSET_NM)
    np.testing.assert_allclose(focus[6:], SODIUM_NM + MAX_OFFSET_NM)
    assert not bench.offsets_ignored


def test_the_real_simulator_survives_an_offset_of_1e308(tmp_path: Path) -> None:
    # the review's crash: ValueError("lam value too large") from the photon draw
    from sim_bench.scenarios import scenario
    from sim_bench.stream import ExposureStream

    stream = ExposureStream(config=scenario("S4"), seed=0)
    script = {2: [_offset(1e308)], 4: [_offset(100.0)]}
    bench, frames, _ = _run_bench(tmp_path, script, stream=stream, n_frames=6)
    np.testing.assert_allclose(_focus(frames), [SODIUM_NM] * 4 + [SODIUM_NM - 100.0] * 2)
    assert bench.offsets_ignored == {"out-of-range": 1}


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_one_warning_per_kind_and_every_bad_message_counted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    garbage = [b"focus.offset", b"\x81\xa1v\x01"]  # a map without the required keys
    bad = [_offset(1e6), _offset(-2e6), _offset(math.nan), _offset(math.inf), _offset(math.nan)]
    script = {2: [*bad, garbage, garbage], 5: [*bad, _offset(GOOD_NM)]}
    with caplog.at_level(logging.WARNING, logger="sim_bench.live"):
        bench, frames, _ = _run_bench(tmp_path, script, n_frames=8)
    assert dict(bench.offsets_ignored) == {"out-of-range": 4, "non-finite": 6, "invalid": 2}
    per_message = [m for m in _warnings(caplog) if "not applied" in m]
    assert len(per_message) == 3, per_message  # one per kind, not one per message
    assert sum("'out-of-range'" in m for m in per_message) == 1
    assert any("1e+06" in m and "10000" in m for m in per_message)
    summary = [m for m in _warnings(caplog) if "ignored focus.offset" in m]
    assert summary == ["ignored focus.offset messages: invalid 2, non-finite 6, out-of-range 4"]
    np.testing.assert_allclose(_focus(frames)[5:], SODIUM_NM - GOOD_NM)


def test_an_unexpected_error_in_one_message_does_not_stop_the_bench(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real: Callable[[Sequence[bytes]], OffsetMsg] = live.decode_offset
    calls = {"n": 0}

    def flaky(parts: Sequence[bytes]) -> OffsetMsg:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("boom")
        return real(parts)

    monkeypatch.setattr(live, "decode_offset", flaky)
    script = {2: [_offset(-80.0)], 4: [_offset(GOOD_NM)]}
    bench, frames, _ = _run_bench(tmp_path, script, n_frames=10)
    focus = _focus(frames)
    np.testing.assert_allclose(focus[:4], SODIUM_NM)  # the message that failed changed nothing
    np.testing.assert_allclose(focus[4:], SODIUM_NM - GOOD_NM)
    assert bench.offsets_ignored == {"RuntimeError": 1}


def test_status_reports_ignored_offsets() -> None:
    inbox = _Inbox()
    inbox.queue.extend([_offset(1e9), _offset(math.nan)])
    rep = _Rep(ControlRequest(cmd=Command.STATUS))
    sockets = BenchSockets(
        frames=cast(Any, _Outbox(inbox, {})), offsets=cast(Any, inbox), control=cast(Any, rep)
    )
    bench = LiveBench(
        config=LiveConfig(),
        stream=OracleStream(np.random.default_rng(0)),
        drift=ConstantDrift(altitude_m=ALTITUDE_M),
        sockets=sockets,
    )
    bench.poll_offsets()
    bench.poll_control()
    assert rep.replies == [
        {
            "ok": True,
            "seq": 0,
            "offset_nm": 0.0,
            "sodium_focus_nm": pytest.approx(SODIUM_NM),
            "rate_hz": 10.0,
            "pending_backgrounds": 0,
            "offsets_ignored": 2,
        }
    ]


def test_over_zeromq_a_bad_offset_leaves_the_stream_of_frames_running(tmp_path: Path) -> None:
    ctx = zmq.Context()
    config = LiveConfig(
        frames_endpoint=loopback(),
        offsets_endpoint=loopback(),
        control_endpoint=None,
        startup_delay_s=0.0,
        rate_hz=50.0,
    )
    daemon = ctx.socket(zmq.PUB)
    assert config.offsets_endpoint is not None
    daemon.bind(config.offsets_endpoint)
    sockets = open_sockets(ctx, config)
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, TOPIC_FRAME)
    sub.connect(config.frames_endpoint)
    bench = LiveBench(
        config=config,
        stream=OracleStream(np.random.default_rng(0)),
        drift=ConstantDrift(altitude_m=ALTITUDE_M),
        sockets=sockets,
    )
    stop = threading.Event()
    thread = threading.Thread(target=bench.run, args=(stop,), daemon=True)
    time.sleep(0.3)  # slow joiner
    thread.start()

    def frames(n: int) -> list[FrameHeader]:
        out: list[FrameHeader] = []
        t_end = time.monotonic() + 10.0
        while len(out) < n and time.monotonic() < t_end:
            if sub.poll(100):
                out.append(decode_frame(sub.recv_multipart())[0])
        return out

    try:
        assert len(frames(3)) == 3
        daemon.send_multipart(_offset(1e308))
        t_end = time.monotonic() + 5.0
        while not bench.offsets_ignored and time.monotonic() < t_end:
            time.sleep(0.02)
        assert bench.offsets_ignored == {"out-of-range": 1}
        after = frames(10)
        assert len(after) == 10 and thread.is_alive()
        np.testing.assert_allclose(_focus(after), SODIUM_NM)
    finally:
        stop.set()
        thread.join(5.0)
        daemon.close(0)
        sub.close(0)
        sockets.close()
        ctx.term()
    assert all(h.kind is FrameKind.OBJECT for h in after)


# ------------------------------------------------------------------- drift profiles


@pytest.mark.parametrize(
    ("text", "row", "what"),
    [
        ("time_s,altitude_km\n0,90\n10,nan\n", 2, "altitude_km is nan"),
        ("time_s,altitude_km\n0,90\n10,inf\n", 2, "altitude_km is inf"),
        ("time_s,altitude_km\n0,90\nnan,91\n", 2, "time_s is nan"),
        ("time_s,focus_nm\n0,1\n10,2\n20,-inf\n", 3, "focus_nm is -inf"),
        ("time_s,focus_nm\n0,1\n10,2\n5,3\n", 3, "strictly increasing"),
        ("time_s,focus_nm\n0,1\n0,2\n", 2, "strictly increasing"),
        ("time_s,altitude_km\n0,90\n10,\n", 2, "altitude_km is empty"),
        ("time_s,altitude_km\n0,90\n10,ninety\n", 2, "'ninety' is not a number"),
        ("time_s,altitude_km\n0,90000\n", 1, "outside 80..100 km"),
        ("time_s,altitude_km\n0,90\n5,0\n", 2, "outside 80..100 km"),
        ("time_s,focus_nm\n0,1e6\n", 1, "outside"),
    ],
)
def test_a_bad_profile_row_is_named_at_load(tmp_path: Path, text: str, row: int, what: str) -> None:
    path = tmp_path / "P.csv"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        read_profile(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message and f"row {row} (line {row + 1})" in message and what in message


def test_a_profile_with_only_a_header_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "empty.csv"
    path.write_text("time_s,focus_nm\n")
    with pytest.raises(ValueError, match="no rows"):
        read_profile(path)


# ------------------------------------------------------------------- sim-bench serve flags


def test_serve_refuses_a_profile_with_a_nan_altitude_before_starting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = tmp_path / "P.csv"
    profile.write_text("time_s,altitude_km\n0,90\n60,nan\n")
    argv = ["serve", "--drift", "profile", "--profile", str(profile)]
    assert sim_bench_main([*argv, "--frames-endpoint", loopback()]) == 2
    line = one_line_error(capsys)
    assert line.startswith("sim-bench: error: --profile")
    assert str(profile) in line and "row 2" in line and "nan" in line


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["--seed", "-1"], "--seed: must be >= 0, got -1"),
        (["--truth-log", "/proc/focusloop-x"], "--truth-log /proc/focusloop-x: cannot create"),
        (["--truth-log", "{tmp}"], "--truth-log {tmp}: {tmp} is a directory"),
        (["--truth-log", "{tmp}/no/such/t.csv"], "--truth-log {tmp}/no/such/t.csv: directory"),
    ],
)
def test_serve_refuses_a_bad_seed_or_truth_log_at_once(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    args: list[str],
    flag: str,
) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    # refused before the simulator is built: building it fails the test
    monkeypatch.setattr("sim_bench.stream.ExposureStream", _long_work)
    assert sim_bench_main(["serve", "--frames-endpoint", loopback(), *argv]) == 2
    assert flag.replace("{tmp}", str(tmp_path)) in one_line_error(capsys)
    assert list(tmp_path.iterdir()) == []


def _long_work(*_args: Any, **_kwargs: Any) -> None:
    raise AssertionError("long work started before the bad input was refused")


def test_serve_refuses_a_truth_log_it_cannot_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old = tmp_path / "OLD.csv"
    old.write_text("old,content\n")
    old.chmod(0o444)
    try:
        with old.open("a"):
            pytest.skip("running as a user who can write read-only files (root)")
    except PermissionError:
        pass
    assert sim_bench_main(["serve", "--truth-log", str(old)]) == 2
    assert f"--truth-log {old}: cannot write" in one_line_error(capsys)
    assert old.read_text() == "old,content\n"


@pytest.mark.parametrize(
    ("flag", "action"),
    [
        ("--frames-endpoint", "bind"),
        ("--offsets-endpoint", "connect"),
        ("--control-endpoint", "bind"),
        ("--frames-endpoint", "in use"),
    ],
)
def test_a_failed_start_names_the_endpoint_flag_and_keeps_the_old_truth_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, action: str
) -> None:
    old = tmp_path / "OLD.csv"
    old.write_text("t,sodium_focus_nm,offset_nm,residual_focus_nm,seq\n1.0,2.0,3.0,-1.0,0\n")
    before = old.read_bytes()
    endpoints = {
        "--frames-endpoint": loopback(),
        "--offsets-endpoint": loopback(),
        "--control-endpoint": loopback(),
    }
    ctx = zmq.Context()
    squatter = ctx.socket(zmq.PUB)
    try:
        if action == "in use":
            squatter.bind(endpoints[flag])
            bad = endpoints[flag]
        else:
            bad = endpoints[flag] = "garbage"
        argv = ["serve", "--truth-log", str(old), "--seed", "1"]
        for name, endpoint in endpoints.items():
            argv += [name, endpoint]
        assert sim_bench_main(argv) == 2
    finally:
        squatter.close(0)
        ctx.term()
    line = one_line_error(capsys)
    assert line.startswith(f"sim-bench: error: {flag} {bad}: cannot "), line
    assert old.read_bytes() == before


def test_serve_replaces_the_truth_log_once_it_runs(tmp_path: Path) -> None:
    old = tmp_path / "OLD.csv"
    old.write_text("old,content\n")
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bench.cli", "serve", "--frames-endpoint", loopback(),
         "--offsets-endpoint", "none", "--control-endpoint", "none", "--rate", "50",
         "--duration-s", "0.3", "--startup-delay-s", "0", "--seed", "2",
         "--truth-log", str(old)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = read_truth_log(old)
    # how many frames 0.3 s gives depends on the machine's load: two show a contiguous log
    assert "old,content" not in old.read_text()
    assert rows.seq.size >= 2 and rows.seq[0] == 0 and np.all(np.diff(rows.seq) == 1)


def test_focusloop_bench_refuses_a_negative_seed(capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main as focusloop_main

    assert focusloop_main(["bench", "--seed", "-1"]) == 2
    assert "focusloop: error: --seed: must be >= 0, got -1" in one_line_error(capsys)


# ------------------------------------------------------------------- ramp size


def test_a_tiny_ramp_step_is_refused_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "ra"
    # refused from the step count alone: planning or writing the ramp fails the test
    monkeypatch.setattr("sim_bench.ramp_writer.ramp_plan", _long_work)
    monkeypatch.setattr("sim_bench.ramp_writer.generate_ramp", _long_work)
    monkeypatch.setattr("sim_bench.ramp.ramp_focus_values_nm", _long_work)
    assert sim_bench_main(["ramp", "--preset", "T1", "--step-nm", "1e-9", "--out", str(out)]) == 2
    line = one_line_error(capsys)
    assert "--step-nm 1e-09" in line and f"at most {MAX_RAMP_STEPS}" in line
    assert "600000000001 steps" in line
    assert not out.exists()


def test_the_step_cap_is_in_the_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        sim_bench_main(["ramp", "--help"])
    assert f"at most {MAX_RAMP_STEPS} steps" in " ".join(capsys.readouterr().out.split())


def test_ramp_config_refuses_too_many_steps_and_non_finite_values() -> None:
    base = ramp_preset("T1").model_dump()
    last_allowed = 600.0 / (MAX_RAMP_STEPS - 1)  # -300..300 nm in exactly MAX_RAMP_STEPS steps
    assert RampConfig.model_validate({**base, "step_nm": last_allowed}).n_steps == MAX_RAMP_STEPS
    for update in (
        {"step_nm": 1e-9},
        {"step_nm": 0.9 * last_allowed},
        {"start_nm": math.nan},
        {"stop_nm": math.inf},
        {"step_nm": math.inf},
        {"focus_offset_nm": math.nan},
    ):
        with pytest.raises(ValidationError):
            RampConfig.model_validate({**base, **update})


def test_resolve_ramp_names_the_flag_for_non_finite_steps() -> None:
    from sim_bench.arguments import resolve_ramp

    for step in (math.nan, math.inf, -math.inf):
        with pytest.raises(DatasetError, match="--step-nm must be a finite number > 0"):
            resolve_ramp("T1", step_nm=step)
