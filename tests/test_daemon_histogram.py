"""BatchHistogram: the same exposition as prometheus_client's Histogram."""

from __future__ import annotations

import numpy as np
import pytest
from prometheus_client import CollectorRegistry, Histogram

from service.histogram import BatchHistogram

BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01)


def _samples(reg: CollectorRegistry, name: str) -> dict[tuple[str, str], float]:
    out = {}
    for fam in reg.collect():
        for s in fam.samples:
            if s.name.startswith(name) and not s.name.endswith("_created"):
                out[(s.name, s.labels.get("le", ""))] = s.value
    return out


def test_batches_give_what_per_value_observation_gives() -> None:
    rng = np.random.default_rng(5)
    values = np.concatenate([rng.exponential(0.002, 500), BUCKETS, [0.0, 1.0]])  # edges too
    ref_reg, new_reg = CollectorRegistry(), CollectorRegistry()
    ref = Histogram("lat_seconds", "d", buckets=BUCKETS, registry=ref_reg)
    new = BatchHistogram("lat_seconds", "d", buckets=BUCKETS, registry=new_reg)
    for v in values:
        ref.observe(float(v))
    for chunk in np.array_split(values, 17):
        new.observe_many(chunk)
    a, b = _samples(ref_reg, "lat_seconds"), _samples(new_reg, "lat_seconds")
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == pytest.approx(b[k], rel=1e-12), k
    cum, _ = new.snapshot()
    assert cum[-1] == len(values)  # +Inf holds every value


def test_nan_and_empty_batches_change_nothing_and_bad_buckets_are_refused() -> None:
    reg = CollectorRegistry()
    h = BatchHistogram("x_seconds", "d", buckets=(1.0, 2.0), registry=reg)
    h.observe_many([])
    h.observe_many([float("nan")])
    h.observe_many([1.5])
    assert h.snapshot() == ([0, 1, 1], 1.5)
    h.observe_many([1.0, 2.0])  # a value on a bound counts in that bucket (le is inclusive)
    assert h.snapshot() == ([1, 3, 3], 4.5)
    with pytest.raises(ValueError, match="increase"):
        BatchHistogram("y", "d", buckets=(2.0, 1.0), registry=CollectorRegistry())
    with pytest.raises(ValueError, match="finite"):
        BatchHistogram("z", "d", buckets=(1.0, float("inf")), registry=CollectorRegistry())
