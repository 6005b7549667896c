"""The loop's persisted state: offset, commanded state and update counter.

Written atomically (temporary file in the same directory, fsync, rename) by
:class:`service.persist.StateWriter` after loop updates (at most every
``state.min_interval_s``; the newest state wins, superseded ones are never
written) and at shutdown, and read back at start, so a restart or a
crash resumes with the focus offset the bench already has applied. A missing
file is a fresh start; an unreadable or invalid one is reported by the caller
and ignored (start from 0), after :func:`set_aside` has renamed it out of the
way so that the first save does not destroy what may be an operator's file.
The daemon never fails to start because of its content, only because of a
location it could never write (:func:`state_path_problem`).
"""

from __future__ import annotations

import datetime as dt
import os
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.atomic import write_text_atomic
from service.paths import output_file_problem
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
    """Write ``state`` to ``path`` atomically and durably (fsync file and directory)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, state.model_dump_json(), durable=True)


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


def state_path_problem(path: Path) -> str | None:
    """Why the daemon could never save its state at ``path`` (None: it can).

    A directory, a device, or a location whose closest existing directory
    does not take new files; missing parent directories are fine, as
    :func:`save_state` creates them.
    """
    return output_file_problem(path, create_parents=True)


def aside_path(path: Path, when: dt.datetime) -> Path:
    """A free name for an unusable state file: ``state.json.bad-YYYYmmddTHHMMSSZ``.

    A counter is appended if that name is taken (two bad starts in one second),
    so an older set-aside file is never replaced.
    """
    stamp = when.astimezone(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    candidate = path.with_name(f"{path.name}.bad-{stamp}")
    n = 1
    while os.path.lexists(candidate):
        candidate = path.with_name(f"{path.name}.bad-{stamp}-{n}")
        n += 1
    return candidate


def set_aside(path: Path, when: dt.datetime) -> Path:
    """Rename the unusable state file at ``path`` to :func:`aside_path`; returns the new path.

    Raises
    ------
    OSError
        The rename failed (the file is then still at ``path``).
    """
    target = aside_path(path, when)
    os.rename(path, target)
    return target
