"""The live bench's control endpoint default, defined once.

The daemon's endpoints are :mod:`service.protocol`'s; this one belongs to
the simulated bench (``sim-bench serve``'s REP socket, docs/bench.md). Its
own small module, so that ``serve``'s ``--help`` reads it without importing
zmq and the simulator.
"""

from __future__ import annotations

from typing import Final

DEFAULT_BENCH_CONTROL_ENDPOINT: Final = "tcp://127.0.0.1:5558"
