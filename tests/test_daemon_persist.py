"""The background state writer: newest state wins, flush, errors reported, close.

And the state file at start: an unusable one is set aside (never overwritten),
a location the daemon could never write is refused.
"""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import TinyModel
from test_daemon_support import Endpoints, write_config

from service.config import load_config
from service.daemon import DaemonStartError
from service.persist import StateWriter
from service.protocol import LoopState
from service.startup import check_state_path, restore_state, start
from service.state import PersistedState, load_state, save_state


def _st(offset_nm: float, seq: int = 0) -> PersistedState:
    return PersistedState(offset_nm=offset_nm, state=LoopState.CLOSED, update_seq=seq)


def test_flush_leaves_the_last_submitted_state_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    errors: list[Exception] = []
    w = StateWriter(path, lambda p, e: errors.append(e))
    try:
        for i in range(50):
            w.submit(_st(float(i), i))
        assert w.flush(timeout_s=5.0)
        st = load_state(path)
        assert st is not None and st.offset_nm == 49.0 and st.update_seq == 49
    finally:
        assert w.close()
    assert errors == []
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]  # no temporary left


def test_a_slow_disk_coalesces_to_the_newest_state(tmp_path: Path) -> None:
    gate, busy = threading.Event(), threading.Event()
    written: list[float] = []

    def slow_save(path: Path, st: PersistedState) -> None:
        busy.set()
        gate.wait(5.0)
        written.append(st.offset_nm)

    w = StateWriter(tmp_path / "s.json", lambda p, e: None, save=slow_save)
    w.submit(_st(1.0))  # the thread takes this one and blocks in the save
    assert busy.wait(5.0)
    assert not w.flush(timeout_s=0.01)  # still on disk
    for v in (2.0, 3.0, 4.0):
        w.submit(_st(v))  # while the disk is busy: only the newest is kept
    gate.set()
    assert w.flush(timeout_s=5.0)
    assert w.close()
    assert written == [1.0, 4.0]


def test_a_failed_save_is_reported_and_the_next_one_retries(tmp_path: Path) -> None:
    calls: list[float] = []
    errors: list[str] = []

    def flaky(path: Path, st: PersistedState) -> None:
        calls.append(st.offset_nm)
        if len(calls) == 1:
            raise OSError(28, "No space left on device")
        save_state(path, st)

    path = tmp_path / "s.json"
    w = StateWriter(path, lambda p, e: errors.append(f"{p.name}: {e}"), save=flaky)
    w.submit(_st(1.0))
    assert w.flush(timeout_s=5.0)  # a failure also completes the flush
    assert errors == ["s.json: [Errno 28] No space left on device"]
    assert load_state(path) is None
    w.submit(_st(2.0))
    assert w.flush(timeout_s=5.0)
    st = load_state(path)
    assert st is not None and st.offset_nm == 2.0
    w.close()


def test_close_writes_what_is_pending_and_stops(tmp_path: Path) -> None:
    path = tmp_path / "s.json"
    w = StateWriter(path, lambda p, e: None)
    w.submit(_st(-7.5, 3))
    assert w.close(timeout_s=5.0)
    st = load_state(path)
    assert st is not None and st.offset_nm == -7.5
    try:
        w.submit(_st(0.0))
    except RuntimeError as exc:
        assert "closed" in str(exc)
    else:
        raise AssertionError("submit after close must fail")


def test_writes_are_spaced_by_the_minimum_interval(tmp_path: Path) -> None:
    starts: list[float] = []

    def record(path: Path, st: PersistedState) -> None:
        starts.append(time.monotonic())

    w = StateWriter(tmp_path / "s.json", lambda p, e: None, min_interval_s=0.05, save=record)
    t0 = time.monotonic()
    for i in range(40):  # 40 states in about 0.2 s
        w.submit(_st(float(i)))
        time.sleep(0.005)
    assert w.flush(timeout_s=5.0)
    gaps = np.diff(starts)
    assert len(starts) <= 1 + (time.monotonic() - t0) / 0.05 + 1
    assert (gaps >= 0.05 - 1e-3).all()
    assert len(starts) >= 3
    assert w.close(timeout_s=5.0)


