"""Latency of an exported model in onnxruntime (the daemon's runtime).

The daemon's budget is 1000 frames/s on 2 cores with p99 <= 5 ms including
ZeroMQ and preprocessing, so the model itself must take <= 0.25 ms per
window at batch 1 on one thread. Medians of many runs are reported because
a shared CPU makes single timings noisy.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import onnxruntime as ort

# The model's share of the daemon's 5 ms p99 budget at 1000 frames/s on 2 cores:
# one window at batch 1 on one thread (the daemon's worst case, a lone frame).
BUDGET_S = 0.25e-3


@dataclass(frozen=True)
class Timing:
    """Median and 99th percentile latency of one batch, seconds."""

    batch: int
    threads: int
    median_s: float
    p99_s: float

    @property
    def per_window_s(self) -> float:
        """Median latency per window of the batch, seconds."""
        return self.median_s / self.batch


def time_onnx(
    model_path: str | os.PathLike[str],
    *,
    batches: Sequence[int] = (1, 8, 32),
    threads: Sequence[int] = (1, 2),
    runs: int = 500,
    seed: int = 0,
    session_factory: Callable[[int], ort.InferenceSession] | None = None,
) -> list[Timing]:
    """Time ``session.run`` for each (threads, batch) on random windows.

    ``session_factory(threads)`` makes each session (default:
    :func:`service.estimator.make_session` of ``model_path``, the daemon's
    session options, one inter-op thread); tests may pass their own.
    """
    from service.model_meta import read_metadata

    if session_factory is None:
        from service.estimator import make_session

        def session_factory(n: int) -> ort.InferenceSession:
            session: ort.InferenceSession = make_session(
                Path(model_path), intra_op_threads=n, inter_op_threads=1
            )
            return session

    rng = np.random.default_rng(seed)
    out: list[Timing] = []
    for n_threads in threads:
        sess = session_factory(n_threads)
        meta = read_metadata(sess)
        ny, nx = meta.input_shape
        for batch in batches:
            x = rng.gamma(1.0, 100.0, size=(batch, 1, ny, nx)).astype(np.float32)
            feed = {meta.input_name: x}
            for _ in range(20):  # warm-up: allocations, thread pool start
                sess.run(None, feed)
            samples = np.empty(runs)
            for i in range(runs):
                t0 = time.perf_counter()
                sess.run(None, feed)
                samples[i] = time.perf_counter() - t0
            out.append(
                Timing(
                    batch=batch,
                    threads=n_threads,
                    median_s=float(np.median(samples)),
                    p99_s=float(np.percentile(samples, 99)),
                )
            )
    return out


def over_budget(timings: Sequence[Timing], budget_s: float = BUDGET_S) -> str | None:
    """Say why a model is too slow for the daemon at 1000 frames/s, or None.

    Judged on the median of batch 1 on one thread, the case the budget is
    written for. A model over it still works, but at a full-rate camera the
    daemon's p99 latency can leave its 5 ms budget: a stride-1 stem (2.6
    times the default's cost) gave 20 ms (docs/results.md, "Width and stem").
    """
    lone = [t for t in timings if t.batch == 1 and t.threads == 1]
    if not lone or lone[0].median_s <= budget_s:
        return None
    return (
        f"batch 1 on one thread takes {lone[0].median_s * 1e3:.3f} ms, over the daemon's "
        f"{budget_s * 1e3:.2f} ms budget: at 1000 frames/s the daemon's p99 latency may "
        "exceed 5 ms (a slower camera may not mind; measure with focusloop bench "
        "--start-daemon --rate R --model M)"
    )
