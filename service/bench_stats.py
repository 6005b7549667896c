"""The benchmark's figures: rates, losses and latency quantiles of a run, and of rounds."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from service.bench_load import EstimateCollector


def quantiles_ms(values_s: npt.ArrayLike) -> dict[str, float | None]:
    """p50/p90/p99/max of durations given in s, reported in ms (None when empty)."""
    v = np.asarray(values_s, dtype=np.float64)
    if v.size == 0:
        return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "max_ms": None}
    p50, p90, p99 = np.percentile(v, [50, 90, 99]) * 1e3  # s -> ms for the report
    return {
        "p50_ms": float(p50),
        "p90_ms": float(p90),
        "p99_ms": float(p99),
        "max_ms": float(v.max() * 1e3),
    }


def summarise(
    *,
    seq0: int,
    send_s: npt.NDArray[np.float64],
    collector: EstimateCollector,
    late: int,
) -> dict[str, Any]:
    """Rates, losses and latencies of the measured frames ``seq0 .. seq0 + len(send_s) - 1``."""
    n = int(send_s.size)
    seqs = [s for s in range(seq0, seq0 + n) if s in collector.recv_s]
    recv = np.array([collector.recv_s[s] for s in seqs], dtype=np.float64)
    sent_at = np.array([send_s[s - seq0] for s in seqs], dtype=np.float64)
    daemon = np.array([collector.latency_s[s] for s in seqs], dtype=np.float64)
    reasons: dict[str, int] = {}
    for s in seqs:
        r = collector.reason[s]
        if r is not None:
            reasons[r] = reasons.get(r, 0) + 1
    span_pub = float(send_s[-1] - send_s[0]) if n > 1 else 0.0
    span_est = float(recv.max() - send_s[0]) if recv.size else 0.0
    return {
        "frames_published": n,
        "frames_estimated": len(seqs),
        "frames_lost": n - len(seqs),
        "frames_accepted": len(seqs) - sum(reasons.values()),
        "rejected_by_reason": reasons,
        "late_sends": late,
        "published_fps": (n - 1) / span_pub if span_pub > 0 else None,
        "estimated_fps": len(seqs) / span_est if span_est > 0 else None,
        "latency_daemon": quantiles_ms(daemon),
        "latency_send_to_receive": quantiles_ms(recv - sent_at),
    }


def round_summaries(
    results: Sequence[dict[str, Any]], raws: Sequence[dict[str, Any]]
) -> list[dict[str, Any]]:
    """One line per measured run: its rates, losses and ratio to the raw timings around it.

    ``raws`` has one more entry than ``results``: the raw onnxruntime timing
    before the first run, then one after each run. A run's ratio is its
    estimated frames/s over the mean batch throughput of the timings just
    before and just after it, so a drift of the machine's speed during a
    session affects both sides alike.
    """
    if len(raws) != len(results) + 1:
        raise ValueError(f"want {len(results) + 1} raw timings, got {len(raws)}")
    out = []
    for i, res in enumerate(results):
        before, after = raws[i]["batch_fps"], raws[i + 1]["batch_fps"]
        ref = 0.5 * (before + after)
        est = res["estimated_fps"]
        out.append(
            {
                "estimated_fps": est,
                "frames_lost": res["frames_lost"],
                "raw_batch_fps_before": before,
                "raw_batch_fps_after": after,
                "throughput_ratio": est / ref if est and ref > 0 else None,
                "latency_daemon_p99_ms": res["latency_daemon"]["p99_ms"],
            }
        )
    return out


def median_round(rounds: Sequence[dict[str, Any]]) -> int:
    """Index of the round whose throughput ratio is the median (the lower one if even)."""
    ratios = [r["throughput_ratio"] if r["throughput_ratio"] is not None else -1.0 for r in rounds]
    order = sorted(range(len(ratios)), key=ratios.__getitem__)
    return order[(len(order) - 1) // 2]
