"""Shared test fixtures: free loopback ports and a tiny ONNX focus model.

The tiny model has the real model's interface (input ``window`` of shape
``(batch, 1, w, w)`` float32, output ``focus_nm`` of shape ``(batch, 1)``,
valid focusloop metadata) but a graph simple enough that tests can predict
its output: ``focus_nm = scale_nm_per_adu * sum(window) + bias_nm``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from service.loopback import free_endpoint
from service.model_meta import ModelMetadata


@dataclass(frozen=True)
class TinyModel:
    """A written tiny model and the parameters that predict its output."""

    path: Path
    meta: ModelMetadata
    scale_nm_per_adu: float
    bias_nm: float

    def predict_nm(self, window_sum_adu: float) -> float:
        """The model's output for a window whose pixel sum is ``window_sum_adu``."""
        return self.scale_nm_per_adu * window_sum_adu + self.bias_nm


def write_tiny_model(
    path: Path,
    *,
    window_px: int = 16,
    scale_nm_per_adu: float = 0.01,
    bias_nm: float = 0.0,
    band: str = "K",
    pixscale_arcsec: float = 0.05,
    valid_range_nm: tuple[float, float] = (-600.0, 600.0),
    with_metadata: bool = True,
    recipe: dict[str, object] | None = None,
) -> TinyModel:
    """Build the tiny model with the ``onnx`` helper API and write it to ``path``."""
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    meta = ModelMetadata(
        name="tiny-test",
        band=band,
        pixscale_arcsec=pixscale_arcsec,
        input_shape=(window_px, window_px),
        scenario="test",
        valid_range_nm=valid_range_nm,
        recipe=dict(recipe or {}),
    )
    inits = [
        numpy_helper.from_array(np.array([1, 2, 3], dtype=np.int64), "axes"),
        numpy_helper.from_array(np.array([-1, 1], dtype=np.int64), "out_shape"),
        numpy_helper.from_array(np.array(scale_nm_per_adu, dtype=np.float32), "scale"),
        numpy_helper.from_array(np.array(bias_nm, dtype=np.float32), "bias"),
    ]
    nodes = [
        helper.make_node("ReduceSum", ["window", "axes"], ["total"], keepdims=1),
        helper.make_node("Reshape", ["total", "out_shape"], ["total2"]),
        helper.make_node("Mul", ["total2", "scale"], ["scaled"]),
        helper.make_node("Add", ["scaled", "bias"], ["focus_nm"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_focus",
        [
            helper.make_tensor_value_info(
                "window", TensorProto.FLOAT, ["batch", 1, window_px, window_px]
            )
        ],
        [helper.make_tensor_value_info("focus_nm", TensorProto.FLOAT, ["batch", 1])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if with_metadata:
        for k, v in meta.to_props().items():
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return TinyModel(path=path, meta=meta, scale_nm_per_adu=scale_nm_per_adu, bias_nm=bias_nm)


def pytest_configure(config: pytest.Config) -> None:
    """Telemetry off before the test modules import onnxruntime, as the CLIs do."""
    from service.clitools import quiet_onnxruntime

    quiet_onnxruntime()


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> TinyModel:
    """The default tiny model (16 px window, K band, 0.05 arcsec/px, 0.01 nm per ADU)."""
    return write_tiny_model(tmp_path_factory.mktemp("model") / "tiny.onnx")


@pytest.fixture()
def port_factory() -> Callable[[], str]:
    """Call it for a fresh ``tcp://127.0.0.1:PORT`` endpoint."""
    return free_endpoint


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The one line a command wrote to stderr (asserting it wrote exactly one)."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.fixture()
def in_process(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """sim-bench commands run their tasks in this process: no worker start-up, same results."""
    import sim_bench.execution as execution_mod

    real = execution_mod.execution_config

    def config(**kw: Any) -> execution_mod.ExecutionConfig:
        real(**kw)  # keep the --workers check
        return execution_mod.ExecutionConfig(workers=1, in_process=True)

    monkeypatch.setattr(execution_mod, "execution_config", config)
    yield
