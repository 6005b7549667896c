"""ONNX export with the focusloop metadata, and the export check.

The graph takes ``(batch, 1, w, w)`` float32 background-subtracted windows
(dynamic batch axis) and returns ``(batch, n_outputs)`` float32 nm RMS; the
flux normalisation and the output scaling are inside it. The
:class:`service.model_meta.ModelMetadata` is stored as JSON in the ONNX
``metadata_props``. The check compares onnxruntime with torch on real
windows.
"""

from __future__ import annotations

import os
import subprocess
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt
import torch

from model_export.resnet import FocusResNet
from model_export.train import predict
from service.atomic import write_atomic
from service.model_meta import ModelMetadata, read_metadata

if TYPE_CHECKING:
    import onnxruntime as ort

OPSET = 17


class ExportCheckError(RuntimeError):
    """onnxruntime and torch disagree beyond the tolerance."""


# What a rebuild needs from the tree: the code and its dependencies. Models,
# docs and data are left out, so exporting over the tracked default model or
# editing a page does not mark the next export dirty.
_CODE_PATHSPEC: Final = ("*.py", "pyproject.toml")


def git_revision(directory: str | os.PathLike[str] | None = None) -> str:
    """``git rev-parse HEAD`` of ``directory`` (default: this package), 'unknown' if none.

    ``-dirty`` is appended when the code (``*.py``, ``pyproject.toml``)
    differs from that commit, untracked modules included, or when git cannot
    tell: a model exported from uncommitted code must not claim a clean
    revision.
    """
    where = Path(directory) if directory else Path(__file__).resolve().parent
    head = _git(where, "rev-parse", "HEAD")
    if not head:
        return "unknown"
    changes = _git(where, "status", "--porcelain", "--untracked-files=all", "--", *_CODE_PATHSPEC)
    return head if changes == "" else f"{head}-dirty"


def _git(where: Path, *args: str) -> str | None:
    """Stripped stdout of ``git args`` in ``where``; None if git fails or times out."""
    try:
        out = subprocess.run(["git", *args], cwd=where, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def write_onnx(model: FocusResNet, path: Path, meta: ModelMetadata) -> None:
    """Write ``model`` as ONNX with ``meta`` embedded to ``path`` itself (not atomic).

    The core of :func:`export_onnx`, for callers that already write to a
    temporary file of their own (the export command checks it before the rename).
    """
    import onnx

    model = model.eval()
    ny, nx = meta.input_shape
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo, which
        # needs onnxscript (not installed); it is still the supported path here.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (torch.zeros(1, 1, ny, nx),),
            str(path),
            input_names=[meta.input_name],
            output_names=[meta.output_name],
            dynamic_axes={meta.input_name: {0: "batch"}, meta.output_name: {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    proto = onnx.load(str(path))
    for key, value in meta.to_props().items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "focusloop model-export"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def export_onnx(model: FocusResNet, out_path: str | os.PathLike[str], meta: ModelMetadata) -> Path:
    """Write ``model`` as ONNX with ``meta`` embedded; atomic (temp file then rename)."""
    dest = Path(out_path)
    if not dest.parent.is_dir():
        raise FileNotFoundError(f"output directory {dest.parent} does not exist")
    return write_atomic(dest, lambda tmp: write_onnx(model, tmp, meta))


def onnx_session(path: str | os.PathLike[str], threads: int = 1) -> ort.InferenceSession:
    """An onnxruntime CPU session (``threads`` intra-op threads, one inter-op).

    Made by :func:`service.estimator.make_session`, with the daemon's
    session options, so that the check and the timing run the model as the
    daemon does.
    """
    from service.estimator import make_session

    session: ort.InferenceSession = make_session(
        Path(path), intra_op_threads=threads, inter_op_threads=1
    )
    return session


def predict_onnx(
    session: ort.InferenceSession, windows: npt.NDArray[np.float32], batch: int = 256
) -> npt.NDArray[np.float64]:
    """Run the exported model over ``(n, 1, w, w)`` windows; ``(n, n_outputs)`` nm."""
    meta = read_metadata(session)
    out = []
    for i in range(0, windows.shape[0], batch):
        chunk = np.ascontiguousarray(windows[i : i + batch], dtype=np.float32)
        out.append(session.run(None, {meta.input_name: chunk})[0])
    return np.concatenate(out).astype(np.float64)


def check_export(
    model: FocusResNet,
    path: str | os.PathLike[str],
    windows: npt.NDArray[np.float32],
    *,
    reference: npt.NDArray[np.float64] | None = None,
    rtol: float = 1e-4,
) -> float:
    """Max relative difference between onnxruntime and torch on ``windows``.

    ``reference`` is torch's output on ``windows`` when the caller already has
    it (:func:`model_export.train.predict`, e.g. from scoring the test split);
    otherwise it is computed here. The difference is relative to the largest
    torch output (so that near-zero focus values do not blow it up). Raises
    :class:`ExportCheckError` above ``rtol``.
    """
    x = np.ascontiguousarray(windows, dtype=np.float32)
    ref = predict(model, x) if reference is None else np.asarray(reference, dtype=np.float64)
    got = predict_onnx(onnx_session(path), x)
    scale = max(float(np.max(np.abs(ref))), 1e-12)
    rel = float(np.max(np.abs(got - ref)) / scale)
    if not rel <= rtol:
        raise ExportCheckError(f"onnxruntime differs from torch by {rel:.2e} (relative) > {rtol}")
    return rel
