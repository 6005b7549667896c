"""Atomic writes and the clean-up of what a killed writer leaves (service.atomic)."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.atomic import remove_stale_temps, temp_target, write_atomic, write_text_atomic


def test_failed_write_keeps_the_previous_file_and_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "state.json"
    write_text_atomic(target, "old\n")

    def half_write(tmp: Path) -> None:
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomic(target, half_write)
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


@pytest.mark.parametrize(
    ("name", "target"),
    [
        (".best.pt.1a2b3c4d.tmp", "best.pt"),
        (".batch_00004.fits.abc.tmp", "batch_00004.fits"),
        (".x.y.tmp", "x"),
        ("best.pt.1a2b3c4d.tmp", None),  # not hidden: not one of ours
        (".best.pt", None),
        (".token.tmp", None),  # no target before the token
        ("..tmp", None),
    ],
)
def test_temp_target(name: str, target: str | None) -> None:
    assert temp_target(name) == target


def test_the_temp_names_write_atomic_makes_parse_back(tmp_path: Path) -> None:
    seen: list[str] = []

    def write(tmp: Path) -> None:
        seen.append(tmp.name)
        tmp.write_text("{}")

    write_atomic(tmp_path / "report.json", write)
    assert temp_target(seen[0]) == "report.json"


def test_remove_stale_temps_removes_only_the_owned_targets(tmp_path: Path) -> None:
    for name in (".best.pt.aa.tmp", ".last.pt.bb.tmp", ".other.fits.cc.tmp", "keep.tmp"):
        (tmp_path / name).write_bytes(b"left by a SIGKILL")
    remove_stale_temps(tmp_path, {"best.pt", "last.pt"}.__contains__)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.fits.cc.tmp", "keep.tmp"]
