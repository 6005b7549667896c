"""Free loopback ports: below the ephemeral range, distinct, and free when handed out."""

from __future__ import annotations

import random
import socket
from pathlib import Path

import pytest

from service.loopback import LOWEST_PORT, ephemeral_range, free_endpoints, free_ports

EPHEMERAL = (32768, 60999)


def _bind(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", port))
    s.listen()
    return s


def test_ports_stay_below_the_ephemeral_range_that_connections_draw_from() -> None:
    ports = free_ports(20, ephemeral=EPHEMERAL)
    assert len(set(ports)) == 20
    assert all(LOWEST_PORT <= p < EPHEMERAL[0] for p in ports)
    for p in ports:  # each really is free
        _bind(p).close()


def test_the_kernels_own_range_is_used_where_it_can_be_read() -> None:
    span = ephemeral_range()
    if span is None or span[0] - LOWEST_PORT < 100:
        pytest.skip("no ephemeral range with room below it on this machine")
    assert all(p < span[0] for p in free_ports(5))


def test_a_port_in_use_is_skipped() -> None:
    first = random.Random(3).randrange(LOWEST_PORT, EPHEMERAL[0])
    busy = _bind(first)
    try:
        got = free_ports(3, rng=random.Random(3), ephemeral=EPHEMERAL)
    finally:
        busy.close()
    assert first not in got and len(set(got)) == 3


def test_without_room_below_the_range_the_kernel_chooses() -> None:
    # a range that starts at LOWEST_PORT leaves nothing below it
    ports = free_ports(4, ephemeral=(LOWEST_PORT, 60999))
    assert len(set(ports)) == 4
    for p in ports:
        _bind(p).close()
    kernel = ephemeral_range()
    if kernel is not None:  # port 0 draws from the kernel's range
        assert all(kernel[0] <= p <= kernel[1] for p in ports)


@pytest.mark.parametrize("text", ["", "32768", "a b", "1 2 3"])
def test_an_unreadable_range_is_unknown(text: str, tmp_path: Path) -> None:
    path = tmp_path / "range"
    path.write_text(text)
    assert ephemeral_range(path) is None
    assert ephemeral_range(tmp_path / "missing") is None


def test_a_range_file_is_parsed(tmp_path: Path) -> None:
    path = tmp_path / "range"
    path.write_text("32768\t60999\n")
    assert ephemeral_range(path) == EPHEMERAL


def test_endpoints_name_distinct_loopback_ports() -> None:
    eps = free_endpoints(4)
    assert len(set(eps)) == 4
    assert all(e.startswith("tcp://127.0.0.1:") for e in eps)
