"""The control client and the ``focusloop status|open|...`` commands against a fake REP server."""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zmq

from service.client import (
    ControlClient,
    ControlClientConfig,
    ControlRefusedError,
    ControlTimeoutError,
)
from service.clitools import run_cli
from service.control_protocol import Command, ControlRequest, decode_request, encode_reply
from service.protocol import ProtocolError

Handler = Callable[[bytes], bytes | None]

STATUS_FIELDS: dict[str, Any] = {
    "state": "closed",
    "offset_nm": 12.5,
    "gain": 0.3,
    "frames_per_update": 20,
    "frames_received": 1234,
    "frames_rejected": 5,
    "uptime_s": 3725.0,
    "model": {
        "id": "0123456789ab",
        "band": "K",
        "pixscale": 0.05,
        "input_shape": [32, 32],
        "valid_range_nm": [-900.0, 950.0],
    },
}


def daemon_like(raw: bytes) -> bytes:
    """A minimal daemon: validates with the protocol and answers like one."""
    try:
        req = decode_request(raw)
    except ProtocolError as exc:
        return encode_reply(False, str(exc))
    if req.cmd is Command.STATUS:
        return encode_reply(True, **STATUS_FIELDS)
    if req.cmd is Command.SET:
        return encode_reply(True, gain=req.gain, frames_per_update=req.frames_per_update)
    if req.cmd is Command.BACKGROUND:
        return encode_reply(False, "no background frames are arriving")
    return encode_reply(True, state=str(req.cmd))


class FakeRep:
    """A REP socket on a random loopback port, answering with ``handler`` in a thread.

    ``handler`` returning None means: do not answer this request in time (the
    reply is sent after ``delay_s``, when the client has given up).
    """

    def __init__(self, handler: Handler, delay_s: float = 0.0) -> None:
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.REP)
        self.sock.setsockopt(zmq.LINGER, 0)
        port = self.sock.bind_to_random_port("tcp://127.0.0.1")
        self.endpoint = f"tcp://127.0.0.1:{port}"
        self.handler = handler
        self.delay_s = delay_s
        self.requests: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            if not self.sock.poll(50):
                continue
            raw = self.sock.recv()
            self.requests.append(raw)
            reply = self.handler(raw)
            if reply is None:
                time.sleep(self.delay_s)
                reply = encode_reply(True, late=True)
            self.sock.send(reply)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close(linger=0)
        self.ctx.term()


@pytest.fixture
def server() -> Iterator[FakeRep]:
    srv = FakeRep(daemon_like)
    yield srv
    srv.stop()


def client_for(endpoint: str, timeout_s: float = 1.0) -> ControlClient:
    return ControlClient(ControlClientConfig(endpoint=endpoint, timeout_s=timeout_s))


def cli(*argv: str) -> int:
    # only the control module: the dispatcher's other modules belong to other engineers
    return run_cli("focusloop", "", ["service.commands.control"], list(argv))


def test_client_sends_protocol_requests(server: FakeRep) -> None:
    with client_for(server.endpoint) as c:
        st = c.status()
        assert st["ok"] and st["state"] == "closed" and st["model"]["band"] == "K"
        assert c.set(gain=0.5)["gain"] == 0.5
        assert c.close_loop()["state"] == "close"
    sent = [decode_request(r) for r in server.requests]
    assert [r.cmd for r in sent] == [Command.STATUS, Command.SET, Command.CLOSE]
    assert sent[1].gain == 0.5 and sent[1].frames_per_update is None


def test_client_refused_raises_with_reply(server: FakeRep) -> None:
    with client_for(server.endpoint) as c:
        with pytest.raises(ControlRefusedError, match="no background frames") as info:
            c.background(10)
        assert info.value.reply["ok"] is False
        # check=False hands the refusal back instead
        assert (
            c.request(ControlRequest(cmd=Command.BACKGROUND, frames=3), check=False)["ok"] is False
        )


