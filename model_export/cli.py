"""``model-export``: train, evaluate and export the ResNet18 focus estimator."""

from __future__ import annotations

from collections.abc import Sequence

from service.clitools import run_cli

COMMANDS = (
    "model_export.commands.train",
    "model_export.commands.evaluate",
    "model_export.commands.compare",
    "model_export.commands.export",
    "model_export.commands.valid_ramp",
    "model_export.commands.kdata",
    "model_export.commands.info",
)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``model-export``."""
    return run_cli("model-export", __doc__ or "", COMMANDS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
