"""The git revision recorded in an exported model's metadata."""

from __future__ import annotations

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


def test_untracked_files_leave_it_clean(repo: Path) -> None:
    (repo / "scratch.txt").write_text("notes\n")
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD")


def test_changed_tracked_file_is_marked_dirty(repo: Path) -> None:
    (repo / "code.py").write_text("x = 2\n")
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD") + "-dirty"


def test_outside_a_repository_is_unknown(tmp_path: Path) -> None:
    plain = tmp_path / "plain"
    plain.mkdir()
    # GIT_CEILING_DIRECTORIES keeps git from finding a repository above tmp_path
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
        assert git_revision(plain) == "unknown"
