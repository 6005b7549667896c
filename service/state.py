"""The loop's persisted state: offset, commanded state and update counter.

Written atomically (temporary file in the same directory, fsync, rename) at
every loop update and at shutdown, and read back at start, so a restart or a
crash resumes with the focus offset the bench already has applied. A missing
file is a fresh start; an unreadable or invalid one is reported by the caller
and ignored (start from 0): the daemon never fails to start because of it.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.protocol import LoopState


class PersistedState(BaseModel):
    """What survives a restart.

    Attributes
    ----------
    offset_nm
        Accumulated focus offset, nm RMS (Noll Z4).
    state
        The operator's commanded state (automatic holds are not persisted:
        they are re-derived from the frames after a restart).
    update_seq
        Last published ``focus.offset`` ``seq``, so the counter continues.

    Loop parameters (gain, frames per update) are not persisted: the
    configuration file stays their one source at start.
    """

    model_config = ConfigDict(frozen=True, extra="ignore")

    offset_nm: float = Field(allow_inf_nan=False)
    state: LoopState
    update_seq: int = Field(default=0, ge=0)


class StateFileError(ValueError):
    """The state file exists but cannot be used (one line)."""


def save_state(path: Path, state: PersistedState) -> None:
    """Write ``state`` to ``path`` atomically (tmp, fsync, rename, fsync dir)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(state.model_dump_json())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    # fsync the directory so the rename itself survives a power cut
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def load_state(path: Path) -> PersistedState | None:
    """The persisted state, or None when there is no file.

    Raises
    ------
    StateFileError
        The file exists but is unreadable or invalid.
    """
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise StateFileError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return PersistedState.model_validate_json(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "file"
        raise StateFileError(f"{path}: invalid state ({loc}: {first['msg']})") from None
