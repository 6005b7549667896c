"""The model's metadata: schema, and the one place it is read from an ONNX file.

``model-export export`` writes a :class:`ModelMetadata` as JSON under the
ONNX ``metadata_props`` key :data:`METADATA_KEY`. The daemon, offline
estimation and evaluation read it with :func:`read_metadata` from an
onnxruntime session, so they need neither torch nor the ``onnx`` package.

The graph's input is ``(batch, 1, ny, nx)`` float32: background-subtracted
windows from :func:`service.window.preprocess`, in ADU. The flux
normalisation is inside the graph. The output is ``(batch, n_outputs)``
float32 in nm RMS, column 0 being focus (Noll Z4).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Final

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

METADATA_KEY: Final = "focusloop"
SCHEMA_VERSION: Final = 1

# The names of the output columns (ModelMetadata.outputs), the contract between
# export, evaluation and the daemon: focus always first; then the astigmatism
# of a two-output regression head, or the bins head's own spread.
FOCUS_OUTPUT: Final = "focus_nm"
ASTIG_OUTPUT: Final = "astig_nm"
FOCUS_SD_OUTPUT: Final = "focus_sd_nm"


class ModelMetadataError(ValueError):
    """The model file lacks valid focusloop metadata (one-line message)."""


class ModelMetadata(BaseModel):
    """Provenance and interface of an exported focus estimator."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    schema_version: int = SCHEMA_VERSION
    name: str = Field(description="Human-readable model name")
    band: str = Field(pattern="^(H|K|Ks)$", description="Band the model was trained for")
    pixscale_arcsec: float = Field(gt=0, description="Detector pixel scale it expects, arcsec/px")
    input_shape: tuple[int, int] = Field(description="(ny, nx) of the model window, pixels")
    input_name: str = "window"
    output_name: str = "focus_nm"
    outputs: tuple[str, ...] = Field(default=(FOCUS_OUTPUT,), description="Output columns, nm RMS")
    units: str = "nm RMS"
    normalisation: str = Field(default="flux", description="Normalisation inside the graph")
    scenario: str = Field(description="Training scenario(s), e.g. 'S4' or 'S1>S2>S3>S4'")
    recipe: dict[str, Any] = Field(default_factory=dict, description="Training recipe")
    dataset_seeds: list[int] = Field(default_factory=list)
    git_revision: str = "unknown"
    metrics: dict[str, float] = Field(default_factory=dict)
    valid_range_nm: tuple[float, float] = Field(
        description=(
            "True-focus interval, nm RMS, that the range guard clips estimates to: where "
            "measured on a ramp (recipe.valid_range_source), the interval over which the "
            "mean response rises at every step by more than twice its standard error "
            "(model_export.metrics.RISE_SIGMA); otherwise the interval given at export"
        )
    )
    created_utc: str = ""

    @model_validator(mode="after")
    def _check(self) -> ModelMetadata:
        lo, hi = self.valid_range_nm
        if not lo < hi:
            raise ValueError(f"valid_range_nm must be (lo, hi) with lo < hi, got {lo}, {hi}")
        if not lo <= 0.0 <= hi:
            # the range guard clips every estimate into it: without 0 the loop could
            # never settle on a focused star
            raise ValueError(f"valid_range_nm must contain 0, got {lo}, {hi}")
        if min(self.input_shape) < 1:
            raise ValueError(f"input_shape must be positive, got {self.input_shape}")
        if not self.outputs or self.outputs[0] != FOCUS_OUTPUT:
            raise ValueError(f"the first output must be {FOCUS_OUTPUT}")
        return self

    @property
    def window_px(self) -> int:
        """Side of the square window (the model takes square windows)."""
        return int(self.input_shape[0])

    def to_props(self) -> dict[str, str]:
        """ONNX ``metadata_props`` entries (string -> string)."""
        return {METADATA_KEY: self.model_dump_json()}


def parse_metadata(props: dict[str, str], where: str = "model") -> ModelMetadata:
    """Parse the metadata from an ONNX custom-metadata map."""
    raw = props.get(METADATA_KEY)
    if raw is None:
        raise ModelMetadataError(f"{where}: no '{METADATA_KEY}' metadata (not a focusloop model)")
    try:
        return ModelMetadata.model_validate_json(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise ModelMetadataError(f"{where}: metadata field {loc!r}: {first['msg']}") from None


def read_metadata(session: Any, where: str = "model") -> ModelMetadata:
    """Metadata of a loaded ``onnxruntime.InferenceSession``."""
    return parse_metadata(dict(session.get_modelmeta().custom_metadata_map), where)


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file (the model's identity)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_id(sha256_hex: str) -> str:
    """The protocol's model identifier: the first 12 hex digits of the sha256."""
    return sha256_hex[:12]


def default_model_path() -> Path:
    """The shipped default model, inside the ``service`` package."""
    return Path(__file__).resolve().parent / "models" / "focus_default.onnx"
