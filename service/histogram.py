"""A Prometheus histogram observed a batch at a time, for the per-frame hot path.

``prometheus_client.Histogram.observe`` takes a lock and walks the bucket
bounds in Python for every value: a few microseconds per frame. The daemon
has a whole micro-batch of end-to-end latencies at once, so
:class:`BatchHistogram` bins them with one ``numpy.searchsorted`` and adds
the counts under one lock. It is exported as an ordinary histogram
(``_bucket{le=...}``, ``_count``, ``_sum``) by the registry it is
registered on.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Iterator, Sequence

import numpy as np
import numpy.typing as npt
from prometheus_client import CollectorRegistry
from prometheus_client.core import HistogramMetricFamily, Metric
from prometheus_client.utils import floatToGoString


class BatchHistogram:
    """A cumulative histogram with fixed upper bounds, fed with arrays.

    Parameters
    ----------
    name
        Metric name, without the ``_bucket``/``_count``/``_sum`` suffixes.
    documentation
        Help text.
    buckets
        Increasing finite upper bounds (``le``), in the metric's unit; ``+Inf``
        is added.
    registry
        Registry to register on (injected).
    """

    def __init__(
        self,
        name: str,
        documentation: str,
        *,
        buckets: Sequence[float],
        registry: CollectorRegistry,
    ) -> None:
        bounds = [float(b) for b in buckets]
        if not bounds or any(not math.isfinite(b) for b in bounds):
            raise ValueError("buckets must be finite upper bounds (+Inf is added)")
        if any(b1 <= b0 for b0, b1 in itertools.pairwise(bounds)):
            raise ValueError(f"buckets must increase, got {bounds}")
        self.name = name
        self.documentation = documentation
        self._upper = np.array([*bounds, math.inf])
        self._labels = [floatToGoString(b) for b in self._upper]
        self._counts = np.zeros(len(self._upper), dtype=np.int64)
        self._sum = 0.0
        self._lock = threading.Lock()
        registry.register(self)

    def observe_many(self, values: npt.ArrayLike) -> None:
        """Add every value of ``values`` (NaN is ignored, as it fits no bucket)."""
        v = np.asarray(values, dtype=np.float64).ravel()
        v = v[~np.isnan(v)]
        if v.size == 0:
            return
        # bucket i holds values in (upper[i-1], upper[i]]: Prometheus's le is inclusive
        counts = np.bincount(
            np.searchsorted(self._upper, v, side="left"), minlength=len(self._upper)
        )
        total = float(v.sum())
        with self._lock:
            self._counts += counts
            self._sum += total

    def snapshot(self) -> tuple[list[int], float]:
        """Cumulative counts per bucket (``+Inf`` last) and the sum."""
        with self._lock:
            counts, total = self._counts.copy(), self._sum
        return np.cumsum(counts).tolist(), total

    def collect(self) -> Iterator[Metric]:
        """The registry's view: one histogram family."""
        cum, total = self.snapshot()
        yield HistogramMetricFamily(
            self.name,
            self.documentation,
            buckets=list(zip(self._labels, cum, strict=True)),
            sum_value=total,
        )

    def describe(self) -> Iterator[Metric]:
        """The family without samples, so the registry can check names at registration."""
        yield HistogramMetricFamily(self.name, self.documentation)
