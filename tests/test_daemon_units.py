"""Unit tests of the daemon's stages with in-memory fakes (clock, session, registry)."""

from __future__ import annotations

import io
import json
import os
import socket
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from conftest import TinyModel, write_tiny_model
from prometheus_client import CollectorRegistry, generate_latest

from service import frames as F
from service.background import BackgroundError, BackgroundStore, load_background_file, load_mask
from service.config import ConfigError, LogLevel, load_config
from service.control import CommandRefusedError, handle_request
from service.control_protocol import (
    BackgroundReply,
    ParamsReply,
    StateReply,
    StatusReply,
    decode_reply,
)
from service.estimator import Estimator, ModelLoadError, load_model
from service.guard import narrow_range_warning, range_guard
from service.logs import RejectionSummary, make_logger
from service.metrics import Metrics
from service.model_meta import ModelMetadata, sha256_file
from service.notify import SystemdNotifier
from service.protocol import FrameHeader, FrameKind, LoopState
from service.sodium import focus_range_nm
from service.source import SequenceTracker
from service.state import PersistedState, StateFileError, load_state, save_state


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


# ------------------------------------------------------------------ guard, checks, seq


def test_range_guard() -> None:
    est, clipped = range_guard(
        np.array([-900.0, -600.0, -10.0, 0.0, 599.0, 600.0, 700.0]), (-600.0, 600.0)
    )
    assert list(est) == [-600.0, -600.0, -10.0, 0.0, 599.0, 600.0, 600.0]
    # an estimate exactly at a limit is inside the range, not clipped
    assert list(clipped) == [True, False, False, False, False, False, True]


def test_a_valid_range_short_of_the_sodium_range_is_warned_of() -> None:
    """Retraining audit 2026-12-25: a 0..100 nm range exported and loaded without a word.

    The guard would clip every estimate to it, far inside the 88-92 km
    layer's -1045..+1092 nm.
    """
    lo, hi = focus_range_nm((88e3, 92e3))
    assert narrow_range_warning((lo, hi)) is None  # exactly the sodium range: covered
    assert narrow_range_warning((-1250.0, 1500.0)) is None  # the shipped default's
    for short in ((lo + 1.0, hi), (lo, hi - 1.0), (0.0, 100.0)):
        said = narrow_range_warning(short)
        assert said is not None and "does not cover the sodium range's focus" in said
    assert narrow_range_warning((0.0, 100.0)) == (
        "the model's valid range 0..100 nm does not cover the sodium range's focus "
        "(-1045..+1092 nm, 92..88 km): the range guard clips every estimate to it"
    )


CRIT = F.FrameCriteria(
    window_px=16,
    accept_bands=frozenset({"K", "Ks"}),
    pixscale_arcsec=0.05,
    pixscale_rtol=0.1,
    saturation_adu=60000.0,
    min_flux_adu=100.0,
)


def _hdr(**over: Any) -> FrameHeader:
    base: dict[str, Any] = {
        "seq": 0,
        "t": 0.0,
        "exptime_s": 0.01,
        "shape": (32, 32),
        "dtype": "<u2",
        "kind": FrameKind.OBJECT,
        "band": "K",
        "pixscale_arcsec": 0.05,
    }
    base.update(over)
    return FrameHeader(**base)


def test_header_checks() -> None:
    assert F.check_header(_hdr(), CRIT) is None
    assert F.check_header(_hdr(band="Ks", pixscale_arcsec=0.054), CRIT) is None
    assert F.check_header(_hdr(shape=(15, 64)), CRIT) == "shape"
    assert F.check_header(_hdr(band="H"), CRIT) == "band"
    assert F.check_header(_hdr(pixscale_arcsec=0.0444), CRIT) == "pixscale"
    # checks.max_frame_px: the longer side counts, before any other check
    capped = CRIT.model_copy(update={"max_frame_px": 64})
    assert F.check_header(_hdr(shape=(64, 64)), capped) is None
    assert F.check_header(_hdr(shape=(32, 65)), capped) == "shape"
    assert F.check_header(_hdr(shape=(65, 32), band="H"), capped) == "shape"
    assert F.check_header(_hdr(shape=(4096, 4096)), CRIT) is None  # None: no limit


