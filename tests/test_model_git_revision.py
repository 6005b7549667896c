"""The git revision recorded in an exported model's metadata."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from model_export.export import git_revision

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _git(repo: Path, *args: str) -> str:
    ident = ["-c", "user.name=t", "-c", "user.email=t@example.org", "-c", "commit.gpgsign=false"]
    done = subprocess.run(
        ["git", *ident, *args], cwd=repo, capture_output=True, text=True, check=True
    )
    return done.stdout.strip()


@pytest.fixture()
def repo(tmp_path: Path) -> Path:
    _git(tmp_path, "init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    _git(tmp_path, "add", "code.py")
    _git(tmp_path, "commit", "-q", "-m", "first")
    return tmp_path


def test_clean_tree_gives_the_commit(repo: Path) -> None:
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD")


def test_files_that_are_not_code_leave_it_clean(repo: Path) -> None:
    (repo / "scratch.txt").write_text("notes\n")
    # a tracked model or page changed by the export itself or by an edit
    (repo / "model.onnx").write_bytes(b"old")
    _git(repo, "add", "model.onnx")
    _git(repo, "commit", "-q", "-m", "model")
    (repo / "model.onnx").write_bytes(b"new")
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD")


def test_changed_tracked_module_is_marked_dirty(repo: Path) -> None:
    (repo / "code.py").write_text("x = 2\n")
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD") + "-dirty"


def test_untracked_module_is_marked_dirty(repo: Path) -> None:
    # the exported code may import a module that was never added
    (repo / "pkg").mkdir()
    (repo / "pkg" / "new.py").write_text("y = 1\n")
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD") + "-dirty"


def test_a_status_git_cannot_give_is_not_called_clean(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    head = _git(repo, "rev-parse", "HEAD")
    real = shutil.which("git")
    fake = tmp_path / "bin"
    fake.mkdir()
    # a git whose "status" fails (a locked or corrupt index) and which passes all else on
    (fake / "git").write_text(
        f'#!/bin/sh\nif [ "$1" = status ]; then exit 128; fi\nexec {real} "$@"\n'
    )
    (fake / "git").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}:{os.environ['PATH']}")
    assert git_revision(repo) == head + "-dirty"


def test_outside_a_repository_is_unknown(tmp_path: Path) -> None:
    plain = tmp_path / "plain"
    plain.mkdir()
    # GIT_CEILING_DIRECTORIES keeps git from finding a repository above tmp_path
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
        assert git_revision(plain) == "unknown"
