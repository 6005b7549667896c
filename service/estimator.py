"""The focus estimator: the ONNX model in onnxruntime, run on micro-batches.

:func:`load_model` checks everything that can be wrong with the model file
before the daemon serves: missing or unreadable file, a sha256 that differs
from the configuration's pin, missing or invalid focusloop metadata, an input
or output the metadata does not name. Each is a :class:`ModelLoadError` with
one line, so ``serve``, ``check-config`` and ``estimate`` (which name the
model's source with ``key``) exit with code 2 and no traceback.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from service.clitools import error_line
from service.model_meta import (
    ModelMetadata,
    ModelMetadataError,
    model_id,
    read_metadata,
    sha256_file,
)


class ModelLoadError(ValueError):
    """The model cannot be used (one line, naming the file or the config key)."""


class Session(Protocol):
    """The part of ``onnxruntime.InferenceSession`` the estimator uses (fakes in tests)."""

    def run(self, output_names: list[str] | None, input_feed: dict[str, Any]) -> list[Any]: ...


@dataclass(frozen=True)
class LoadedModel:
    """A loaded, verified model: its session, metadata, sha256 and file."""

    session: Session
    meta: ModelMetadata
    sha256: str
    path: Path

    @property
    def id(self) -> str:
        """Protocol model identifier: first 12 hex digits of the sha256."""
        return model_id(self.sha256)


def make_session(path: Path, *, intra_op_threads: int, inter_op_threads: int) -> Any:
    """An onnxruntime CPU session of ``path`` with the daemon's session options.

    All graph optimisations, sequential execution, the given thread pools (0:
    onnxruntime's default) and errors only in onnxruntime's log. The one place
    sessions are made, so the benchmark's raw timing runs the model as the
    daemon does. onnxruntime's own exceptions pass through.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = intra_op_threads
    opts.inter_op_num_threads = inter_op_threads
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3  # errors only: onnxruntime warnings are not ours to show
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def load_model(
    path: Path,
    *,
    sha256_pin: str | None,
    intra_op_threads: int,
    inter_op_threads: int,
    key: str = "model.path",
) -> LoadedModel:
    """Load and verify the model file.

    Parameters
    ----------
    path
        ONNX file (config ``model.path``).
    sha256_pin
        Expected sha256 (config ``model.sha256``) or None.
    intra_op_threads, inter_op_threads
        onnxruntime thread pools (0: onnxruntime's default).
    key
        What the error messages name as the model's source: the config key,
        or a command-line flag (``focusloop estimate --model``).
    """
    if not path.is_file():
        raise ModelLoadError(f"{key}: {path} does not exist")
    try:
        digest = sha256_file(path)
    except OSError as exc:
        raise ModelLoadError(f"{key}: {path}: cannot read ({exc.strerror})") from None
    if sha256_pin is not None and digest != sha256_pin:
        raise ModelLoadError(
            f"model.sha256: {path.name} has sha256 {digest[:12]}..., the config pins "
            f"{sha256_pin[:12]}..."
        )
    try:
        session = make_session(
            path, intra_op_threads=intra_op_threads, inter_op_threads=inter_op_threads
        )
    except Exception as exc:  # onnxruntime raises its own unrelated exception types
        raise ModelLoadError(
            f"{key}: {path.name} is not a loadable ONNX model ({error_line(exc)})"
        ) from None
    try:
        meta = read_metadata(session, where=f"{key}: {path.name}")
    except ModelMetadataError as exc:
        raise ModelLoadError(str(exc)) from None
    inputs = {i.name: i for i in session.get_inputs()}
    if meta.input_name not in inputs:
        raise ModelLoadError(
            f"{key}: {path.name} has no input {meta.input_name!r} (has {sorted(inputs)})"
        )
    shape = list(inputs[meta.input_name].shape)
    want = [1, meta.input_shape[0], meta.input_shape[1]]
    if len(shape) != 4 or any(
        isinstance(s, int) and s != w for s, w in zip(shape[1:], want, strict=True)
    ):
        raise ModelLoadError(
            f"{key}: {path.name} input shape {shape} does not take (batch, {want[0]}, "
            f"{want[1]}, {want[2]}) windows"
        )
    if meta.input_shape[0] != meta.input_shape[1]:
        raise ModelLoadError(f"{key}: {path.name} window {meta.input_shape} is not square")
    outputs = [o.name for o in session.get_outputs()]
    if meta.output_name not in outputs:
        raise ModelLoadError(
            f"{key}: {path.name} has no output {meta.output_name!r} (has {outputs})"
        )
    return LoadedModel(session=session, meta=meta, sha256=digest, path=path)


class Estimator:
    """Runs batches of windows through the session; column 0 is focus, nm RMS.

    Parameters
    ----------
    session
        ``onnxruntime.InferenceSession`` or a fake with ``run``.
    meta
        The model's metadata (input and output names, window size).
    """

    def __init__(self, session: Session, meta: ModelMetadata) -> None:
        self._session = session
        self._input = meta.input_name
        self._output = meta.output_name
        self.window_px = meta.window_px

    def estimate(self, windows: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """Focus of each window, nm RMS.

        Parameters
        ----------
        windows
            ``(n, 1, w, w)`` float32 background-subtracted windows, ADU.
        """
        (out,) = self._session.run([self._output], {self._input: windows})
        arr = np.asarray(out, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] != windows.shape[0]:
            raise ValueError(f"model output has shape {arr.shape}, want ({windows.shape[0]}, n)")
        return arr[:, 0]

    def warm_up(self, runs: int, max_batch: int, *, key: str = "model.path") -> None:
        """Run the model a few times so the first real frame does not pay for allocation.

        Alternates batch sizes 1 and ``max_batch``: both paths are exercised.
        Raises ``ModelLoadError`` (naming ``key``, as :func:`load_model`) if the
        model does not run.
        """
        w = self.window_px
        rng = np.random.default_rng(0)  # fixed: warm-up input content is irrelevant
        for i in range(runs):
            n = 1 if i % 2 == 0 else max_batch
            x = rng.random((n, 1, w, w), dtype=np.float32) * 100.0
            try:
                out = self.estimate(x)
            except Exception as exc:
                raise ModelLoadError(f"{key}: the model does not run ({exc})") from None
            if not np.isfinite(out).all():
                raise ModelLoadError(f"{key}: the model returns non-finite values on test input")
