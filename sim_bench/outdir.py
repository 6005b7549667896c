"""The output directory of a run: manifest, resume, refusal, overwrite, cleanup.

- Each file is written atomically (:func:`service.fitswrite.write_frame_file`),
  so a file that exists is complete. A killed run leaves only complete files
  and perhaps hidden ``.tmp`` files, which the next run deletes; a restart
  with the same arguments skips the files that are complete
  (:func:`is_complete`).
- The writers fsync each file and the directory (``durable=True``), and the
  manifests too, so that a lost machine (a power cut, a kernel crash) leaves
  no renamed file that holds less than was written; a file found short
  anyway is not complete, and is written again.
- The manifest is written before the first file. A restart whose manifest
  differs (other scenario, seed, size or software version) is refused unless
  ``overwrite``, so two runs never mix into one directory.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import warnings
from collections.abc import Callable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any, Final

import numpy.typing as npt
from astropy.io import fits

from service.atomic import remove_stale_temps, write_text_atomic
from service.fitsfiles import TABLE_NAME, FileHeader
from service.fitsread import is_fits_name
from service.paths import output_dir_problem
from sim_bench.planning import DatasetError

# Keys of a manifest that are not compared at a restart: progress, and the
# source digest (an edit is warned about, not refused; see prepare_output_dir).
_VOLATILE_KEYS: Final = frozenset({"complete", "source_sha256"})


@dataclasses.dataclass(frozen=True)
class FileContent:
    """One file to write: pixels, keywords and the optional ``FRAMES`` table."""

    data: npt.NDArray[Any]
    header: FileHeader
    table: Mapping[str, npt.NDArray[Any]] | None = None


def software_version() -> str:
    """The installed focusloop version (recorded in manifests)."""
    try:
        return metadata.version("focusloop")
    except metadata.PackageNotFoundError:
        return "unknown"


def source_digest() -> str:
    """SHA-256 over the simulator's Python sources (``sim_bench``, commands excluded).

    Recorded in manifests so that resuming after an edit of the physics,
    which the package version does not reveal, can be warned about.
    """
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root).as_posix()
        if not rel.startswith("commands/"):
            h.update(rel.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def write_json_atomic(path: Path, obj: Mapping[str, Any]) -> None:
    """Write ``obj`` as JSON via a temporary file and a rename (never half-written), fsynced."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n", durable=True)


def check_output_dir(out_dir: Path) -> None:
    """Refuse an output path that is not a directory or cannot be written to.

    Probed by creating a file (:func:`service.paths.output_dir_problem`):
    permission bits alone do not tell, as root or on a read-only mount.
    """
    problem = output_dir_problem(out_dir)
    if problem is not None:
        raise DatasetError(f"--out: {problem}")


