"""Mutation probe (session 6): the model-info labels of a non-square window keep (ny, nx)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, generate_latest

from service.metrics import Metrics
from service.model_meta import ModelMetadata


def test_the_input_shape_label_is_ny_by_nx() -> None:
    reg = CollectorRegistry()
    Metrics(reg).set_model(
        ModelMetadata(
            name="m", band="H", pixscale_arcsec=0.05, input_shape=(32, 16), scenario="S1",
            valid_range_nm=(-1000.0, 1000.0), git_revision="x", recipe={},
        ),
        model_id="abc",
    )  # fmt: skip
    assert 'input_shape="32x16"' in generate_latest(reg).decode()
