"""The real daemon process driven over real ZeroMQ sockets: faults, loop, control, restart.

One daemon serves the whole module (fixture ``live``); tests that stop or
restart the daemon start their own.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from conftest import TinyModel
from test_daemon_support import (
    Bench,
    DaemonProcess,
    Endpoints,
    star_frame,
    window_sum,
    write_config,
)

from service import control_protocol as CP
from service import protocol as P
from service.sodium import sodium_change_km

GAIN = 0.5
FPU = 4
STEP_LIMIT = 100.0
OFFSET_LIMIT = 300.0
W = 16


def _endpoints() -> Endpoints:
    return Endpoints.free()


def _config(tmp: Path, model: TinyModel, ep: Endpoints, **loop: Any) -> Path:
    sections = ep.sections()
    sections["model"] = {"path": str(model.path), "warmup_runs": 2}
    sections["checks"] = {"saturation_adu": 60000.0, "min_flux_adu": 100.0}
    sections["loop"] = {
        "gain": GAIN,
        "frames_per_update": FPU,
        "step_limit_nm": STEP_LIMIT,
        "offset_limit_nm": OFFSET_LIMIT,
        "min_valid_fraction": 0.5,
        "stale_after_s": 60.0,
        "initial_state": "closed",
        **loop,
    }
    sections["state"] = {"path": str(tmp / "state.json")}
    sections["logging"] = {"rejection_summary_s": 0.2}
    return write_config(tmp / "focusloop.toml", sections)


@pytest.fixture(scope="module")
def live(
    tiny_model: TinyModel, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[Bench, DaemonProcess]]:
    tmp = tmp_path_factory.mktemp("live")
    ep = _endpoints()
    proc = DaemonProcess(_config(tmp, tiny_model, ep), tmp / "daemon.log").start()
    bench = Bench(ep)
    try:
        bench.wait_ready(proc)
        yield bench, proc
    finally:
        bench.close()
        proc.kill()


def _alive(bench: Bench, proc: DaemonProcess) -> None:
    assert proc.proc is not None and proc.proc.poll() is None, proc.log_text()[-2000:]
    assert bench.cmd("status")["ok"] is True


GOOD = star_frame(5000.0)


# ----------------------------------------------------------------------- estimates


def test_accepted_estimate_fields(live: tuple[Bench, DaemonProcess], tiny_model: TinyModel) -> None:
    bench, _ = live
    frame = star_frame(8000.0)
    t0 = time.time()
    seq = bench.send(frame)
    msg = bench.estimate_for(seq)
    want = tiny_model.predict_nm(window_sum(frame, W))
    assert msg.v == 1
    assert msg.accepted is True and msg.reason is None
    assert msg.estimate_nm == pytest.approx(want, rel=1e-4)
    assert msg.raw_estimate_nm == pytest.approx(want, rel=1e-4)
    assert 0.0 <= msg.latency_s < 1.0
    assert t0 <= msg.t <= time.time()


@pytest.mark.parametrize("dtype", ["<u2", "<i2", "<u4", "<i4", "<f8"])
def test_every_wire_dtype_is_estimated(
    live: tuple[Bench, DaemonProcess], tiny_model: TinyModel, dtype: str
) -> None:
    bench, _ = live
    frame = np.round(star_frame(7000.0))
    msg = bench.estimate_for(bench.send(frame, dtype=dtype))
    assert msg.accepted is True
    assert msg.estimate_nm == pytest.approx(tiny_model.predict_nm(window_sum(frame, W)), rel=1e-4)


def test_range_guard_clips(live: tuple[Bench, DaemonProcess], tiny_model: TinyModel) -> None:
    bench, _ = live
    frame = star_frame(80_000.0, sigma_px=3.0)  # 0.01 nm/ADU: ~800 nm > 600 nm
    seq = bench.send(frame)
    msg = bench.estimate_for(seq)
    raw = tiny_model.predict_nm(window_sum(frame, W))
    assert raw > 600.0
    assert msg.accepted is True
    assert msg.raw_estimate_nm == pytest.approx(raw, rel=1e-4)
    assert msg.estimate_nm == pytest.approx(600.0)


@pytest.mark.parametrize(
    ("pixels", "over", "reason"),
    [
        (np.where(GOOD > 300, 65000.0, GOOD), {}, "saturated"),
        (np.full((32, 32), 200.0), {}, "zero_flux"),
        (star_frame(50.0), {}, "low_flux"),
        (star_frame(5000.0, shape=(12, 40)), {}, "shape"),
        (GOOD, {"pixscale": 0.1}, "pixscale"),
        (GOOD, {"band": "H"}, "band"),
        (np.where(GOOD > 300, np.nan, GOOD), {}, "nonfinite"),
        (np.where(GOOD > 300, np.inf, GOOD), {}, "nonfinite"),
    ],
    ids=["saturated", "zero", "low", "shape", "pixscale", "band", "nan", "inf"],
)
def test_rejected_object_frames_get_an_estimate(
    live: tuple[Bench, DaemonProcess], pixels: Any, over: dict[str, Any], reason: str
) -> None:
    bench, proc = live
    before = bench.metric("focusloop_frames_rejected_total", reason=reason)
    seq = bench.send(pixels, **over)
    msg = bench.estimate_for(seq)
    assert msg.accepted is False
    assert msg.reason == reason
    assert msg.estimate_nm is None and msg.raw_estimate_nm is None
    assert bench.metric("focusloop_frames_rejected_total", reason=reason) == before + 1
    _alive(bench, proc)


def _wire(**over: Any) -> bytes:
    h = {
        "v": 1,
        "seq": 0,
        "t": time.time(),
        "exptime": 0.01,
        "shape": [32, 32],
        "dtype": "<f4",
        "kind": "object",
        "band": "K",
        "pixscale": 0.05,
    }
    h.update(over)
    return msgpack.packb(h)


PIX = GOOD.astype("<f4").tobytes()


@pytest.mark.parametrize(
    ("parts", "reason"),
    [
        ([P.TOPIC_FRAME, _wire()], "parts"),
        ([P.TOPIC_FRAME, _wire(), PIX, b"extra"], "parts"),
        ([P.TOPIC_FRAME, b"\xc1not msgpack", PIX], "header"),
        ([P.TOPIC_FRAME, msgpack.packb([1, 2]), PIX], "header"),
        ([P.TOPIC_FRAME, _wire(seq="seven"), PIX], "type"),
        ([P.TOPIC_FRAME, _wire(dtype="<f2"), PIX], "dtype"),
        ([P.TOPIC_FRAME, _wire(), PIX[:-4]], "size"),
        ([P.TOPIC_FRAME, _wire(shape=[32, 31]), PIX], "size"),
    ],
    ids=["truncated", "extra", "notmsgpack", "notmap", "type", "dtype", "short", "shape"],
)
def test_malformed_messages_are_counted(
    live: tuple[Bench, DaemonProcess], parts: list[bytes], reason: str
) -> None:
    bench, proc = live
    before_r = bench.metric("focusloop_frames_rejected_total", reason=reason)
    before_n = bench.cmd("status")["frames_rejected"]
    bench.send_parts(parts)
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        if bench.metric("focusloop_frames_rejected_total", reason=reason) > before_r:
            break
        time.sleep(0.02)
    assert bench.metric("focusloop_frames_rejected_total", reason=reason) == before_r + 1
    assert bench.cmd("status")["frames_rejected"] == before_n + 1
    _alive(bench, proc)
    # the daemon still estimates the next good frame
    assert bench.estimate_for(bench.send(GOOD)).accepted is True


def test_sequence_gaps_and_resets(live: tuple[Bench, DaemonProcess]) -> None:
    bench, _ = live
    lost0 = bench.metric("focusloop_frames_lost_total")
    resets0 = bench.metric("focusloop_source_resets_total")
    base = bench.seq + 10
    bench.estimate_for(bench.send(GOOD, seq=base))  # a gap of 10 after the last frame
    bench.estimate_for(bench.send(GOOD, seq=base + 1))
    bench.estimate_for(bench.send(GOOD, seq=base + 5))  # 3 lost
    assert bench.metric("focusloop_frames_lost_total") == lost0 + 10 + 3
    bench.estimate_for(bench.send(GOOD, seq=0))  # the source restarted
    assert bench.metric("focusloop_source_resets_total") == resets0 + 1
    assert bench.metric("focusloop_frames_lost_total") == lost0 + 13
    bench.seq = base + 6  # go on from where we were: a small reset-free continuation
    bench.estimate_for(bench.send(GOOD))
    assert bench.metric("focusloop_frames_lost_total") == lost0 + 13 + base + 5


def test_publisher_restart_reconnects(live: tuple[Bench, DaemonProcess]) -> None:
    bench, proc = live
    bench.restart_publisher()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        seq = bench.send(GOOD)
        try:
            assert bench.estimate_for(seq, timeout_s=0.2).accepted
            break
        except TimeoutError:
            continue
    else:
        pytest.fail("daemon did not reconnect to the restarted publisher")
    _alive(bench, proc)


# ----------------------------------------------------------------------- loop


def test_closed_loop_update_fields(
    live: tuple[Bench, DaemonProcess], tiny_model: TinyModel
) -> None:
    bench, _ = live
    bench.flush_window(GOOD)
    assert bench.cmd("reset")["offset_nm"] == 0.0
    assert bench.cmd("close")["state"] == "closed"
    frame = star_frame(6000.0)
    e = tiny_model.predict_nm(window_sum(frame, W))
    seqs = [bench.send(frame) for _ in range(FPU)]
    msg = bench.next_offset()
    assert msg.v == 1
    assert msg.state is P.LoopState.CLOSED
    assert msg.frames_used == FPU and msg.frames_rejected == 0
    assert (msg.first_frame_seq, msg.last_frame_seq) == (seqs[0], seqs[-1])
    assert msg.estimate_nm == pytest.approx(e, rel=1e-4)
    assert msg.estimate_err_nm == pytest.approx(0.0, abs=1e-3)
    assert msg.delta_nm == pytest.approx(GAIN * e, rel=1e-4)
    assert msg.offset_nm == pytest.approx(GAIN * e, rel=1e-4)
    assert msg.sodium_km == pytest.approx(sodium_change_km(msg.offset_nm))
    assert msg.guards == ()
    assert msg.model == tiny_model_id(tiny_model)
    st = bench.cmd("status")
    assert st["offset_nm"] == pytest.approx(msg.offset_nm)


def tiny_model_id(model: TinyModel) -> str:
    from service.model_meta import model_id, sha256_file

    return model_id(sha256_file(model.path))


def test_step_and_offset_limits(live: tuple[Bench, DaemonProcess]) -> None:
    bench, _ = live
    bench.flush_window(GOOD)
    bench.cmd("reset")
    bench.cmd("close")
    big = star_frame(50_000.0, sigma_px=2.5)  # ~500 nm: gain * e = 250 > step limit
    offsets = []
    for _ in range(4):
        for _ in range(FPU):
            bench.send(big)
        msg = bench.next_offset()
        offsets.append(msg)
    assert "step_limit" in offsets[0].guards
    assert offsets[0].delta_nm == pytest.approx(STEP_LIMIT)
    assert [o.offset_nm for o in offsets[:3]] == pytest.approx([100.0, 200.0, 300.0])
    assert "offset_limit" not in offsets[2].guards  # reaching the limit is not exceeding it
    assert "offset_limit" in offsets[3].guards
    assert offsets[3].delta_nm == pytest.approx(0.0) and offsets[3].offset_nm == OFFSET_LIMIT


def test_low_flux_window_holds_and_clears(live: tuple[Bench, DaemonProcess]) -> None:
    bench, _ = live
    bench.flush_window(GOOD)
    bench.cmd("reset")
    bench.cmd("close")
    for _ in range(2 * FPU):  # min_valid_fraction 0.5: 2N frames with none valid
        bench.send(star_frame(20.0))
    held = bench.next_offset()
    assert held.state is P.LoopState.HOLD
    assert held.guards == ("low_flux",)
    assert held.frames_used == 0 and held.frames_rejected == 2 * FPU
    assert held.delta_nm == 0.0
    assert bench.cmd("status")["state"] == "hold"
    for _ in range(FPU):
        bench.send(GOOD)
    back = bench.next_offset()
    assert back.state is P.LoopState.CLOSED  # an automatic hold clears by itself
    assert back.delta_nm != 0.0


def test_operator_hold_stays(live: tuple[Bench, DaemonProcess]) -> None:
    bench, _ = live
    bench.flush_window(GOOD)
    assert bench.cmd("hold")["state"] == "hold"
    for _ in range(FPU):
        bench.send(GOOD)
    msg = bench.next_offset()
    assert msg.state is P.LoopState.HOLD and msg.delta_nm == 0.0
    assert bench.cmd("open")["state"] == "open"
    for _ in range(FPU):
        bench.send(GOOD)
    msg = bench.next_offset()
    assert msg.state is P.LoopState.OPEN and msg.delta_nm == 0.0


# ----------------------------------------------------------------------- control


def test_status_reply_keys(live: tuple[Bench, DaemonProcess], tiny_model: TinyModel) -> None:
    bench, _ = live
    st = bench.cmd("status")
    spec = {
        "ok",
        "state",
        "offset_nm",
        "gain",
        "frames_per_update",
        "frames_received",
        "frames_rejected",
        "uptime_s",
        "model",
    }
    # every key protocol.md names, plus four that say why and what the master
    # background is (receivers ignore unknown keys)
    beyond = {"rejected_by_reason", "hold_cause", "background_shape", "background_pending"}
    assert set(st) == spec | beyond
    # the schema control_protocol.py declares for it, its spec part included
    assert set(st) - {"ok"} == set(CP.StatusReply.__annotations__)
    assert set(CP.STATUS_SPEC_KEYS) == spec - {"ok"}
    assert set(st["model"]) == set(CP.ModelInfo.__annotations__)
    assert sum(st["rejected_by_reason"].values()) == st["frames_rejected"]
    assert st["hold_cause"] in (None, "low_flux", "saturated", "stale")
    assert set(st["model"]) == {"id", "band", "pixscale", "input_shape", "valid_range_nm"}
    assert st["model"]["id"] == tiny_model_id(tiny_model)
    assert st["model"]["band"] == "K" and st["model"]["input_shape"] == [W, W]
    assert st["model"]["valid_range_nm"] == [-600.0, 600.0]
    assert st["frames_received"] >= st["frames_rejected"] >= 0
    assert st["uptime_s"] > 0


@pytest.mark.parametrize(
    "body",
    [
        b"\xc1garbage",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"nocmd": 1}),
        msgpack.packb({"cmd": "explode"}),
        msgpack.packb({"cmd": 7}),
        msgpack.packb({"cmd": "set"}),
        msgpack.packb({"cmd": "background"}),
        [b"two", b"parts"],
    ],
)
def test_malformed_control_requests(live: tuple[Bench, DaemonProcess], body: Any) -> None:
    bench, proc = live
    reply = bench.request_raw(body)
    assert reply["ok"] is False and reply["error"]
    _alive(bench, proc)


@pytest.mark.parametrize(
    "keys",
    [
        {"gain": 0.0},
        {"gain": 1.5},
        {"gain": -0.1},
        {"frames_per_update": 0},
        {"gain": 0.2, "frames_per_update": 0},
        {"gain": "high"},
        {"frames_per_update": 2.5},
    ],
)
def test_out_of_range_set_changes_nothing(
    live: tuple[Bench, DaemonProcess], keys: dict[str, Any]
) -> None:
    bench, _ = live
    before = bench.cmd("status")
    reply = bench.cmd("set", **keys)
    assert reply["ok"] is False and reply["error"]
    after = bench.cmd("status")
    assert (after["gain"], after["frames_per_update"]) == (
        before["gain"],
        before["frames_per_update"],
    )


def test_set_then_restore(live: tuple[Bench, DaemonProcess]) -> None:
    bench, _ = live
    reply = bench.cmd("set", gain=0.2, frames_per_update=7)
    assert reply == {"ok": True, "gain": 0.2, "frames_per_update": 7}
    assert bench.cmd("status")["gain"] == 0.2
    assert bench.cmd("set", gain=GAIN, frames_per_update=FPU)["ok"] is True


def test_background_command_builds_master(live: tuple[Bench, DaemonProcess]) -> None:
    bench, proc = live
    assert bench.cmd("background", frames=3) == {"ok": True, "frames": 3}
    dark = np.full((32, 32), 500.0, dtype=np.float32)
    for _ in range(3):
        bench.send(dark, kind="background")
    deadline = time.monotonic() + 3
    while "background_built" not in proc.log_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "background_built" in proc.log_text()
    # now a frame of the star on the same 500 ADU level sums to its flux
    frame = star_frame(5000.0, bias_adu=500.0)
    msg = bench.estimate_for(bench.send(frame))
    assert msg.accepted and msg.estimate_nm == pytest.approx(
        0.01 * float((frame[8:24, 8:24] - 500.0).sum()), rel=1e-3
    )
    assert bench.cmd("background", frames=0)["ok"] is False
    # a frame the master background does not fit is rejected, not mis-subtracted
    msg = bench.estimate_for(bench.send(star_frame(5000.0, shape=(40, 40))))
    assert (msg.accepted, msg.reason) == (False, "background_shape")
    # back to the 200 ADU bias of the other tests' frames
    bench.cmd("background", frames=1)
    bench.send(np.full((32, 32), 200.0), kind="background")
    assert bench.estimate_for(bench.send(GOOD)).accepted


def test_logs_are_json_without_per_frame_lines(live: tuple[Bench, DaemonProcess]) -> None:
    bench, proc = live
    bench.cmd("hold")
    bench.cmd("close")
    bench.estimate_for(bench.send(GOOD, band="Ks"))
    time.sleep(0.3)  # one rejection-summary interval
    events = [json.loads(line) for line in proc.log_text().splitlines() if line.strip()]
    names = [e["event"] for e in events]
    assert "ready" in names and "state_changed" in names
    assert "frames_rejected" in names  # summaries with counts by reason
    summary = next(e for e in events if e["event"] == "frames_rejected")
    assert summary["total"] == sum(summary["counts"].values())
    received = bench.cmd("status")["frames_received"]
    assert len(events) < received / 2


# ----------------------------------------------------------------------- lifecycle


def _notify_socket(tmp: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(tmp / "notify.sock"))
    s.settimeout(0.0)
    return s


def _notifications(s: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(s.recv(4096))
        except BlockingIOError:
            return out


def test_sigterm_final_status_state_restart(tiny_model: TinyModel, tmp_path: Path) -> None:
    ep = _endpoints()
    cfg = _config(tmp_path, tiny_model, ep)
    notify = _notify_socket(tmp_path)
    env = {"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "200000"}
    proc = DaemonProcess(cfg, tmp_path / "d.log", env=env).start()
    bench = Bench(ep)
    try:
        bench.wait_ready(proc)
        time.sleep(0.3)  # a few watchdog intervals (0.1 s)
        got = _notifications(notify)
        assert got[0] == b"READY=1"
        assert got.count(b"WATCHDOG=1") >= 2
        bench.flush_window(GOOD)
        bench.cmd("reset")
        for _ in range(FPU):
            bench.send(star_frame(9000.0))
        upd = bench.next_offset()
        assert upd.offset_nm != 0.0
        rc, took_s = proc.terminate()
        assert rc == 0
        assert took_s < 2.0
        assert _notifications(notify)[-1] == b"STOPPING=1"
        final = bench.next_offset(timeout_s=1.0)
        assert final.offset_nm == pytest.approx(upd.offset_nm)
        assert final.seq == upd.seq + 1 and final.delta_nm == 0.0
        saved = json.loads((tmp_path / "state.json").read_text())
        assert saved["offset_nm"] == pytest.approx(upd.offset_nm)
        assert saved["state"] == "closed"
        # a restart restores the offset
        proc2 = DaemonProcess(cfg, tmp_path / "d2.log").start()
        try:
            st = bench.wait_ready(proc2)
            assert st["offset_nm"] == pytest.approx(upd.offset_nm)
            assert st["state"] == "closed"
        finally:
            proc2.terminate()
        # a corrupt state file is reported and ignored
        (tmp_path / "state.json").write_text("{not json")
        proc3 = DaemonProcess(cfg, tmp_path / "d3.log").start()
        try:
            st = bench.wait_ready(proc3)
            assert st["offset_nm"] == 0.0
            assert "state_file_ignored" in proc3.log_text()
        finally:
            assert proc3.terminate()[0] == 0
    finally:
        notify.close()
        bench.close()
        proc.kill()


def test_stale_frames_hold(tiny_model: TinyModel, tmp_path: Path) -> None:
    ep = _endpoints()
    cfg = _config(tmp_path, tiny_model, ep, stale_after_s=0.6)
    proc = DaemonProcess(cfg, tmp_path / "d.log").start()
    bench = Bench(ep)
    try:
        bench.wait_ready(proc)
        bench.drain()
        msg = bench.next_offset(timeout_s=3.0)
        assert msg.guards == ("stale",) and msg.state is P.LoopState.HOLD
        assert bench.cmd("status")["state"] == "hold"
        for _ in range(FPU):
            bench.send(GOOD)
        assert bench.next_offset().state is P.LoopState.CLOSED
    finally:
        bench.close()
        proc.kill()
