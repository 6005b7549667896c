"""Frames that are valid on the wire but break the arithmetic, and other hostile input.

protocol.md: "an invalid frame ... is rejected and counted with its reason;
the daemon never stops for one." These frames pass the decode (finite
pixels, a readable header) yet overflow float32 in the subtraction or in
the model; none may put a NaN on the wire, into the offset or into the
state file, and the daemon must not die or hang.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import onnxruntime as ort
import pytest
import zmq
from conftest import TinyModel
from test_daemon_support import header, inproc_daemon, star_frame

from service import protocol as P
from service.background import (
    MAX_COLLECTION_BYTES,
    BackgroundError,
    BackgroundStore,
    collection_peak_bytes,
    judged_master,
)
from service.config import DaemonConfig
from service.estimator import load_model
from service.frames import MAX_PIXEL_ADU, FrameCriteria, out_of_range_rows, saturated_rows
from service.guard import range_guard
from service.loop import FocusLoop, LoopParams
from service.protocol import LoopState
from service.source import Received

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO / "service" / "models" / "focus_default.onnx"


class Rig:
    """An in-process daemon (closed loop, 10 frames per update) and a SUB of its output."""

    def __init__(self, session: Any, meta: Any, model_path: Path, tmp: Path, tag: str) -> None:
        self.ctx = zmq.Context()
        self.cfg = DaemonConfig.model_validate(
            {
                "endpoints": {
                    "frames": f"inproc://frames{tag}",
                    "publish": f"inproc://out{tag}",
                    "control": f"inproc://ctl{tag}",
                },
                "model": {"path": str(model_path)},
                "loop": {"frames_per_update": 10, "initial_state": "closed"},
                "state": {"path": str(tmp / "state.json")},
            }
        )
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.bind(f"inproc://frames{tag}")
        self.d = inproc_daemon(self.cfg, session, meta, self.ctx, model_path)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(f"inproc://out{tag}")
        self.seq = 0

    def frame(self, pixels: np.ndarray, **over: Any) -> Received:
        h = header(self.seq, shape=list(pixels.shape), **over)
        dtype = np.dtype(h["dtype"])
        self.seq += 1
        parts = [P.TOPIC_FRAME, msgpack.packb(h), np.ascontiguousarray(pixels, dtype).tobytes()]
        return Received(parts=parts, t_recv_s=time.time())

    def out(self) -> list[Any]:
        msgs = []
        while self.sub.poll(100):
            msgs.append(P.decode_published(self.sub.recv_multipart()))
        return msgs

    def close(self) -> None:
        self.ctx.destroy(linger=0)


@pytest.fixture
def rig(tiny_model: TinyModel, tmp_path: Path) -> Iterator[Rig]:
    # the real ONNX graph: float32 sums overflow as in the shipped model
    session = ort.InferenceSession(str(tiny_model.path), providers=["CPUExecutionProvider"])
    r = Rig(session, tiny_model.meta, tiny_model.path, tmp_path, "tiny")
    yield r
    r.close()


def _overflowing_frame(kind: str, shape: tuple[int, int] = (32, 32)) -> np.ndarray:
    """Finite float32 pixels that would overflow later, in the subtraction or the model.

    The border (whose median is the background without a master) sits at
    -3.4e38. ``"window"``: the interior at +3.4e38, so the subtracted pixels
    would pass the float32 limit. ``"model"``: the interior at 0 (below
    saturation), so each subtracted pixel is a finite 3.4e38 but their float32
    sum in the model is not.
    """
    f = np.full(shape, -3.4e38, dtype=np.float32)
    f[4:-4, 4:-4] = 3.4e38 if kind == "window" else 0.0
    f[shape[0] // 2, shape[1] // 2] += 1000.0
    return f


def test_overflowing_frames_are_rejected_and_the_offset_stays_finite(rig: Rig) -> None:
    good = star_frame(5000.0)
    bad = [_overflowing_frame("window")] * 3 + [_overflowing_frame("model")] * 3
    with np.errstate(over="ignore", invalid="ignore"):
        rig.d.process([rig.frame(f) for f in bad])
    rig.d.process([rig.frame(good) for _ in range(12)])
    msgs = rig.out()
    est = [m for m in msgs if isinstance(m, P.EstimateMsg)]
    assert len(est) == 18
    # pixels past the saturation level, or far below any detector's zero
    assert [m.reason for m in est[:6]] == ["saturated"] * 3 + ["pixel_range"] * 3
    assert not any(m.accepted or m.estimate_nm is not None for m in est[:6])
    assert all(m.accepted for m in est[6:])
    offsets = [m for m in msgs if isinstance(m, P.OffsetMsg)]
    assert offsets, "the good frames close a window"
    for o in offsets:
        assert all(math.isfinite(v) for v in (o.estimate_nm, o.offset_nm, o.delta_nm, o.sodium_km))
        assert "range_clip" not in o.guards
    assert math.isfinite(rig.d.loop.offset_nm)


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is not in this checkout")
def test_the_shipped_model_never_publishes_nan(tmp_path: Path) -> None:
    model = load_model(DEFAULT_MODEL, sha256_pin=None, intra_op_threads=1, inter_op_threads=1)
    r = Rig(model.session, model.meta, DEFAULT_MODEL, tmp_path, "shipped")
    try:
        side = model.meta.window_px + 16
        meta = model.meta
        frames = [_overflowing_frame(k, (side, side)) for k in ("window", "model")]
        with np.errstate(over="ignore", invalid="ignore"):
            r.d.process([r.frame(f, band=meta.band, pixscale=meta.pixscale_arcsec) for f in frames])
        est = [m for m in r.out() if isinstance(m, P.EstimateMsg)]
        assert len(est) == 2
        for m in est:  # caught before the model: nothing non-finite goes out
            assert not m.accepted and m.reason in {"saturated", "pixel_range"}
            assert m.estimate_nm is None and m.raw_estimate_nm is None
    finally:
        r.close()


class NanSession:
    """Fake session: NaN for every window whose sum is odd-numbered in the batch."""

    def run(self, output_names: list[str] | None, input_feed: dict[str, Any]) -> list[Any]:
        (x,) = input_feed.values()
        out = x.sum(axis=(1, 2, 3))[:, None] / 100.0
        out[1::2] = np.nan
        out[2::4] = np.inf
        return [out.astype(np.float32)]


def test_a_model_returning_nan_rejects_those_frames_only(
    tiny_model: TinyModel, tmp_path: Path
) -> None:
    r = Rig(NanSession(), tiny_model.meta, tiny_model.path, tmp_path, "nan")
    try:
        r.d.process([r.frame(star_frame(5000.0)) for _ in range(8)])
        est = [m for m in r.out() if isinstance(m, P.EstimateMsg)]
        reasons = [m.reason for m in est]
        assert reasons == [None, "nonfinite_estimate", "nonfinite_estimate", "nonfinite_estimate",
                           None, "nonfinite_estimate", "nonfinite_estimate",
                           "nonfinite_estimate"]  # fmt: skip
        counted = r.d.metrics.frames_rejected.labels(reason="nonfinite_estimate")._value.get()
        assert counted == 6
        assert math.isfinite(r.d.loop.offset_nm)
        # the gauge shows the last accepted estimate, and a rejected inf is no range_clip
        assert r.d.metrics.estimate_nm._value.get() == pytest.approx(est[4].estimate_nm)
        assert r.d.metrics.guard_actions.labels(guard="range_clip")._value.get() == 0
    finally:
        r.close()


def test_an_object_frame_with_a_bad_header_still_gets_its_estimate(rig: Rig) -> None:
    good = star_frame(5000.0)
    batch = [rig.frame(good), rig.frame(good, band="J"), rig.frame(good, exptime=0.0),
             rig.frame(good, t=float("nan")), rig.frame(good)]  # fmt: skip
    rig.d.process(batch)
    est = {m.frame_seq: m for m in rig.out() if isinstance(m, P.EstimateMsg)}
    assert sorted(est) == [0, 1, 2, 3, 4]
    assert (est[1].reason, est[2].reason, est[3].reason) == ("band", "value", "value")
    assert not any(est[s].accepted for s in (1, 2, 3))
    # they arrived: not counted as lost as well as rejected
    assert rig.d.metrics.frames_lost._value.get() == 0


def test_a_header_without_seq_or_kind_is_only_counted(rig: Rig) -> None:
    h = header(0)
    del h["seq"]
    parts = [P.TOPIC_FRAME, msgpack.packb(h), star_frame(5000.0).tobytes()]
    rig.d.process([Received(parts=parts, t_recv_s=time.time())])
    assert [m for m in rig.out() if isinstance(m, P.EstimateMsg)] == []
    assert rig.d.metrics.frames_rejected.labels(reason="missing")._value.get() == 1


def test_f8_pixels_beyond_float32_are_nonfinite() -> None:
    px = np.zeros((4, 4))
    px[0, 0] = -1e39  # finite in float64, inf in float32
    h = header(0, shape=[4, 4], dtype="<f8")
    with pytest.raises(P.ProtocolError) as info:
        P.decode_frame([P.TOPIC_FRAME, msgpack.packb(h), px.astype("<f8").tobytes()])
    assert info.value.reason == "nonfinite"
    px[0, 0] = 3e38  # still a float32
    P.decode_frame([P.TOPIC_FRAME, msgpack.packb(h), px.astype("<f8").tobytes()])


def test_encode_frame_refuses_a_header_the_daemon_would_reject() -> None:
    h = P.FrameHeader(seq=0, t=0.0, exptime_s=0.01, shape=(2, 2), dtype="<u2",
                      kind=P.FrameKind.OBJECT, band="J", pixscale_arcsec=0.05)  # fmt: skip
    with pytest.raises(P.ProtocolError) as info:
        P.encode_frame(h, np.zeros((2, 2)))
    assert info.value.reason == "band"


def test_range_guard_does_not_call_nan_clipped() -> None:
    est, clipped = range_guard(np.array([np.nan, 700.0, -50.0]), (-600.0, 600.0))
    assert clipped.tolist() == [False, True, False]
    assert est[1] == 600.0


def test_the_loop_counts_a_nonfinite_estimate_as_rejected() -> None:
    params = LoopParams(gain=0.5, frames_per_update=2, step_limit_nm=100.0, offset_limit_nm=300.0,
                        min_valid_fraction=0.5, stale_after_s=2.0, clip_sigma=3.0,
                        clip_iters=5)  # fmt: skip
    loop = FocusLoop(params, clock=lambda: 0.0, state=LoopState.CLOSED)
    assert loop.add(0, float("nan"), reason=None, clipped=False) is None
    upd = loop.add(1, 10.0, reason=None, clipped=False)
    assert upd is None  # one accepted of two is not yet a window of 2
    upd = loop.add(2, 20.0, reason=None, clipped=False)
    assert upd is not None and upd.frames_used == 2 and upd.frames_rejected == 1
    assert math.isfinite(upd.offset_nm) and upd.estimate_nm == pytest.approx(15.0)


def test_saturation_of_a_signed_16_bit_camera() -> None:
    crit = FrameCriteria(window_px=4, accept_bands=frozenset({"K"}), pixscale_arcsec=0.05,
                         pixscale_rtol=0.1, saturation_adu=60000.0, min_flux_adu=0.0)  # fmt: skip
    stack = np.zeros((3, 4, 4), dtype="<i2")
    stack[1, 0, 0] = 32767  # the camera's clip level, below 60000
    stack[2, 0, 0] = 32766
    assert saturated_rows(stack, crit).tolist() == [False, True, False]
    as_u2 = stack.astype("<u2")
    assert saturated_rows(as_u2, crit).tolist() == [False, False, False]


def test_float_pixels_beyond_any_detector_are_flagged() -> None:
    stack = np.zeros((3, 4, 4), dtype="<f4")
    stack[1, 2, 2] = -2 * MAX_PIXEL_ADU
    stack[2, 0, 0] = 0.5 * MAX_PIXEL_ADU  # large, but a 32-bit camera's value
    assert out_of_range_rows(stack).tolist() == [False, True, False]
    stack[0, 1, 1] = 2 * MAX_PIXEL_ADU  # above: saturated_rows' job when saturation is lower
    assert out_of_range_rows(stack).tolist() == [True, True, False]
    assert out_of_range_rows(stack, above=False).tolist() == [False, True, False]
    ints = np.full((2, 4, 4), np.iinfo(np.int32).min, dtype="<i4")
    assert out_of_range_rows(ints).tolist() == [False, False]  # 32 bits: never beyond
    # 64-bit integers (a FITS file read offline) can be, either way
    wide = np.zeros((3, 4, 4), dtype=np.int64)
    wide[1, 0, 0], wide[2, 3, 3] = 2**32 + 1, -(2**32) - 1
    assert out_of_range_rows(wide).tolist() == [False, True, True]
    assert out_of_range_rows(np.abs(wide[:2]).astype(np.uint64)).tolist() == [False, True]


def test_a_bad_master_background_is_refused_and_the_old_one_kept() -> None:
    old = np.full((4, 4), 100.0, dtype=np.float32)
    store = BackgroundStore(old, saturation_adu=60000.0)
    for bad in (np.full((4, 4), np.inf), np.full((4, 4), -3e38), np.full((4, 4), 70000.0)):
        store.start(2, deadline_s=1e9)
        store.add(bad)
        with pytest.raises(BackgroundError, match="refused"):
            store.add(bad)
        assert store.background is old and store.pending == 0
    hot = np.full((4, 4), 100.0)
    hot[0, 0] = 65535.0  # a hot pixel does not move the median
    store.start(1, deadline_s=1e9)
    assert store.add(hot) and store.background is not old


@pytest.mark.parametrize("n_frames", [2, 3, 4])
def test_a_master_that_overflows_float32_names_the_pixel_not_an_inf(n_frames: int) -> None:
    """Fuzz: finite frames near the float32 limit overflow in the mean or median."""
    frames = np.full((n_frames, 4, 4), 3e38, dtype=np.float32)
    _, problem = judged_master(frames, saturation_adu=60000.0)
    assert problem == "a pixel of 3e+38 ADU is beyond any detector's range"
    # a median at saturation, with the pixels in range, is still named as such
    _, problem = judged_master(np.full((3, 4, 4), 7e4, np.float32), saturation_adu=6e4)
    assert problem == "its median 70000 ADU is at or beyond saturation (60000 ADU)"


def test_a_background_collection_is_bounded_in_memory() -> None:
    store = BackgroundStore()
    frame = np.zeros((2048, 2048), dtype="<f8")  # 32 MiB
    n = MAX_COLLECTION_BYTES // collection_peak_bytes(1, frame) + 1
    store.start(int(n), deadline_s=1e9)
    with pytest.raises(BackgroundError, match="ask for fewer"):
        store.add(frame)
    assert store.pending == 0 and store.background is None


def test_the_daemon_logs_a_refused_background_and_goes_on(rig: Rig) -> None:
    rig.d.background.start(2, deadline_s=time.monotonic() + 60)
    bad = np.full((32, 32), -3e38, dtype=np.float32)
    rig.d.process([rig.frame(bad, kind="background") for _ in range(2)])
    assert rig.d.background.background is None
    rig.d.process([rig.frame(star_frame(5000.0))])
    (m,) = [m for m in rig.out() if isinstance(m, P.EstimateMsg)]
    assert m.accepted


def test_a_state_that_cannot_be_saved_never_stops_the_loop(rig: Rig) -> None:
    errors: list[tuple[str, dict[str, Any]]] = []
    rig.d.log.error = lambda event, **kw: errors.append((event, kw))
    submitted: list[Any] = []
    assert rig.d.state_writer is not None
    rig.d.state_writer.submit = submitted.append
    rig.d.loop.offset_nm = float("nan")  # what the guards above keep out
    rig.d._persist()  # logged, not raised, and nothing handed to the writer
    assert [e for e, _ in errors] == ["state_save_failed"] and submitted == []
    assert "\n" not in errors[0][1]["error"]  # one line, not pydantic's full report
    rig.d.loop.offset_nm = 0.0
    rig.d._persist()
    assert len(submitted) == 1


def test_an_error_escaping_the_loop_closes_the_sockets(rig: Rig) -> None:
    def broken() -> None:
        raise RuntimeError("housekeeping exploded")

    rig.d.housekeeping = broken
    with pytest.raises(RuntimeError, match="exploded"):
        rig.d.run(lambda: False)
    assert rig.d.source.socket.closed and rig.d.control.socket.closed
    assert rig.d.publisher.socket.closed
    # so terminating the context returns instead of hanging on open sockets
    rig.sub.close(linger=0)
    rig.pub.close(linger=0)
    done = threading.Event()

    def term() -> None:
        rig.ctx.term()
        done.set()

    threading.Thread(target=term, daemon=True).start()
    assert done.wait(5.0)


def test_an_oversized_message_is_not_taken(tiny_model: TinyModel, tmp_path: Path,
                                           port_factory: Any) -> None:  # fmt: skip
    from service.source import FrameSource

    ctx = zmq.Context()
    try:
        endpoint = port_factory()
        pub = ctx.socket(zmq.PUB)
        pub.bind(endpoint)
        src = FrameSource(ctx, endpoint, rcvhwm=1000, clock=time.time, max_message_bytes=1 << 16)
        assert src.socket.getsockopt(zmq.MAXMSGSIZE) == 1 << 16
        small = [P.TOPIC_FRAME, msgpack.packb(header(0)), star_frame(5000.0).tobytes()]
        big = [P.TOPIC_FRAME, msgpack.packb(header(1)), bytes(1 << 17)]
        got: list[Received] = []
        end = time.monotonic() + 5.0
        while not got and time.monotonic() < end:  # slow joiner: until one arrives
            pub.send_multipart(small)
            src.socket.poll(50)
            got = src.drain(10)
        assert got
        pub.send_multipart(big)
        time.sleep(0.3)
        assert all(len(r.parts[2]) < (1 << 16) for r in src.drain(100))
        src.close()
        pub.close(linger=0)
    finally:
        ctx.destroy(linger=0)


def test_the_systemd_status_line_follows_the_offset(rig: Rig) -> None:
    from service.daemon import STATUS_INTERVAL_S, Clocks

    t = [100.0]
    shown: list[str] = []
    rig.d.clocks = Clocks(mono=lambda: t[0])

    def status(text: str) -> bool:
        shown.append(text)
        return True

    rig.d.notifier.status = status
    rig.d.housekeeping()
    assert shown == ["state closed, offset 0.0 nm"]
    rig.d.loop.offset_nm = -12.34
    t[0] += 0.5 * STATUS_INTERVAL_S
    rig.d.housekeeping()
    assert len(shown) == 1  # not on every pass of the loop
    t[0] += STATUS_INTERVAL_S
    rig.d.housekeeping()
    assert shown[-1] == "state closed, offset -12.3 nm"


def test_an_automatic_hold_says_which_rejections_caused_it(rig: Rig) -> None:
    # frames of another pixel scale: the invalid window's guard is low_flux, but
    # the log and status say pixscale
    events: list[tuple[str, dict[str, Any]]] = []
    real_info = rig.d.log.info

    def info(event: str, **kw: Any) -> Any:
        events.append((event, kw))
        return real_info(event, **kw)

    rig.d.log.info = info
    rig.d.process([rig.frame(star_frame(5000.0), pixscale=0.07) for _ in range(20)])
    st = rig.d.status()
    assert st["state"] == "hold" and st["hold_cause"] == "low_flux"
    assert st["rejected_by_reason"] == {"pixscale": 20}
    (changed,) = [kw for e, kw in events if e == "state_changed"]
    assert changed["cause"] == "low_flux" and changed["rejected_by"] == {"pixscale": 20}
    from service.commands.control import format_status

    text = format_status({"ok": True, **st})
    assert "hold (automatic: low_flux)" in text and "(pixscale 20)" in text
    assert st["background_shape"] is None and st["background_pending"] == 0
    assert "background         none (each frame's border median)" in text


def test_status_shows_the_master_background_and_a_running_collection(rig: Rig) -> None:
    from service.commands.control import format_status

    rig.d.start_background(2)
    flat = np.full((32, 32), 200.0, np.float32)
    rig.d.process([rig.frame(flat, kind="background")])
    st = rig.d.status()
    assert st["background_shape"] is None and st["background_pending"] == 1
    assert "none (each frame's border median), collecting: 1 background frames still wanted" in (
        format_status({"ok": True, **st})
    )
    rig.d.process([rig.frame(flat, kind="background")])
    st = rig.d.status()
    assert st["background_shape"] == [32, 32] and st["background_pending"] == 0
    assert "background         master 32x32 px\n" in format_status({"ok": True, **st})


def test_an_error_in_the_shutdown_closes_the_sockets_too(rig: Rig) -> None:
    def broken() -> None:
        raise RuntimeError("stopping exploded")

    rig.d.notifier.stopping = broken
    with pytest.raises(RuntimeError, match="stopping exploded"):
        rig.d.run(lambda: True)  # stops at once: the error comes from shutdown()
    assert rig.d.source.socket.closed and rig.d.control.socket.closed
    assert rig.d.publisher.socket.closed


def test_a_restored_offset_beyond_the_limit_is_clamped(
    tiny_model: TinyModel, tmp_path: Path
) -> None:
    # a state file from a daemon with a looser offset_limit_nm (or edited by hand)
    from service.protocol import LoopState
    from service.state import PersistedState

    session = ort.InferenceSession(str(tiny_model.path), providers=["CPUExecutionProvider"])
    ctx = zmq.Context()
    try:
        for k, (offset, want) in enumerate(((1e4, 300.0), (-1e4, -300.0), (120.0, 120.0))):
            # endpoints of their own: a closed socket's inproc name is freed asynchronously
            cfg = DaemonConfig.model_validate(
                {
                    "endpoints": {
                        "frames": f"inproc://framesR{k}",
                        "publish": f"inproc://outR{k}",
                        "control": f"inproc://ctlR{k}",
                    },
                    "model": {"path": str(tiny_model.path)},
                    "loop": {"offset_limit_nm": 300.0},
                }
            )
            restored = PersistedState(offset_nm=offset, state=LoopState.CLOSED, update_seq=3)
            d = inproc_daemon(
                cfg, session, tiny_model.meta, ctx, tiny_model.path, restored=restored
            )
            try:
                st = d.status()
                assert st["offset_nm"] == want and st["state"] == "closed"
                assert d.loop.update_seq == 3
            finally:
                for sock in (d.source, d.control, d.publisher):
                    sock.close()
    finally:
        ctx.destroy(linger=0)


def test_a_batch_counts_every_message_and_the_gauge_shows_its_last_estimate(rig: Rig) -> None:
    frames = [rig.frame(star_frame(flux)) for flux in (3000.0, 4000.0, 5000.0)]
    rig.d.process(frames)
    est = [m for m in rig.out() if isinstance(m, P.EstimateMsg)]
    assert [m.accepted for m in est] == [True, True, True]
    # three different estimates: the gauge is the last frame's, not the first's
    assert est[0].estimate_nm != est[2].estimate_nm
    assert rig.d.metrics.estimate_nm._value.get() == pytest.approx(est[2].estimate_nm)
    assert rig.d.metrics.frames_received._value.get() == 3
    assert rig.d.status()["frames_received"] == 3


def test_a_command_replies_with_the_state_the_loop_takes(tiny_model: TinyModel) -> None:
    from service.commands.control import format_ack
    from service.control_protocol import Command, ControlRequest

    now = [100.0]
    ctx = zmq.Context()
    try:
        cfg = DaemonConfig.model_validate(
            {
                "endpoints": {
                    "frames": "inproc://f-stale",
                    "publish": "inproc://o-stale",
                    "control": "inproc://c-stale",
                },
                "model": {"path": str(tiny_model.path)},
            }
        )
        session = ort.InferenceSession(str(tiny_model.path), providers=["CPUExecutionProvider"])
        d = inproc_daemon(cfg, session, tiny_model.meta, ctx, tiny_model.path, mono=lambda: now[0])
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect("inproc://o-stale")
        time.sleep(0.05)  # the subscription reaches the publisher
        assert d.set_state(LoopState.CLOSED)["state"] == "closed"  # frames are not late yet
        now[0] += cfg.loop.stale_after_s + 1.0
        # no frame for longer than stale_after_s: the loop holds again at once,
        # and the reply says so rather than the state asked for
        reply = d.set_state(LoopState.CLOSED)
        assert reply["state"] == "hold" and reply["hold_cause"] == "stale"
        # the AO side follows the offsets stream, not the replies: the hold is published
        msgs = []
        while sub.poll(200):
            msgs.append(P.decode_published(sub.recv_multipart()))
        offsets = [m for m in msgs if isinstance(m, P.OffsetMsg)]
        assert len(offsets) == 1
        assert offsets[0].state == "hold" and "stale" in offsets[0].guards
        assert d.reset()["hold_cause"] == "stale"
        line = format_ack(ControlRequest(cmd=Command.CLOSE), {"ok": True, **reply})
        assert line == "ok: close  offset_nm=+0.0  state=hold (automatic: stale)"
    finally:
        ctx.destroy(linger=0)
