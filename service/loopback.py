"""Free loopback endpoints, for tools and tests that start a daemon or a bench.

A port is chosen below the kernel's ephemeral range, not by binding port 0.
Port 0 hands out a port of that range, the one outgoing connections take
their local ports from. Between the choice and the daemon's bind, every
connection attempt (a SUB socket retrying a bench that is not up yet, a
client polling the daemon) could take the port, and the bind then failed
with "Address already in use" (a fresh-clone `make test`, 2026-12-15).
"""

from __future__ import annotations

import random
import socket
from pathlib import Path

# Linux's default ephemeral range is 32768-60999; ports are chosen from here
# up to the range's start.
LOWEST_PORT = 10000
_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_TRIES = 200


def ephemeral_range(path: Path = _RANGE_FILE) -> tuple[int, int] | None:
    """The kernel's range of local ports for outgoing connections, or None if unknown."""
    try:
        lo, hi = (int(v) for v in path.read_text().split())
    except (OSError, ValueError):
        return None
    return lo, hi


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _any_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_ports(
    n: int,
    *,
    rng: random.Random | None = None,
    ephemeral: tuple[int, int] | None = None,
) -> list[int]:
    """``n`` distinct TCP ports on 127.0.0.1 that were free a moment ago.

    Parameters
    ----------
    n
        How many ports.
    rng
        Chooses among the candidates (default: seeded from the OS).
    ephemeral
        The ephemeral range to stay below (default: the kernel's). Where it is
        unknown, or leaves no room above ``LOWEST_PORT``, the ports come from
        the kernel's port 0, as before.
    """
    rng = rng or random.Random()
    span = ephemeral or ephemeral_range()
    out: list[int] = []
    if span is not None and span[0] - LOWEST_PORT >= 100 * max(n, 1):
        for _ in range(_TRIES):
            if len(out) == n:
                break
            port = rng.randrange(LOWEST_PORT, span[0])
            if port not in out and _bindable(port):
                out.append(port)
    while len(out) < n:
        port = _any_port()
        if port not in out:
            out.append(port)
    return out


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (see :func:`free_ports`)."""
    return free_ports(1)[0]


def free_endpoint() -> str:
    """``tcp://127.0.0.1:PORT`` on a port that was free a moment ago."""
    return f"tcp://127.0.0.1:{free_port()}"


def free_endpoints(n: int) -> list[str]:
    """``n`` distinct ``tcp://127.0.0.1:PORT`` endpoints (see :func:`free_ports`)."""
    return [f"tcp://127.0.0.1:{port}" for port in free_ports(n)]
