"""Inference in a worker thread, so a batch runs while the next one is decoded.

onnxruntime releases the GIL while a session runs. With the model in one
worker thread, the daemon's main thread decodes, checks and cuts the windows
of batch k+1 and publishes the estimates of batch k-1 while batch k is in the
network: on a 2-core machine the Python work per frame then overlaps the
inference instead of adding to it. One worker keeps the batches in order.
The session keeps its own thread settings (``model.intra_op_threads``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

EstimateFn = Callable[[npt.NDArray[np.float32]], npt.NDArray[np.float64]]


@dataclass(frozen=True, slots=True)
class Inference:
    """One finished session call.

    Attributes
    ----------
    raw_nm
        Unguarded focus of each window, nm RMS.
    duration_s
        Time the session call took, s.
    """

    raw_nm: npt.NDArray[np.float64]
    duration_s: float


def run_timed(
    estimate: EstimateFn,
    windows: npt.NDArray[np.float32],
    clock: Callable[[], float] = time.perf_counter,
) -> Inference:
    """Run ``estimate`` on ``windows`` (``(n, 1, w, w)``) and time it."""
    t0 = clock()
    raw = estimate(windows)
    return Inference(raw_nm=raw, duration_s=clock() - t0)


class InferenceWorker:
    """One thread that runs ``estimate`` on submitted window stacks, in order.

    Parameters
    ----------
    estimate
        Windows ``(n, 1, w, w)`` float32 -> focus ``(n,)`` nm RMS
        (:meth:`service.estimator.Estimator.estimate`).
    """

    def __init__(self, estimate: EstimateFn) -> None:
        self._estimate = estimate
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference")

    def submit(self, windows: npt.NDArray[np.float32]) -> Future[Inference]:
        """Start a session call; the future raises what the model raised."""
        return self._pool.submit(run_timed, self._estimate, windows)

    def close(self) -> None:
        """Finish what was submitted and stop the thread."""
        self._pool.shutdown(wait=True)
