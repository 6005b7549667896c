"""Prometheus metrics of the daemon, on an injected ``CollectorRegistry``.

The per-frame hot path only increments counters. The end-to-end latency of
a micro-batch's frames goes into :class:`~service.histogram.BatchHistogram`
in one array operation; the inference latency and the batch size are
observed once per session call.

Names follow the Prometheus conventions: counters end in ``_total`` (as
written here and as exposed), durations are in seconds (``_seconds``), and
focus values in nm RMS of optical path difference, Noll Z4 (``_nm``, the
project's unit at every boundary; docs/operations.md says so next to the
list of metrics).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final

from prometheus_client import CollectorRegistry, Counter, Enum, Gauge, Histogram, Info

from service.frames import CHECK_REASONS, DAEMON_REASONS
from service.histogram import BatchHistogram
from service.protocol import DECODE_REASONS, GUARDS, LoopState

if TYPE_CHECKING:
    from service.model_meta import ModelMetadata

# every label focusloop_frames_rejected_total can take (decode, checks, daemon)
REJECT_REASONS: Final = tuple(dict.fromkeys((*DECODE_REASONS, *CHECK_REASONS, *DAEMON_REASONS)))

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
            "focusloop_frames_received_total", "Frame messages received", registry=registry
        )
        self.frames_rejected = Counter(
            "focusloop_frames_rejected_total",
            "Frames rejected, by reason",
            ["reason"],
            registry=registry,
        )
        self.frames_lost = Counter(
            "focusloop_frames_lost_total", "Frames lost (sequence gaps)", registry=registry
        )
        self.source_resets = Counter(
            "focusloop_source_resets_total", "Frame sequence went backwards", registry=registry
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
            "focusloop_estimate_nm",
            "Last guarded focus estimate, nm RMS (NaN before the first)",
            registry=registry,
        )
        # 0 nm would read as a frame in perfect focus: no estimate yet is NaN
        self.estimate_nm.set(math.nan)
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
            "focusloop_guard_actions_total", "Guard actions, by guard", ["guard"], registry=registry
        )
        self.model_info = Info("focusloop_model", "The loaded model", registry=registry)
        self.updates = Counter(
            "focusloop_updates_total", "Loop updates published", registry=registry
        )
        self.backgrounds_refused = Counter(
            "focusloop_backgrounds_refused_total",
            "Background collections whose master was refused (the previous master stays)",
            registry=registry,
        )
        # pre-create labelled series so dashboards see zeros instead of gaps,
        # and increase() counts a reason's first rejection
        for g in GUARDS:
            self.guard_actions.labels(guard=g)
        for r in REJECT_REASONS:
            self.frames_rejected.labels(reason=r)

    def set_model(self, meta: ModelMetadata, *, model_id: str) -> None:
        """Publish the model's identity as ``focusloop_model_info{...} 1``.

        Labels: ``id`` (``model_id``, the sha256's first 12 hex digits),
        ``band``, ``pixscale_arcsec``, ``input_shape`` (``NYxNX``, px),
        ``valid_range_nm`` (``lo,hi``), ``name`` and ``scenario``.
        """
        self.model_info.info(
            {
                "id": model_id,
                "band": meta.band,
                "pixscale_arcsec": str(meta.pixscale_arcsec),
                "input_shape": f"{meta.input_shape[0]}x{meta.input_shape[1]}",
                "valid_range_nm": f"{meta.valid_range_nm[0]:g},{meta.valid_range_nm[1]:g}",
                "name": meta.name,
                "scenario": meta.scenario,
            }
        )
