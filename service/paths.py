"""Checks that an output location can be written, made before any long work starts.

The commands that write files (``estimate --out``, ``record --out``,
``watch --plot``) and the daemon's state file check their destination up
front, so that a typo fails at once in one line instead of with a traceback
after minutes of work. Each check returns why the location cannot be used
(a phrase, for the caller to prefix with its flag or config key) or None.

Writability is probed by creating and removing a temporary file: permission
bits alone do not tell (root, read-only mounts, ``/proc``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists (the one a ``mkdir -p`` starts from)."""
    p = path
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def directory_problem(directory: Path) -> str | None:
    """Why files cannot be created in the existing ``directory`` (None: they can)."""
    if not directory.is_dir():
        return f"{directory} is not a directory"
    try:
        fd, probe = tempfile.mkstemp(prefix=".focusloop-probe-", dir=directory)
    except OSError as exc:
        return f"cannot create files in {directory} ({_reason(exc)})"
    os.close(fd)
    Path(probe).unlink(missing_ok=True)
    return None


def output_file_problem(path: Path, *, create_parents: bool = False) -> str | None:
    """Why ``path`` cannot be (re)written by a rename into place (None: it can).

    Parameters
    ----------
    path
        The file to write; an existing regular file there is replaced.
    create_parents
        The writer creates missing parent directories (then the closest
        existing ancestor must be writable); otherwise the parent must exist.
    """
    try:
        if path.is_dir():
            return f"{path} is a directory"
        # a rename onto a device or FIFO would replace it (e.g. /dev/null as root)
        if os.path.lexists(path) and not path.is_file():
            return f"{path} is not a regular file"
        parent = path.parent
        if not create_parents:
            if os.path.lexists(parent) and not parent.is_dir():
                return f"{parent} is not a directory"
            if not parent.is_dir():
                return f"directory {parent} does not exist"
            return directory_problem(parent)
        return directory_problem(nearest_existing(parent))
    except OSError as exc:  # e.g. a parent we may not search
        return f"cannot access {path} ({_reason(exc)})"


def output_dir_problem(path: Path) -> str | None:
    """Why files cannot be written into directory ``path``, created if missing (None: they can)."""
    try:
        if os.path.lexists(path):
            if not path.is_dir():
                return f"{path} exists and is not a directory"
            return directory_problem(path)
        return directory_problem(nearest_existing(path.parent))
    except OSError as exc:
        return f"cannot access {path} ({_reason(exc)})"
