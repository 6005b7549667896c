"""Fakes for the bench tools' tests: an exactly decodable star and its oracle ONNX model.

``OracleStream`` renders frames whose model window encodes the focus linearly
in one pixel, and ``write_oracle_model`` writes an ONNX graph (Flatten,
MatMul, Add) that reads it back. Together they let the live bench, the
daemon, record/replay and offline estimation be tested end to end, through
the real preprocessing (background subtraction, star finding, window cut),
without the trained ResNet. The tests at the bottom check the fakes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.loopback import free_port
from service.model_meta import ModelMetadata
from service.window import master_background, preprocess_batch

FRAME_PX = 32
WINDOW_PX = 16
BIAS_ADU = 1000.0
PEAK_ADU = 20_000.0
CODE_ZERO_ADU = 5_000.0
ADU_PER_NM = 2.0
CODE_DX = 5  # the coding pixel, right of the star's centre, outside the centroid box
PIXSCALE_ARCSEC = 0.0467
BAND = "H"


class OracleStream:
    """An ``ExposureStream`` stand-in: a point star plus one pixel that carries the focus.

    Parameters
    ----------
    rng
        Noise generator.
    noise_adu
        Gaussian read noise of every pixel, ADU (sets the oracle's per-frame
        error: ``noise_adu / ADU_PER_NM`` nm).
    """

    band = BAND
    pixscale_arcsec = PIXSCALE_ARCSEC
    exptime_s = 0.01
    frame_shape = (FRAME_PX, FRAME_PX)

    def __init__(self, rng: np.random.Generator, noise_adu: float = 4.0) -> None:
        self._rng = rng
        self._noise = noise_adu
        self.focus_history: list[float] = []

    def background(self) -> npt.NDArray[np.uint16]:
        img = BIAS_ADU + self._noise * self._rng.standard_normal(self.frame_shape)
        return np.clip(np.rint(img), 0, 65535).astype(np.uint16)

    def next_exposure(self, focus_nm: float) -> tuple[npt.NDArray[np.uint16], dict[str, Any]]:
        self.focus_history.append(focus_nm)
        img = BIAS_ADU + self._noise * self._rng.standard_normal(self.frame_shape)
        c = FRAME_PX // 2
        img[c, c] += PEAK_ADU
        img[c, c + CODE_DX] += CODE_ZERO_ADU + ADU_PER_NM * focus_nm
        return np.clip(np.rint(img), 0, 65535).astype(np.uint16), {"focus_nm": focus_nm}


def oracle_metadata(valid_range_nm: tuple[float, float] = (-1100.0, 1100.0)) -> ModelMetadata:
    """Metadata of the oracle model."""
    return ModelMetadata(
        name="oracle-test",
        band=BAND,
        pixscale_arcsec=PIXSCALE_ARCSEC,
        input_shape=(WINDOW_PX, WINDOW_PX),
        scenario="test",
        valid_range_nm=valid_range_nm,
    )


def write_oracle_model(path: Path, valid_range_nm: tuple[float, float] = (-1100.0, 1100.0)) -> Path:
    """Write the ONNX graph that decodes :class:`OracleStream`'s coding pixel."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    meta = oracle_metadata(valid_range_nm)
    w = np.zeros((WINDOW_PX * WINDOW_PX, 1), dtype=np.float32)
    c = WINDOW_PX // 2
    w[c * WINDOW_PX + c + CODE_DX, 0] = 1.0 / ADU_PER_NM
    b = np.array([-CODE_ZERO_ADU / ADU_PER_NM], dtype=np.float32)
    graph = helper.make_graph(
        [
            helper.make_node("Flatten", ["window"], ["flat"], axis=1),
            helper.make_node("MatMul", ["flat", "w"], ["mm"]),
            helper.make_node("Add", ["mm", "b"], ["focus_nm"]),
        ],
        "oracle",
        [helper.make_tensor_value_info("window", TensorProto.FLOAT, ["batch", 1, c * 2, c * 2])],
        [helper.make_tensor_value_info("focus_nm", TensorProto.FLOAT, ["batch", 1])],
        initializer=[numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in meta.to_props().items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    return path


def loopback() -> str:
    """A fresh ``tcp://127.0.0.1:PORT`` endpoint."""
    return f"tcp://127.0.0.1:{free_port()}"


# ----------------------------------------------------------------------- tests of the fakes


def test_oracle_model_reads_focus_through_the_shared_preprocessing(tmp_path: Path) -> None:
    import onnxruntime as ort

    rng = np.random.default_rng(1)
    stream = OracleStream(rng, noise_adu=0.0)
    truth = np.array([-900.0, -250.0, 0.0, 333.0, 1000.0])
    frames = np.stack([stream.next_exposure(float(f))[0] for f in truth])
    bg = master_background(np.stack([stream.background() for _ in range(5)]))
    windows = preprocess_batch(frames, window_px=WINDOW_PX, background=bg)
    sess = ort.InferenceSession(str(write_oracle_model(tmp_path / "o.onnx")))
    out = sess.run(None, {"window": windows})[0][:, 0]
    np.testing.assert_allclose(out, truth, atol=0.5)


def test_oracle_model_noise_scales_with_read_noise(tmp_path: Path) -> None:
    import onnxruntime as ort

    stream = OracleStream(np.random.default_rng(2), noise_adu=20.0)
    frames = np.stack([stream.next_exposure(100.0)[0] for _ in range(200)])
    bg = master_background(np.stack([stream.background() for _ in range(50)]))
    windows = preprocess_batch(frames, window_px=WINDOW_PX, background=bg)
    sess = ort.InferenceSession(str(write_oracle_model(tmp_path / "o.onnx")))
    out = sess.run(None, {"window": windows})[0][:, 0]
    # per-frame error is noise / (ADU per nm) = 10 nm; the mean is unbiased
    assert 7.0 < out.std() < 13.0
    assert abs(out.mean() - 100.0) < 3.0
