"""Checks of ``model-export`` arguments, made before any long work.

Every check raises :class:`service.clitools.UserError` with one line that
names the flag, so the dispatcher prints ``model-export: error: ...`` and
exits 2. They run before data loading, training or export, and create
nothing: a refused run leaves no file or directory behind.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from service.clitools import UserError

if TYPE_CHECKING:
    from model_export.resnet import FocusResNet

# Model windows, px. The network reduces a window 16-fold (stride-2 stem and
# three stride-2 stages), so below 8 px its last stages see a single pixel;
# above 256 px (5 times the 48 px Nyquist window) a data set's windows no
# longer fit in memory, and no camera of the bench has such a frame.
MIN_WINDOW_PX: Final = 8
MAX_WINDOW_PX: Final = 256
# Seeds go to numpy and to torch.manual_seed (which overflows past 64 bits).
MAX_SEED: Final = 2**32 - 1


def check_finite(flag: str, value: float) -> None:
    """Refuse NaN and infinities (pydantic and ``<`` comparisons let some through)."""
    if not math.isfinite(value):
        raise UserError(f"{flag} must be a finite number, got {value}")


def check_seed(flag: str, value: int) -> None:
    """Refuse seeds that numpy or torch cannot take."""
    if not 0 <= value <= MAX_SEED:
        raise UserError(f"{flag} must be an integer in 0 .. {MAX_SEED}, got {value}")


def check_window(flag: str, value: int) -> None:
    """Refuse a window side outside :data:`MIN_WINDOW_PX` .. :data:`MAX_WINDOW_PX`."""
    if not MIN_WINDOW_PX <= value <= MAX_WINDOW_PX:
        raise UserError(
            f"{flag} must be {MIN_WINDOW_PX} .. {MAX_WINDOW_PX} px, got {value}"
            + (" (omit it for the default)" if value <= 0 else "")
        )


def check_valid_range(flag: str, value: tuple[float, float] | list[float] | None) -> None:
    """Refuse a non-finite or empty ``LO HI`` interval (JSON metadata cannot hold inf)."""
    if value is None:
        return
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise UserError(f"{flag}: LO and HI must be finite numbers, got {lo} {hi}")
    if not lo < hi:
        raise UserError(f"{flag}: LO {lo} must be < HI {hi}")
    if not lo <= 0.0 <= hi:
        # the daemon clips every estimate into the range: it must hold a focused star
        raise UserError(f"{flag}: {lo} .. {hi} must contain 0 (the range guard clips into it)")


def check_out_file(path: Path, flag: str = "--out", *, create_parents: bool = False) -> None:
    """``path`` can be written: not a directory, in a writable directory.

    With ``create_parents`` the directory may be missing (the writer makes
    it); otherwise it must exist.
    """
    from service.paths import output_file_problem

    problem = output_file_problem(path, create_parents=create_parents)
    if problem is not None:
        raise UserError(f"{flag} {path}: {problem}")


def check_out_dir(path: Path, flag: str = "--out") -> None:
    """``path`` is or can be made a writable directory; creates nothing.

    The directory itself is made later, by the work that fills it, so that a
    run refused or failing before that leaves no empty directory.
    """
    from service.paths import output_dir_problem

    problem = output_dir_problem(path)
    if problem is not None:
        raise UserError(f"{flag} {path}: {problem}")


def check_file_name(flag: str, value: str) -> None:
    """Refuse a value used in file names that is not one plain name component."""
    if value in ("", ".", "..") or Path(value).name != value or "\0" in value:
        raise UserError(f"{flag} {value!r} must be a plain name (no '/', not '.' or '..')")
    if len(value.encode()) > 200:  # file names hold 255 bytes, with prefix and suffix
        raise UserError(f"{flag} must be at most 200 bytes long, got {len(value.encode())}")


def read_checkpoint(path: Path, flag: str) -> tuple[dict[str, Any], FocusResNet]:
    """Load a checkpoint of ``model-export train`` and its network, or a one-line error.

    Parameters
    ----------
    path
        The checkpoint file.
    flag
        The flag that named it (``--checkpoint``, ``--init``, ``--resume``).
    """
    from model_export.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint

    if not path.is_file():
        raise UserError(f"{flag} {path} is not a file")
    try:
        ckpt = load_checkpoint(path)
        return ckpt, model_from_checkpoint(ckpt, where=str(path))
    except CheckpointError as exc:
        raise UserError(f"{flag} {exc}") from None
