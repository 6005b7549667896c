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
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Final

TMP_SUFFIX: Final = ".tmp"


def _create_temp(path: Path) -> Path:
    """A new, empty, uniquely named temporary file beside ``path``.

    Created with mode 0666, so the process's umask gives it the permissions of
    a plain ``open()`` (mkstemp's 0600 would make every result private).
    Reading the umask instead would mean setting it, which is process-wide and
    races with the threads that write files (the daemon's state writer).
    """
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}{TMP_SUFFIX}")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"no free temporary name beside {path}")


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
    tmp = _create_temp(path)
    try:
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


def temp_target(name: str) -> str | None:
    """The target file name of a temporary file ``.NAME.TOKEN.tmp``, or None if it is not one."""
    if not (name.startswith(".") and name.endswith(TMP_SUFFIX)):
        return None
    target, dot, _token = name[1 : -len(TMP_SUFFIX)].rpartition(".")
    return target if dot and target else None


def remove_stale_temps(directory: Path, owned: Callable[[str], bool]) -> None:
    """Delete the temporary files a killed run left in ``directory`` for the names it ``owned``.

    Temporary files of other targets are left alone: they may belong to
    another writer, or to files the run must not touch.
    """
    for tmp in directory.glob(f".*{TMP_SUFFIX}"):
        target = temp_target(tmp.name)
        if target is not None and owned(target):
            tmp.unlink(missing_ok=True)
