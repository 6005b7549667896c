"""Prometheus metrics of the daemon, on an injected ``CollectorRegistry``.

The per-frame hot path only increments counters. The end-to-end latency of
a micro-batch's frames goes into :class:`~service.histogram.BatchHistogram`
in one array operation; the inference latency and the batch size are
observed once per session call.
"""

from __future__ import annotations

from typing import Any, Final

from prometheus_client import CollectorRegistry, Counter, Enum, Gauge, Histogram, Info

from service.histogram import BatchHistogram
from service.protocol import GUARDS, LoopState

# millisecond-scale buckets: a batch of 32 windows runs in a few ms on 2 cores
_LATENCY_BUCKETS_S: Final = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
)


class Metrics:
    """All the daemon's metrics, registered on ``registry``."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.frames_received = Counter(
            "focusloop_frames_received", "Frame messages received", registry=registry
        )
        self.frames_rejected = Counter(
            "focusloop_frames_rejected",
            "Frames rejected, by reason",
            ["reason"],
            registry=registry,
        )
        self.frames_lost = Counter(
            "focusloop_frames_lost", "Frames lost (sequence gaps)", registry=registry
        )
        self.source_resets = Counter(
            "focusloop_source_resets", "Frame sequence went backwards", registry=registry
        )
        self.inference_latency = Histogram(
            "focusloop_inference_latency_seconds",
            "Duration of one batched inference call, s",
            buckets=_LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.batch_size = Histogram(
            "focusloop_batch_size",
            "Windows per inference call",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
            registry=registry,
        )
        self.end_to_end_latency = BatchHistogram(
            "focusloop_end_to_end_latency_seconds",
            "From frame receipt to publish of its estimate, s",
            buckets=_LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.estimate_nm = Gauge(
            "focusloop_estimate_nm", "Last guarded focus estimate, nm RMS", registry=registry
        )
        self.offset_nm = Gauge(
            "focusloop_offset_nm", "Accumulated focus offset, nm RMS", registry=registry
        )
        self.loop_state = Enum(
            "focusloop_loop_state",
            "Loop state",
            states=[str(s) for s in LoopState],
            registry=registry,
        )
        self.guard_actions = Counter(
            "focusloop_guard_actions", "Guard actions, by guard", ["guard"], registry=registry
        )
        self.model_info = Info("focusloop_model", "The loaded model", registry=registry)
        self.updates = Counter("focusloop_updates", "Loop updates published", registry=registry)
        # pre-create labelled series so dashboards see zeros instead of gaps
        for g in GUARDS:
            self.guard_actions.labels(guard=g)

    def set_model(self, **labels: Any) -> None:
        """Publish the model's identity as ``focusloop_model_info{...} 1``."""
        self.model_info.info({k: str(v) for k, v in labels.items()})
