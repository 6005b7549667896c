"""``focusloop``: the sodium-focus loop daemon, its control client and tools."""

from __future__ import annotations

from collections.abc import Sequence

from service.clitools import run_cli

COMMANDS = (
    # the daemon and its configuration (issue 4)
    "service.commands.serve",
    "service.commands.check_config",
    "service.commands.control",
    "service.commands.bench",
    # bench tools (issue 5)
    "service.commands.record",
    "service.commands.estimate",
    "service.commands.watch",
)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``focusloop``."""
    return run_cli("focusloop", __doc__ or "", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
