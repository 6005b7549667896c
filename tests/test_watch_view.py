"""The live view: state from a fake message stream, its rendering, the plot, the command."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import matplotlib.image as mpimg
import pytest
import zmq
from rich.console import Console
from test_e2e_support import loopback

from service.clitools import run_cli
from service.control_protocol import decode_request, encode_reply
from service.protocol import EstimateMsg, LoopState, OffsetMsg, encode_estimate, encode_offset
from service.watch import WatchState, plot, render


def _messages(t0: float, n_updates: int = 5) -> list[EstimateMsg | OffsetMsg]:
    msgs: list[EstimateMsg | OffsetMsg] = []
    offset = 0.0
    for u in range(n_updates):
        for i in range(10):
            seq = u * 10 + i
            ok = i != 9
            est = 200.0 - offset + (i - 4.5)
            msgs.append(
                EstimateMsg(
                    frame_seq=seq,
                    t=t0 + seq * 0.1,
                    accepted=ok,
                    reason=None if ok else "low_flux",
                    estimate_nm=est if ok else None,
                    raw_estimate_nm=est if ok else None,
                    latency_s=0.004,
                )
            )
        delta = 0.5 * (200.0 - offset)
        offset += delta
        msgs.append(
            OffsetMsg(
                seq=u,
                t=t0 + u + 0.95,
                state=LoopState.CLOSED,
                estimate_nm=200.0 - offset + delta,
                estimate_err_nm=1.0,
                frames_used=9,
                frames_rejected=1,
                first_frame_seq=u * 10,
                last_frame_seq=u * 10 + 9,
                delta_nm=delta,
                offset_nm=offset,
                sodium_km=-0.1,
                guards=("step_limit",) if u == 0 else (),
                model="0123456789ab",
            )
        )
    return msgs


def test_state_counts_rates_and_render() -> None:
    t0 = time.time() - 5.0
    state = WatchState()
    for m in _messages(t0):
        state.update(m, received_t_s=m.t)
    assert state.estimates_accepted == 45 and state.estimates_rejected == 5
    assert state.reasons["low_flux"] == 5 and state.guards["step_limit"] == 1
    acc, rej, upd = state.rates(now_s=t0 + 5.0)
    assert acc == pytest.approx(4.5) and rej == pytest.approx(0.5) and upd == pytest.approx(0.5)
    state.status = {
        "state": "closed",
        "gain": 0.5,
        "frames_per_update": 10,
        "frames_received": 50,
        "uptime_s": 12.0,
        "background_shape": [32, 32],
        "background_pending": 5,
    }
    console = Console(record=True, width=140)
    console.print(render(state, now_s=t0 + 5.0))
    text = console.export_text()
    assert "CLOSED" in text
    assert f"{state.upd_offset_nm[-1]:+.1f} nm" in text
    assert "guard step_limit" in text and "rejected: low_flux" in text
    assert "4.5 accepted/s" in text and "gain 0.5" in text and "0123456789ab" in text
    assert "master 32x32 px, collecting: 5 background frames still wanted" in text


def test_render_before_any_message() -> None:
    console = Console(record=True, width=100)
    state = WatchState(status_error="no reply from the daemon")
    console.print(render(state))
    text = console.export_text()
    assert "?" in text and "no reply" in text


def test_plot_writes_a_png(tmp_path: Path) -> None:
    state = WatchState()
    for m in _messages(1.8e9):
        state.update(m, received_t_s=m.t)
    out = plot(state, tmp_path / "watch.png")
    img = mpimg.imread(out)
    assert img.shape[0] > 300 and img.shape[1] > 600
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary left behind


def test_watch_command_with_a_fake_daemon(tmp_path: Path) -> None:
    pub_ep, ctl_ep = loopback(), loopback()
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(pub_ep)
    rep = ctx.socket(zmq.REP)
    rep.bind(ctl_ep)
    stop = threading.Event()
    served = []

    def daemon() -> None:
        msgs = _messages(time.time())
        i = 0
        while not stop.is_set():
            if rep.poll(0):
                served.append(decode_request(rep.recv()).cmd)
                rep.send(encode_reply(True, state="closed", gain=0.5, frames_per_update=10))
            m = msgs[i % len(msgs)]
            pub.send_multipart(
                encode_estimate(m) if isinstance(m, EstimateMsg) else encode_offset(m)
            )
            i += 1
            time.sleep(0.01)

    th = threading.Thread(target=daemon, daemon=True)
    th.start()
    png = tmp_path / "w.png"
    try:
        rc = run_cli(
            "focusloop",
            "",
            ["service.commands.watch"],
            [
                "watch",
                "--endpoint",
                pub_ep,
                "--control-endpoint",
                ctl_ep,
                "--duration-s",
                "1.5",
                "--plot",
                str(png),
            ],
        )
    finally:
        stop.set()
        th.join(2)
        pub.close(0)
        rep.close(0)
        ctx.term()
    assert rc == 0
    assert png.stat().st_size > 10_000
    assert served and all(c == "status" for c in served)


def test_watch_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = run_cli(
        "focusloop",
        "",
        ["service.commands.watch"],
        ["watch", "--plot", str(tmp_path / "missing" / "w.png")],
    )
    assert rc == 2 and "--plot" in capsys.readouterr().err