def _first_difference(old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
    # The manifest's own key order puts the arguments before what derives from them.
    for key in [*new, *(k for k in old if k not in new)]:
        if old.get(key) != new.get(key):
            return key
    return ""


def _leaf_differences(old: Any, new: Any, path: str) -> list[tuple[str, Any, Any]]:
    """``(dotted path, old, new)`` of the entries that differ below ``path`` (itself for leaves)."""
    if not (isinstance(old, Mapping) and isinstance(new, Mapping)):
        return [(path, old, new)] if old != new else []
    out: list[tuple[str, Any, Any]] = []
    for key in [*new, *(k for k in old if k not in new)]:
        out += _leaf_differences(old.get(key), new.get(key), f"{path}.{key}")
    return out


# The longest JSON list a difference message quotes (numbers and strings always are).
MAX_VALUE_CHARS = 40


def difference_message(old: Mapping[str, Any], new: Mapping[str, Any], manifest_name: str) -> str:
    """What differs between an existing manifest ``old`` and the run's ``new``, in words.

    The fields inside the first differing entry, dotted (``ramp.step_nm``,
    ``scenario.camera.magnitude``): that entry holds the arguments, those
    after it only derive from them. One field also gets both values when it
    is a number or a string, or a short list (a range such as
    ``[130.0, 230.0]``), e.g. ``ramp.step_nm differs from ramp.json: 250.0
    there, 500.0 now``.
    """
    key = _first_difference(old, new)
    diffs = _leaf_differences(old.get(key), new.get(key), key) or [(key, None, None)]
    if len(diffs) > 1:
        return f"{', '.join(path for path, _, _ in diffs)} differ from {manifest_name}"
    path, there, now = diffs[0]
    message = f"{path} differs from {manifest_name}"
    texts = [json.dumps(v) for v in (there, now)]
    scalars = all(v is None or isinstance(v, str | int | float | bool) for v in (there, now))
    # a list quoted only when short: a plan's batches would make the line unreadable
    if there != now and (scalars or all(len(t) <= MAX_VALUE_CHARS for t in texts)):
        message += f": {texts[0]} there, {texts[1]} now"
    return message


def warn_on_stderr(message: str) -> None:
    """Print ``message`` as a ``warning:`` line on stderr (what the commands show)."""
    print(f"warning: {message}", file=sys.stderr)


def prepare_output_dir(
    out_dir: Path,
    manifest: Mapping[str, Any],
    *,
    manifest_name: str,
    owned: Callable[[str], bool],
    overwrite: bool,
    warn: Callable[[str], object] = warn_on_stderr,
) -> None:
    """Make ``out_dir`` ready for a run described by ``manifest``.

    Deletes stray temporary files of a killed run. An existing manifest must
    equal ``manifest`` (then the run resumes) unless ``overwrite``, which
    deletes the files the run owns (``owned(name)``). FITS files the run does
    not own would join the data set, so they are refused. ``warn(message)``
    is told of a resume after the simulator's source changed (default: a line
    on stderr).
    """
    check_output_dir(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"--out {out_dir}: cannot create ({exc.strerror})") from None
    remove_stale_temps(out_dir, lambda name: owned(name) or name == manifest_name)
    path = out_dir / manifest_name
    if path.exists() and not overwrite:
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            raise DatasetError(f"--out {out_dir}: {manifest_name} is unreadable") from None
        ours = {k: v for k, v in manifest.items() if k not in _VOLATILE_KEYS}
        theirs = {k: v for k, v in old.items() if k not in _VOLATILE_KEYS}
        if ours != theirs:
            raise DatasetError(
                f"--out {out_dir} holds a run made with different arguments "
                f"({difference_message(theirs, ours, manifest_name)}); use --overwrite to "
                "replace it, or another --out"
            )
        if old.get("source_sha256") != manifest.get("source_sha256"):
            warn(
                f"the simulator's source changed since {out_dir} was started; "
                "resumed files may differ from the existing ones (--overwrite restarts)"
            )
    names = sorted(p.name for p in out_dir.iterdir() if p.is_file())
    foreign = [n for n in names if is_fits_name(Path(n)) and not owned(n)]
    if foreign:
        # They would be read as part of the data set; never delete them for the user.
        raise DatasetError(f"--out {out_dir} holds other FITS files ({foreign[0]}, ...)")
    if overwrite:
        for name in names:
            if owned(name) or name == manifest_name:
                (out_dir / name).unlink()
    elif not path.exists() and any(owned(n) for n in names):
        raise DatasetError(
            f"--out {out_dir} holds frame files but no {manifest_name}; use --overwrite"
        )
    write_json_atomic(path, {**manifest, "complete": False})


def is_complete(path: Path, n_frames: int | None = None, *, with_table: bool = False) -> bool:
    """Whether ``path`` is a finished file (of ``n_frames`` frames, when given).

    Writes are atomic, so existence nearly suffices. The file must also be as
    long as its headers say (every HDU's header and padded data): after a
    crash of the machine a renamed file can be short. The frame count also
    catches a file left by a different plan. With ``with_table``, the file
    must hold its ``FRAMES`` table: a file cut exactly after the pixels
    would otherwise pass, without its labels. Only the headers are read.
    """
    if not path.is_file():
        return False
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # astropy warns of a short file: it is answered here
            with fits.open(path, lazy_load_hdus=False) as hdul:
                h = hdul[0].header
                has_table = TABLE_NAME in hdul
                last = hdul[-1].fileinfo()
                end = int(last["datLoc"]) + int(last["datSpan"])
    except (OSError, ValueError, fits.VerifyError):
        return False
    if end != path.stat().st_size or (with_table and not has_table):
        return False
    frames = int(h.get("NAXIS3", 1) if h.get("NAXIS") == 3 else 1)
    return n_frames is None or frames == n_frames


def mark_complete(out_dir: Path, manifest_name: str, manifest: Mapping[str, Any]) -> None:
    """Record in the manifest that every file of the run exists."""
    write_json_atomic(out_dir / manifest_name, {**manifest, "complete": True})