def test_pixel_and_flux_checks() -> None:
    px = np.full((1, 32, 32), 1000, dtype="<u2")
    assert not F.saturated_rows(px, CRIT)[0]
    px[0, 3, 3] = 60000
    assert F.saturated_rows(px, CRIT)[0]
    w = np.zeros((1, 16, 16), np.float32)

    def flux(windows: np.ndarray) -> str | None:
        return F.flux_reason(float(F.window_totals_adu(windows)[0]), CRIT)

    assert flux(w) == "zero_flux"
    w[0, 8, 8] = 99.0
    assert flux(w) == "low_flux"
    w[0, 8, 9] = 2.0
    assert flux(w) is None


def test_sequence_tracker() -> None:
    t = SequenceTracker()
    assert t.observe(5).lost == 0
    assert t.observe(6).lost == 0
    assert t.observe(10).lost == 3
    ev = t.observe(0)
    assert ev.reset and ev.lost == 0
    assert t.observe(1).lost == 0
    # the same seq again is a reset too, never a negative loss
    ev = t.observe(1)
    assert ev.reset and ev.lost == 0
    assert t.observe(2).lost == 0


# ------------------------------------------------------------------ state


def test_state_roundtrip_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "sub" / "state.json"
    assert load_state(p) is None
    save_state(p, PersistedState(offset_nm=-12.5, state=LoopState.CLOSED, update_seq=7))
    save_state(p, PersistedState(offset_nm=33.0, state=LoopState.HOLD, update_seq=8))
    st = load_state(p)
    assert st is not None and (st.offset_nm, st.state, st.update_seq) == (33.0, "hold", 8)
    assert sorted(x.name for x in p.parent.iterdir()) == ["state.json"]  # no temporaries
    # a save interrupted after its content is written (at the fsync before the rename)
    # leaves the previous state whole, and no temporary
    before = p.read_bytes()

    def interrupted(fd: int) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_state(p, PersistedState(offset_nm=99.0, state=LoopState.OPEN, update_seq=9))
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert sorted(x.name for x in p.parent.iterdir()) == ["state.json"]


