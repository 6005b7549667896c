"""``service.endpoints.bind``: an ipc:// path another process listens on is refused.

libzmq binds an ipc path by unlinking the file there, so without the check a
second daemon, bench or replay with the same path would silently take the
socket over from the first one, and the first one's clients would talk to
the newcomer. A TCP port in use fails on its own; the ipc case must fail the
same way (``EADDRINUSE``), and a socket file left by a process that is gone
must not block a restart.
"""

from __future__ import annotations

import errno
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zmq

from service.control import ControlServer
from service.endpoints import bind, ipc_path_in_use
from service.publish import Publisher


@pytest.fixture()
def ctx() -> Iterator[zmq.Context[zmq.Socket[bytes]]]:
    c: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    yield c
    c.destroy(linger=0)


def test_a_path_nobody_listens_on_is_free(tmp_path: Path) -> None:
    assert not ipc_path_in_use(str(tmp_path / "absent.sock"))
    # a socket file whose process is gone (a crash leaves it): connection refused
    stale = tmp_path / "stale.sock"
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.bind(str(stale))
    raw.close()
    assert stale.exists() and not ipc_path_in_use(str(stale))


def test_a_second_bind_of_an_ipc_path_is_refused_and_the_first_keeps_it(
    tmp_path: Path, ctx: zmq.Context[zmq.Socket[bytes]]
) -> None:
    endpoint = f"ipc://{tmp_path / 'offsets.sock'}"
    first = ctx.socket(zmq.PUB)
    bind(first, endpoint)
    assert ipc_path_in_use(str(tmp_path / "offsets.sock"))
    second = ctx.socket(zmq.PUB)
    with pytest.raises(zmq.ZMQError) as exc:
        bind(second, endpoint)
    assert exc.value.errno == errno.EADDRINUSE
    assert "Address already in use" in str(exc.value)
    # the first publisher still holds the path: a new subscriber hears it, not a newcomer
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    for _ in range(200):
        first.send(b"from the first")
        if sub.poll(10):
            break
    assert sub.recv() == b"from the first"


def test_a_stale_socket_file_does_not_block_a_restart(
    tmp_path: Path, ctx: zmq.Context[zmq.Socket[bytes]]
) -> None:
    path = tmp_path / "control.sock"
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.bind(str(path))
    raw.close()
    rep = ctx.socket(zmq.REP)
    bind(rep, f"ipc://{path}")  # libzmq replaces the stale file
    assert ipc_path_in_use(str(path))


def test_an_abstract_ipc_name_in_use_is_refused(ctx: zmq.Context[zmq.Socket[bytes]]) -> None:
    name = f"@focusloop-test-{uuid.uuid4().hex}"
    assert not ipc_path_in_use(name)
    first = ctx.socket(zmq.PUB)
    bind(first, f"ipc://{name}")
    assert ipc_path_in_use(name)
    with pytest.raises(zmq.ZMQError) as exc:
        bind(ctx.socket(zmq.PUB), f"ipc://{name}")
    assert not first.closed
    assert exc.value.errno == errno.EADDRINUSE


def test_the_daemons_sockets_refuse_a_path_in_use(
    tmp_path: Path, ctx: zmq.Context[zmq.Socket[bytes]]
) -> None:
    """The offsets PUB and the control REP of a second daemon on the same paths."""
    pub_ep, ctl_ep = f"ipc://{tmp_path / 'pub.sock'}", f"ipc://{tmp_path / 'ctl.sock'}"
    # held: a socket that is garbage-collected closes, and frees its path
    held = (Publisher(ctx, pub_ep, sndhwm=10), ControlServer(ctx, ctl_ep))
    with pytest.raises(zmq.ZMQError, match="Address already in use"):
        Publisher(ctx, pub_ep, sndhwm=10)
    with pytest.raises(zmq.ZMQError, match="Address already in use"):
        ControlServer(ctx, ctl_ep)
    assert all(h.socket.closed is False for h in held)
