"""The run manifests the simulator's writers keep beside their files.

``sim_bench.outdir`` writes them (``dataset.json``, ``ramp.json``); the
readers here tell ours from a file of the same name that another tool wrote,
and whether a run is unfinished. The FITS layout itself needs no manifest
(:mod:`service.fitsfiles`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Final

# Manifests the simulator's writers keep beside their files (``sim_bench.outdir``):
# ``"complete": false`` marks a run that was interrupted and can be resumed.
# Ours carry ``"format": MANIFEST_FORMAT`` and the ``"kind"`` of their file name;
# a file of the same name that another tool wrote says nothing to our readers.
DATASET_MANIFEST: Final = "dataset.json"
RAMP_MANIFEST: Final = "ramp.json"
MANIFEST_NAMES: Final = (DATASET_MANIFEST, RAMP_MANIFEST)
MANIFEST_FORMAT: Final = 1
DATASET_KIND: Final = "dataset"
RAMP_KIND: Final = "ramp"
MANIFEST_KINDS: Final = {DATASET_MANIFEST: DATASET_KIND, RAMP_MANIFEST: RAMP_KIND}


def is_our_manifest(manifest: object, name: str) -> bool:
    """Whether ``manifest`` (parsed JSON of the file ``name``) was written by our writers."""
    return (
        isinstance(manifest, dict)
        and manifest.get("format") == MANIFEST_FORMAT
        and manifest.get("kind") == MANIFEST_KINDS.get(name)
    )


def unfinished_manifest(directory: str | os.PathLike[str]) -> Path | None:
    """The manifest of ``directory`` that says its run is incomplete, if any.

    fits-frames.md needs no manifest, and every file present is complete (the
    writers rename finished files into place), so a reader may replay such a
    directory. Scoring one is another matter: a half-written data set or ramp
    gives a score, or a valid range, of the part that happens to exist.

    Only a manifest of our writers counts (:func:`is_our_manifest`): a
    ``dataset.json`` of another tool is one of the "other files" the layout
    ignores, whatever it says.
    """
    d = Path(directory)
    for name in MANIFEST_NAMES:
        manifest = our_manifest(d, name)
        if manifest is not None and manifest.get("complete") is False:
            return d / name
    return None


def our_manifest(directory: str | os.PathLike[str], name: str) -> dict[str, Any] | None:
    """The parsed manifest ``name`` of ``directory``, if our writers wrote it.

    None where it is absent, unreadable, or another tool's (:func:`is_our_manifest`).
    """
    try:
        manifest = json.loads((Path(directory) / name).read_text())
    except (OSError, ValueError):
        return None
    return manifest if is_our_manifest(manifest, name) else None