@pytest.mark.parametrize(
    "content",
    [b"{broken", b"[]", b'{"offset_nm": "x", "state": "open"}', b'{"offset_nm": 1}', b"\xff"],
)
def test_corrupt_state_is_an_error(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "state.json"
    p.write_bytes(content)
    with pytest.raises(StateFileError, match=r"state\.json"):
        load_state(p)


# ------------------------------------------------------------------ notify


def test_sd_notify_messages_and_watchdog(tmp_path: Path) -> None:
    addr = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(addr)
    srv.settimeout(1.0)
    clock = FakeClock()
    n = SystemdNotifier({"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "2000000"}, clock)
    try:
        assert n.watchdog_interval_s == 1.0
        assert n.ready()
        assert srv.recv(100) == b"READY=1"
        assert n.watchdog()
        assert srv.recv(100) == b"WATCHDOG=1"
        clock.t += 0.5
        assert not n.watchdog()  # not yet half the interval
        clock.t += 0.6
        assert n.watchdog()
        assert srv.recv(100) == b"WATCHDOG=1"
        assert n.stopping()
        assert srv.recv(100) == b"STOPPING=1"
    finally:
        n.close()
        srv.close()
    off = SystemdNotifier({}, clock)
    assert not off.enabled and not off.ready() and not off.watchdog()


# ------------------------------------------------------------------ logs, metrics


def test_rejection_summary_rate_limited() -> None:
    buf = io.StringIO()
    clock = FakeClock()
    summ = RejectionSummary(make_logger(LogLevel.INFO, buf), interval_s=5.0, clock=clock)
    for _ in range(1000):
        summ.add("saturated")
    summ.add("band", 3)
    assert not summ.maybe_log()
    clock.t += 5.0
    assert summ.maybe_log()
    clock.t += 1.0
    summ.add("band")
    assert not summ.maybe_log()
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    assert len(lines) == 1
    assert lines[0]["event"] == "frames_rejected"
    assert lines[0]["counts"] == {"saturated": 1000, "band": 3} and lines[0]["total"] == 1003
    # the next interval counts afresh
    clock.t += 5.0
    assert summ.maybe_log()
    second = json.loads(buf.getvalue().splitlines()[-1])
    assert second["counts"] == {"band": 1} and second["total"] == 1
    quiet = io.StringIO()
    make_logger(LogLevel.WARNING, quiet).info("hidden")
    assert quiet.getvalue() == ""


def test_metrics_names_on_injected_registry() -> None:
    reg = CollectorRegistry()
    m = Metrics(reg)
    m.frames_rejected.labels(reason="band").inc()
    m.loop_state.state("closed")
    m.set_model(
        ModelMetadata(
            name="m", band="K", pixscale_arcsec=0.05, input_shape=(32, 32), scenario="S4",
            valid_range_nm=(-1100.0, 1200.5), git_revision="x", recipe={},
        ),
        model_id="abc",
    )  # fmt: skip
    info = (
        'focusloop_model_info{band="K",id="abc",input_shape="32x32",name="m",'
        'pixscale_arcsec="0.05",scenario="S4",valid_range_nm="-1100,1200.5"} 1.0'
    )
    text = generate_latest(reg).decode()
    for name in [
        "focusloop_frames_received_total",
        'focusloop_frames_rejected_total{reason="band"} 1.0',
        "focusloop_frames_lost_total",
        "focusloop_inference_latency_seconds_bucket",
        "focusloop_end_to_end_latency_seconds_bucket",
        "focusloop_estimate_nm",
        "focusloop_offset_nm",
        'focusloop_loop_state{focusloop_loop_state="closed"} 1.0',
        'focusloop_guard_actions_total{guard="step_limit"} 0.0',
        info,
        "focusloop_updates_total",
    ]:
        assert name in text, name
    Metrics(CollectorRegistry())  # a second registry: no global collision


# ------------------------------------------------------------------ config


def test_config_defaults_are_loopback(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(os.environ):
        if k.startswith("FOCUSLOOP_"):
            monkeypatch.delenv(k)
    c = load_config(None)
    assert c.endpoints.frames == "tcp://127.0.0.1:5555"
    assert c.endpoints.publish == "tcp://127.0.0.1:5556"
    assert c.endpoints.control == "tcp://127.0.0.1:5557"
    assert (c.metrics.host, c.metrics.port) == ("127.0.0.1", 9108)
    assert c.model.path.name == "focus_default.onnx"


def test_config_file_env_and_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "c.toml"
    p.write_text('[loop]\ngain = 0.4\nframes_per_update = 12\n[model]\npath = "m/x.onnx"\n')
    c = load_config(p)
    assert (c.loop.gain, c.loop.frames_per_update) == (0.4, 12)
    assert c.model.path == tmp_path / "m" / "x.onnx"  # relative to the file
    monkeypatch.setenv("FOCUSLOOP_LOOP__GAIN", "0.3")
    monkeypatch.setenv("FOCUSLOOP_MODEL__ACCEPT_BANDS", '["K", "Ks"]')
    c = load_config(p)
    assert c.loop.gain == 0.3 and c.loop.frames_per_update == 12
    assert c.model.accept_bands == ("K", "Ks")
    with pytest.raises(Exception, match="frozen"):
        c.loop.gain = 0.9
    monkeypatch.setenv("FOCUSLOOP_MODEL__ACCEPT_BANDS", '["J"]')
    with pytest.raises(ConfigError, match=r"^model\.accept_bands: "):
        load_config(p)
    monkeypatch.delenv("FOCUSLOOP_MODEL__ACCEPT_BANDS")
    p.write_text("[loop]\nstep_limit_nm = -1\n")
    with pytest.raises(ConfigError, match=r"^loop\.step_limit_nm: "):
        load_config(p)
    p.write_text("[endpoints]\nframes = '127.0.0.1:5555'\n")
    with pytest.raises(ConfigError, match=r"^endpoints\.frames: "):
        load_config(p)
    p.write_text("[loops]\ngain = 0.3\n")
    with pytest.raises(ConfigError, match=r"^loops: unknown key"):
        load_config(p)


# ------------------------------------------------------------------ control


FAKE_STATUS: StatusReply = {
    "state": "open",
    "offset_nm": 0.0,
    "gain": 0.3,
    "frames_per_update": 50,
    "frames_received": 0,
    "frames_rejected": 0,
    "uptime_s": 1.0,
    "model": {
        "id": "0" * 12,
        "band": "K",
        "pixscale": 0.05,
        "input_shape": [32, 32],
        "valid_range_nm": [-1000.0, 1000.0],
    },
    "rejected_by_reason": {},
    "hold_cause": None,
    "background_shape": None,
    "background_pending": 0,
}


class FakeTarget:
    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []

    def status(self) -> StatusReply:
        return FAKE_STATUS

    def set_state(self, state: LoopState) -> StateReply:
        self.calls.append(("state", state))
        return {"state": str(state), "offset_nm": 0.0, "hold_cause": None}

    def reset(self) -> StateReply:
        self.calls.append(("reset", None))
        return {"state": "open", "offset_nm": 0.0, "hold_cause": None}

    def set_params(self, gain: float | None, frames_per_update: int | None) -> ParamsReply:
        if frames_per_update is not None and frames_per_update > 100:
            raise CommandRefusedError("frames_per_update: too large")
        self.calls.append(("set", (gain, frames_per_update)))
        return {"gain": gain or 0.3, "frames_per_update": frames_per_update or 50}

    def start_background(self, frames: int) -> BackgroundReply:
        self.calls.append(("background", frames))
        return {"frames": frames}


def test_handle_request_dispatch_and_refusals() -> None:
    t = FakeTarget()

    def ask(m: Any) -> dict[str, Any]:
        return decode_reply(handle_request(msgpack.packb(m), t)[0])

    assert ask({"cmd": "status"}) == {"ok": True, **FAKE_STATUS}
    assert ask({"cmd": "close"})["state"] == "closed"
    assert ask({"cmd": "background", "frames": 4}) == {"ok": True, "frames": 4}
    assert ask({"cmd": "set", "gain": 0.2, "future_key": 1})["ok"] is True
    r = ask({"cmd": "set", "frames_per_update": 1000})
    assert r["ok"] is False and "frames_per_update" in r["error"]
    assert ask({"cmd": "set", "gain": 2.0})["ok"] is False
    assert ask({"cmd": "nope"})["ok"] is False
    assert ask(["cmd", "status"])["ok"] is False
    assert t.calls == [("state", LoopState.CLOSED), ("background", 4), ("set", (0.2, None))]


# ------------------------------------------------------------------ estimator


class FakeSession:
    def __init__(self) -> None:
        self.batches: list[int] = []

    def run(self, output_names: list[str] | None, input_feed: dict[str, Any]) -> list[Any]:
        (x,) = input_feed.values()
        self.batches.append(x.shape[0])
        return [np.stack([x.sum(axis=(1, 2, 3)), np.zeros(x.shape[0])], axis=1)]


def test_estimator_column_zero_with_fake_session(tiny_model: TinyModel) -> None:
    s = FakeSession()
    est = Estimator(s, tiny_model.meta)
    x = np.ones((3, 1, 16, 16), np.float32)
    x[1] *= 2
    assert list(est.estimate(x)) == [256.0, 512.0, 256.0]
    est.warm_up(4, 32)
    assert s.batches[1:] == [1, 32, 1, 32]


def test_load_model_checks(tmp_path: Path, tiny_model: TinyModel) -> None:
    kw: dict[str, Any] = {"intra_op_threads": 1, "inter_op_threads": 1}
    m = load_model(tiny_model.path, sha256_pin=sha256_file(tiny_model.path), **kw)
    assert m.id == sha256_file(tiny_model.path)[:12] and m.meta.window_px == 16
    with pytest.raises(ModelLoadError, match=r"model\.sha256"):
        load_model(tiny_model.path, sha256_pin="f" * 64, **kw)
    with pytest.raises(ModelLoadError, match="does not exist"):
        load_model(tmp_path / "nope.onnx", sha256_pin=None, **kw)
    bare = write_tiny_model(tmp_path / "bare.onnx", with_metadata=False)
    with pytest.raises(ModelLoadError, match="no 'focusloop' metadata"):
        load_model(bare.path, sha256_pin=None, **kw)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(os.urandom(300))
    with pytest.raises(ModelLoadError, match="not a loadable ONNX model"):
        load_model(junk, sha256_pin=None, **kw)


# ------------------------------------------------------------------ background


def test_background_collection_median_and_restart() -> None:
    store = BackgroundStore()
    assert not store.add(np.zeros((4, 4)))  # nothing pending: ignored
    store.start(3, deadline_s=10.0)
    assert store.pending == 3
    assert not store.add(np.full((4, 4), 10.0))
    assert not store.add(np.full((5, 5), 99.0))  # window changed: restart with it
    assert store.pending == 2
    assert not store.add(np.full((5, 5), 100.0))
    assert store.add(np.full((5, 5), 5000.0))  # a cosmic-ray frame: the median ignores it
    assert store.background is not None and store.background.shape == (5, 5)
    assert np.all(store.background == 100.0)
    store.start(2, deadline_s=10.0)
    assert not store.expire(9.0) and not store.expire(10.0)  # at the deadline: not yet
    assert store.expire(11.0) and store.pending == 0


def test_background_and_mask_files(tmp_path: Path) -> None:
    from astropy.io import fits

    from service.fitsfiles import FileHeader
    from service.fitswrite import write_frame_file

    hdr = FileHeader(imagetyp="DARK", exptime_s=0.01, band="K", pixscale_arcsec=0.05)
    cube = np.stack([np.full((8, 8), v, np.float32) for v in (10.0, 12.0, 11.0)])
    path = write_frame_file(tmp_path / "dark.fits", cube, hdr)
    mask_arr = np.zeros((8, 8), np.int16)
    mask_arr[2, 3] = 1
    fits.PrimaryHDU(mask_arr).writeto(tmp_path / "mask.fits")
    mask = load_mask(tmp_path / "mask.fits")
    bg = load_background_file(path, mask)
    assert bg[0, 0] == 11.0 and bg[2, 3] == 0.0
    store = BackgroundStore(bg, mask)
    frame = np.full((8, 8), 11.0, np.float32)
    frame[4, 4] += 300.0
    frame[2, 3] = 1e4  # a hot pixel, masked
    w = store.window(frame, 4)
    assert float(w.sum()) == pytest.approx(300.0)
    obj = write_frame_file(
        tmp_path / "obj.fits", cube, FileHeader(**{**hdr.__dict__, "imagetyp": "OBJECT"})
    )
    with pytest.raises(BackgroundError, match=r"background\.file"):
        load_background_file(obj, None)
    with pytest.raises(BackgroundError, match="bad_pixel_mask"):
        load_background_file(path, np.zeros((3, 3), bool))


def test_control_server_survives_a_failing_command() -> None:
    import zmq

    from service.control import ControlServer

    class Broken(FakeTarget):
        def status(self) -> StatusReply:
            raise RuntimeError("boom")

    ctx = zmq.Context()
    try:
        srv = ControlServer(ctx, "inproc://ctl-test")
        req = ctx.socket(zmq.REQ)
        req.connect("inproc://ctl-test")
        for body in ({"cmd": "status"}, {"cmd": "close"}):
            req.send(msgpack.packb(body))
            assert srv.socket.poll(1000)
            srv.serve_pending(Broken())
            assert req.poll(1000)
            replies = decode_reply(req.recv())
            if body["cmd"] == "status":
                assert replies["ok"] is False and "boom" in replies["error"]
            else:
                assert replies == {
                    "ok": True,
                    "state": "closed",
                    "offset_nm": 0.0,
                    "hold_cause": None,
                }
    finally:
        ctx.destroy(linger=0)


def test_control_server_reads_no_oversized_request_and_bounds_its_echo() -> None:
    import zmq

    from service.control import ControlServer
    from service.control_protocol import MAX_CONTROL_REQUEST_BYTES, MAX_ECHO_CHARS

    ctx = zmq.Context()
    try:
        # tcp: inproc passes messages whole, without the size check of a wire decoder
        srv = ControlServer(ctx, "tcp://127.0.0.1:*")
        last = srv.socket.getsockopt(zmq.LAST_ENDPOINT)
        assert isinstance(last, bytes)
        endpoint = last.decode()
        big = ctx.socket(zmq.REQ)
        big.connect(endpoint)
        big.send(msgpack.packb({"cmd": "x" * MAX_CONTROL_REQUEST_BYTES}))
        small = ctx.socket(zmq.REQ)
        small.connect(endpoint)
        small.send(msgpack.packb({"cmd": "y" * 1000}))
        handled = []
        for _ in range(40):  # 2 s for both to arrive
            handled += srv.serve_pending(FakeTarget())
            if small.poll(50):
                break
        reply = decode_reply(small.recv())
        # only the small request was read; its error repeats a bounded part of it
        assert handled == [None] and reply["ok"] is False
        assert f"unknown cmd '{'y' * MAX_ECHO_CHARS}...'" in reply["error"]
        assert len(reply["error"]) < MAX_ECHO_CHARS + 40
        assert not big.poll(100)
    finally:
        ctx.destroy(linger=0)


def test_batched_pixel_checks_agree_with_the_per_frame_ones() -> None:
    rng = np.random.default_rng(3)
    stack = rng.integers(0, 1000, size=(6, 8, 8)).astype("<u2")
    stack[2, 3, 4] = 65535
    stack[5, 0, 0] = int(CRIT.saturation_adu)  # at the level counts as saturated
    sat = F.saturated_rows(stack, CRIT)
    # per frame as a one-frame stack: the same answer
    assert sat.tolist() == [bool(F.saturated_rows(f[np.newaxis], CRIT)[0]) for f in stack]
    assert sat.tolist() == [False, False, True, False, False, True]
    wins = np.zeros((3, 4, 4), np.float32)
    wins[1] += CRIT.min_flux_adu / 32.0  # half the floor
    wins[2] += CRIT.min_flux_adu / 8.0  # twice the floor
    totals = F.window_totals_adu(wins)
    # each window's float64 sum, as a single window's
    assert totals.tolist() == [float(w.sum(dtype=np.float64)) for w in wins]
    assert [F.flux_reason(t, CRIT) for t in totals] == ["zero_flux", "low_flux", None]


def test_state_save_fsyncs_the_file_and_then_its_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import stat

    import service.atomic as atomic

    kinds: list[str] = []
    real = os.fsync

    def spy(fd: int) -> None:
        kinds.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real(fd)

    monkeypatch.setattr(atomic.os, "fsync", spy)
    save_state(tmp_path / "state.json", PersistedState(offset_nm=1.0, state=LoopState.OPEN))
    # the file before the rename (its content), then the directory (the rename)
    assert kinds == ["file", "dir"]
