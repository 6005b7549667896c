"""Atomic file writes: a file that exists under its name is complete.

Every writer of the project (FITS frames, manifests, the daemon's state,
estimate CSVs, checkpoints, reports, ONNX models) writes to a hidden
temporary file in the target's directory, so that the rename stays on one
file system, and renames it over the target. Whatever happens in between,
a ``KeyboardInterrupt`` included, the temporary file is removed and the
previous version of the target is kept. Only a SIGKILL can leave a
temporary file, named ``.NAME.*.tmp``; :func:`remove_stale_temps` clears
them.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Final

TMP_SUFFIX: Final = ".tmp"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, write: Callable[[Path], object], *, durable: bool = False) -> Path:
    """Call ``write(tmp)``, then rename ``tmp`` to ``path``; ``tmp`` never outlives the call.

    Parameters
    ----------
    path
        The file to (re)place. Its directory must exist.
    write
        Writes the whole content to the path it is given (which exists, empty).
        An exception from it leaves ``path`` as it was.
    durable
        fsync the file before the rename and the directory after it, so that
        the new content survives a power cut (the daemon's state file).

    Returns
    -------
    Path
        ``path``.
    """
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    tmp = Path(name)
    try:
        # mkstemp makes the file 0600; the result should be as readable as a plain open()'s
        os.fchmod(fd, 0o666 & ~_umask())
        os.close(fd)
        write(tmp)
        if durable:
            with tmp.open("rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        # after a successful rename there is nothing left to remove
        tmp.unlink(missing_ok=True)
    if durable:
        _fsync_directory(path.parent)
    return path


def write_text_atomic(path: Path, text: str, *, durable: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`write_atomic`)."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), durable=durable)


def remove_stale_temps(directory: Path, names: Iterable[str]) -> None:
    """Delete the temporary files of ``names`` in ``directory`` that a killed run left."""
    for name in names:
        for tmp in directory.glob(f".{name}.*{TMP_SUFFIX}"):
            tmp.unlink(missing_ok=True)
