"""Plans of simulated runs: the error for bad arguments, task seeds, batch sizes.

The seed of task ``i`` is derived from ``(seed, i)`` alone, so a data set or
ramp is bit-identical whatever the number of workers or the order they
finish in.
"""

from __future__ import annotations

import numpy as np


class DatasetError(ValueError):
    """Bad arguments or an unusable output directory; the message is one line."""


def derive_seed(seed: int, *path: int) -> int:
    """A 32-bit seed for the task at ``path`` of a run seeded with ``seed``.

    ``numpy.random.SeedSequence`` spawn keys give statistically independent
    streams for different paths, and the value depends on nothing else (not
    on worker count or completion order), which makes runs reproducible.
    """
    if seed < 0 or any(p < 0 for p in path):
        raise DatasetError(f"seed and task indices must be >= 0, got {seed}, {path}")
    state = np.random.SeedSequence(entropy=seed, spawn_key=tuple(path)).generate_state(1)
    return int(state[0])


def batch_sizes(n_exposures: int, exposures_per_batch: int) -> list[int]:
    """Exposures in each batch: full batches, then a shorter last one if needed."""
    if n_exposures < 1:
        raise DatasetError(f"--exposures must be >= 1, got {n_exposures}")
    if exposures_per_batch < 1:
        raise DatasetError(f"exposures per batch must be >= 1, got {exposures_per_batch}")
    full, rest = divmod(n_exposures, exposures_per_batch)
    return [exposures_per_batch] * full + ([rest] if rest else [])
