"""``sim-bench``: the simulated Keck I AO bench and TRICK camera."""

from __future__ import annotations

from collections.abc import Sequence

from service.clitools import run_cli
from sim_bench.interrupts import sigterm_as_interrupt

COMMANDS = (
    "sim_bench.commands.generate",
    "sim_bench.commands.ramp",
    "sim_bench.commands.bench",
    "sim_bench.commands.serve",
    "sim_bench.commands.replay",
    "sim_bench.commands.bound",
)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sim-bench``; SIGTERM stops a run as Ctrl-C does (no orphaned workers)."""
    with sigterm_as_interrupt():
        return run_cli("sim-bench", __doc__ or "", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