def test_close_writes_the_pending_state_without_waiting_for_the_interval(
    tmp_path: Path,
) -> None:
    written: list[float] = []

    def record(path: Path, st: PersistedState) -> None:
        written.append(st.offset_nm)

    # an interval far longer than close's timeout: a close that waited for it fails
    w = StateWriter(tmp_path / "s.json", lambda p, e: None, min_interval_s=600.0, save=record)
    w.submit(_st(1.0))
    assert w.flush(timeout_s=5.0)  # the first write does not wait
    w.submit(_st(99.0))  # due only in 10 minutes
    assert not w.flush(timeout_s=0.05)
    assert w.close(timeout_s=5.0)
    assert written == [1.0, 99.0]


def test_a_negative_interval_is_refused(tmp_path: Path) -> None:
    try:
        StateWriter(tmp_path / "s.json", lambda p, e: None, min_interval_s=-1.0)
    except ValueError as exc:
        assert "min_interval_s" in str(exc)
    else:
        raise AssertionError("a negative interval must be refused")


# ------------------------------------------------------------------ the state file at start

WALL = 1_800_000_000.0  # 2027-01-15T08:00:00Z
ASIDE = "state.json.bad-20270115T080000Z"


class Events:
    """A logger double that keeps the events."""

    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []

    def _log(self, event: str, **kw: Any) -> None:
        self.events.append((event, kw))

    debug = info = warning = error = _log


@pytest.mark.parametrize("content", [b"hello", b'{"offset_nm": 12.5, "state": "clo'])
def test_an_unusable_state_file_is_set_aside_not_overwritten(
    tmp_path: Path, content: bytes
) -> None:
    path = tmp_path / "state.json"
    path.write_bytes(content)
    log = Events()
    assert restore_state(path, log, wall=lambda: WALL) is None
    assert not path.exists()
    assert (tmp_path / ASIDE).read_bytes() == content
    ((event, kw),) = log.events
    assert event == "state_file_ignored"
    assert kw["moved_to"] == str(tmp_path / ASIDE) and "invalid state" in kw["error"]
    # a second bad file in the same second does not replace the first one set aside
    path.write_bytes(b"again")
    assert restore_state(path, log, wall=lambda: WALL) is None
    assert (tmp_path / ASIDE).read_bytes() == content
    assert (tmp_path / f"{ASIDE}-1").read_bytes() == b"again"


def test_a_valid_state_file_stays_in_place(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, _st(3.0, 2))
    st = restore_state(path, Events(), wall=lambda: WALL)
    assert st is not None and st.offset_nm == 3.0
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_state_locations_the_daemon_could_never_write(tmp_path: Path) -> None:
    check_state_path(None)
    check_state_path(tmp_path / "new" / "dir" / "state.json")  # save_state creates them
    with pytest.raises(DaemonStartError, match=r"^state\.path: .* is a directory$"):
        check_state_path(tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(DaemonStartError, match=r"^state\.path: .*file is not a directory$"):
        check_state_path(tmp_path / "file" / "state.json")
    if Path("/proc/self").exists():
        with pytest.raises(DaemonStartError, match=r"^state\.path: cannot create files in /proc"):
            check_state_path(Path("/proc/focusloop-test/state.json"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # no probe left


def test_serve_keeps_the_original_of_a_bad_state_file(
    tmp_path: Path, tiny_model: TinyModel
) -> None:
    """Start, stop (which saves), and the operator's file is still there under its new name."""
    path = tmp_path / "state.json"
    path.write_text("hello")
    ep = Endpoints.free()
    sections = ep.sections()
    sections["metrics"]["enabled"] = False
    sections["model"] = {"path": str(tiny_model.path), "warmup_runs": 1}
    sections["state"] = {"path": str(path)}
    cfg = load_config(write_config(tmp_path / "c.toml", sections))
    out = io.StringIO()
    daemon, cleanup = start(cfg, environ={}, stdout=out)
    try:
        assert daemon.shutdown() == 0
    finally:
        cleanup()
    (aside,) = tmp_path.glob("state.json.bad-*")
    assert aside.read_text() == "hello"
    st = load_state(path)
    assert st is not None and st.offset_nm == 0.0  # the final save went to a new file
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    ignored = [e for e in events if e["event"] == "state_file_ignored"]
    assert len(ignored) == 1 and ignored[0]["moved_to"] == str(aside)