def test_client_recovers_after_timeout() -> None:
    calls: list[int] = []

    def first_silent(raw: bytes) -> bytes | None:
        calls.append(1)
        return None if len(calls) == 1 else daemon_like(raw)

    srv = FakeRep(first_silent, delay_s=0.5)
    try:
        with client_for(srv.endpoint, timeout_s=0.2) as c:
            # the late reply comes after 0.5 s: a client that waited for it would
            # return it instead of raising
            with pytest.raises(ControlTimeoutError, match=srv.endpoint):
                c.status()
            # a REQ socket would now be stuck (EFSM); the client made a new one
            time.sleep(0.5)
            assert c.status()["state"] == "closed"
    finally:
        srv.stop()


def test_cli_status_readable_and_json(server: FakeRep, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("status", "--endpoint", server.endpoint) == 0
    out = capsys.readouterr().out
    assert "closed" in out and "+12.5 nm" in out and "0123456789ab" in out
    assert "01:02:05" in out  # 3725 s of uptime
    assert "-900 .. +950 nm" in out
    assert cli("status", "--endpoint", server.endpoint, "--json") == 0
    assert json.loads(capsys.readouterr().out)["frames_received"] == 1234


def test_cli_set_and_refusal(server: FakeRep, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        cli("set", "--gain", "0.25", "--frames-per-update", "7", "--endpoint", server.endpoint) == 0
    )
    req = decode_request(server.requests[-1])
    assert req.gain == 0.25 and req.frames_per_update == 7
    assert cli("background", "--frames", "5", "--endpoint", server.endpoint) == 1
    assert "no background frames" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["set", "--gain", "1.5"], "--gain"),
        (["set", "--gain", "0"], "--gain"),
        (["set"], "--gain and/or --frames-per-update"),
        (["set", "--frames-per-update", "0"], "--frames-per-update"),
        (["background", "--frames", "0"], "--frames"),
        (["status", "--timeout-s", "0"], "--timeout-s"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(
    server: FakeRep, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    assert cli(*argv, "--endpoint", server.endpoint) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err
    assert server.requests == []  # nothing was sent


def test_cli_no_daemon_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    # a port with nothing behind it: bind, note the port, release it
    s: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.REP)
    port = s.bind_to_random_port("tcp://127.0.0.1")
    s.close(linger=0)
    assert cli("status", "--endpoint", f"tcp://127.0.0.1:{port}", "--timeout-s", "0.2") == 2
    err = capsys.readouterr().err.strip()
    assert "no reply" in err and "\n" not in err


def test_cli_against_a_real_daemon(tiny_model: Any, capsys: pytest.CaptureFixture[str]) -> None:
    from service.benchmark import started_daemon
    from service.model_meta import model_id, sha256_file

    with started_daemon(Path(tiny_model.path)) as ep:
        assert cli("status", "--endpoint", ep.control, "--json") == 0
        st = json.loads(capsys.readouterr().out)
        assert st["state"] == "open" and st["offset_nm"] == 0.0
        assert st["model"]["id"] == model_id(sha256_file(tiny_model.path))
        assert cli("close", "--endpoint", ep.control) == 0
        assert (
            cli("set", "--gain", "0.5", "--frames-per-update", "3", "--endpoint", ep.control) == 0
        )
        capsys.readouterr()
        # within the protocol's range but above the daemon's limit: refused, exit 1
        assert cli("background", "--frames", "100000", "--endpoint", ep.control) == 1
        assert "frames must be <=" in capsys.readouterr().err
        assert cli("status", "--endpoint", ep.control) == 0
        out = capsys.readouterr().out
        assert "closed" in out and re.search(r"gain\s+0.5\n", out)


def test_cli_malformed_endpoint_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("status", "--endpoint", "127.0.0.1:5557") == 2
    err = capsys.readouterr().err.strip()
    assert "--endpoint" in err and "\n" not in err
