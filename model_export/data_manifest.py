"""Read the manifest (``dataset.json`` or ``ramp.json``) of a ``sim-bench`` directory.

Only our writers' manifests count (:func:`service.manifests.our_manifest`):
the bench a data set or ramp was simulated for, its seed, its diversity mode,
and whether it is a focus ramp. The frames themselves are read by
:mod:`model_export.data`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from service.manifests import MANIFEST_NAMES, RAMP_MANIFEST, our_manifest


def _manifest(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The ``dataset.json`` or ``ramp.json`` of a directory, if our writers wrote it.

    None where there is none, it is unreadable, or another tool's: such a file
    is one of the "other files" fits-frames.md ignores, so it may neither set
    the flips nor put its seed or bench into a model's metadata.
    """
    for name in MANIFEST_NAMES:
        manifest = our_manifest(directory, name)
        if manifest is not None:
            return manifest
    return None


# The fields of a manifest that say which bench a data set or ramp was simulated for.
_BENCH_CAMERA_FIELDS: tuple[str, ...] = (
    "band",
    "magnitude",
    "sampling_nyquist",
    "pixscale_arcsec",
    "diversity_nm",
    "diversity_mode",
)
_BENCH_FIELDS: tuple[str, ...] = (
    "name",
    "diversity_range_nm",
    "sodium_range_m",
    "start_nm",
    "stop_nm",
    "step_nm",
    "shots_per_step",
)


def manifest_bench(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The bench a ``sim-bench`` directory was simulated for, from its manifest (None: none).

    The scenario's (or ramp's) name and seed, its camera as overridden
    (band, star magnitude, sampling or pixel scale, diversity), the drawn
    diversity and sodium ranges, and a ramp's steps: what the model's
    metadata records of its data and of its validity ramp, so that a model
    retrained for another bench says which.
    """
    manifest = _manifest(directory) or {}
    section = manifest.get("scenario", manifest.get("ramp"))
    if not isinstance(section, dict):
        return None
    camera = section.get("camera")
    camera = camera if isinstance(camera, dict) else {}
    bench: dict[str, Any] = {k: camera[k] for k in _BENCH_CAMERA_FIELDS if k in camera}
    bench |= {k: section[k] for k in _BENCH_FIELDS if k in section}
    bench["seed"] = manifest.get("seed")
    return bench


def bench_differences(data: Mapping[str, Any] | None, ramp: Mapping[str, Any] | None) -> list[str]:
    """How a ramp's bench differs from the training data's (:func:`manifest_bench`), in words.

    The star's magnitude and the phase diversity (its mode, and its value or
    drawn range) set the frames a valid range is measured on; band and plate
    scale are refused elsewhere. Empty where they agree or either is unknown.
    """
    if not data or not ramp:
        return []

    def diversity(bench: Mapping[str, Any]) -> list[float] | None:
        drawn = bench.get("diversity_range_nm")
        fixed = bench.get("diversity_nm")
        if drawn is not None:
            return [float(v) for v in drawn]
        return None if fixed is None else [float(fixed), float(fixed)]

    out = []
    for key, say in (("magnitude", "magnitude {}"), ("diversity_mode", "diversity mode Z{}")):
        if key in data and key in ramp and data[key] != ramp[key]:
            out.append(f"{say.format(ramp[key])} (data: {say.format(data[key])})")
    d_data, d_ramp = diversity(data), diversity(ramp)
    if d_data is not None and d_ramp is not None and d_data != d_ramp:
        out.append(
            f"diversity {d_ramp[0]:g}..{d_ramp[1]:g} nm (data: {d_data[0]:g}..{d_data[1]:g} nm)"
        )
    return out


def manifest_seed(directory: str | os.PathLike[str]) -> int | None:
    """The data-set seed of a ``sim-bench`` directory (``dataset.json`` or ``ramp.json``)."""
    seed = (_manifest(directory) or {}).get("seed")
    return int(seed) if isinstance(seed, int) else None


def is_ramp(directory: str | os.PathLike[str]) -> bool:
    """Whether ``directory`` is a focus ramp of our writers (its ``ramp.json``).

    A ramp is one focus per step: ``sim-bench ramp`` for scoring, and the
    validity ramp whose range export records. Trained on, each step would
    pass for a batch, and the valid range would be measured on training data.
    """
    return our_manifest(directory, RAMP_MANIFEST) is not None


# Noll index of the diversity the x/y flips are valid for (Z6, cos 2 theta).
FLIP_DIVERSITY_MODE = 6
# Noll index of the diversity only the 180 degree rotation keeps (Z5, sin 2 theta).
ROTATE_DIVERSITY_MODE = 5


def manifest_diversity_mode(directory: str | os.PathLike[str]) -> int | None:
    """Noll index of the phase-diversity mode of a ``sim-bench`` directory (None: not recorded).

    Read from the camera of the manifest's scenario (``dataset.json``) or ramp
    (``ramp.json``).
    """
    manifest = _manifest(directory) or {}
    for key in ("scenario", "ramp"):
        section = manifest.get(key)
        camera = section.get("camera") if isinstance(section, dict) else None
        mode = camera.get("diversity_mode") if isinstance(camera, dict) else None
        if isinstance(mode, int):
            return mode
    return None
