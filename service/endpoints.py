"""Binding a ZeroMQ endpoint that no other process holds.

On ``tcp://`` a second bind of a port fails with ``EADDRINUSE``. On
``ipc://`` libzmq unlinks whatever file is at the path and binds anew, so a
second daemon (or bench, or replay) started with the same ``ipc://`` path
would silently take the socket over from the first one, whose clients then
talk to the newcomer. :func:`bind` refuses that case with the same error a
TCP port in use gives, so every caller's existing handling applies.
"""

from __future__ import annotations

import errno
import os
import socket
from typing import Any

import zmq

IPC_PREFIX = "ipc://"
# an abstract-namespace ipc endpoint (Linux): no file, a leading NUL byte
_ABSTRACT = "@"


def unix_socket_address(path: str) -> str:
    """The ``AF_UNIX`` address of a socket path; ``@name`` is in the abstract namespace.

    Linux spells an abstract-namespace name with a leading NUL byte (no file);
    systemd's ``$NOTIFY_SOCKET`` and ``ipc://@name`` endpoints spell it ``@``.
    """
    return "\0" + path[1:] if path.startswith(_ABSTRACT) else path


def ipc_path_in_use(path: str, *, timeout_s: float = 0.5) -> bool:
    """Whether a process listens on the Unix socket ``path`` (an ``ipc://`` endpoint's path).

    A path that does not exist, or a socket file left by a process that is
    gone (the connection is refused), is free. A socket that accepts, or one
    that this process may not connect to, is in use: the bind would take it
    over, or fail later without saying why.
    """
    if not path.startswith(_ABSTRACT) and not os.path.exists(path):
        return False
    address = unix_socket_address(path)
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(timeout_s)
    try:
        probe.connect(address)
    except (ConnectionRefusedError, FileNotFoundError):
        return False
    except OSError:
        return True
    finally:
        probe.close()
    return True


def bind(sock: zmq.Socket[Any], endpoint: str) -> None:
    """``sock.bind(endpoint)``, refusing an ``ipc://`` path that another process listens on.

    Raises
    ------
    zmq.ZMQError
        ``EADDRINUSE`` for such a path (as for a TCP port in use), or
        ZeroMQ's own error.
    """
    if endpoint.startswith(IPC_PREFIX) and ipc_path_in_use(endpoint[len(IPC_PREFIX) :]):
        raise zmq.ZMQError(errno.EADDRINUSE, "Address already in use (another process listens)")
    sock.bind(endpoint)
