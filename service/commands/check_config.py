"""``focusloop check-config FILE``: validate a configuration without serving.

Checks the file and the environment overrides, that the state file's location
can be written, that the model loads, runs, has valid metadata and matches its
sha256 pin, and that the background and mask files (if any) are usable;
prints a summary. Exit 0 if all is well, 2 with one line on stderr otherwise.
A state file that exists but cannot be restored is a warning on stderr (exit
0): ``serve`` sets it aside and starts from offset 0. So are the settings of
:func:`service.config.config_warnings` (an ``accept_bands`` without the
model's band, a bind beyond loopback), which ``serve`` logs.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``check-config``."""
    p = subparsers.add_parser(
        "check-config",
        help="validate a daemon configuration file and its model",
        description="Validate a daemon configuration (file plus FOCUSLOOP_ environment "
        "overrides), load and verify its model, and print a summary.",
    )
    p.add_argument("config", type=Path, help="TOML configuration file")
    p.add_argument("--json", action="store_true", help="print the resolved configuration as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    import sys

    from service.clitools import UserError
    from service.config import ConfigError, config_warnings, load_config
    from service.daemon import DaemonStartError
    from service.startup import check_state_path, load_background, load_checked_model

    try:
        cfg = load_config(args.config)
        check_state_path(cfg.state.path)
        model, _ = load_checked_model(cfg)
        bg = load_background(cfg)
    except (ConfigError, DaemonStartError) as exc:
        raise UserError(str(exc)) from None
    state_note = _state_file_warning(cfg.state.path)
    for warning in config_warnings(
        cfg, model_band=model.meta.band, valid_range_nm=model.meta.valid_range_nm
    ):
        print(f"focusloop: warning: {warning}", file=sys.stderr)
    if args.json:
        out = cfg.model_dump(mode="json")
        out["model"]["id"] = model.id
        out["model"]["sha256_actual"] = model.sha256
        print(json.dumps(out, indent=2))
        return 0
    meta = model.meta
    bands = ",".join(cfg.model.accept_bands or (meta.band,))
    lc = cfg.loop
    lines = [
        f"config      {args.config}: OK",
        f"model       {model.path} id {model.id} ({meta.name}, {meta.scenario})"
        + ("  sha256 pin matches" if cfg.model.sha256 else "  (no sha256 pin)"),
        f"model io    band {meta.band} pixscale {meta.pixscale_arcsec:g} arcsec/px "
        f"window {meta.input_shape[0]}x{meta.input_shape[1]} valid range "
        f"{meta.valid_range_nm[0]:g}..{meta.valid_range_nm[1]:g} nm"
        # export records whether it measured the range on a ramp or was given it
        + (
            "  (given at export, not measured)"
            if meta.recipe.get("valid_range_source") == "given"
            else ""
        ),
        f"accept      bands {bands}, "
        + (
            "other pixel scales and bands resampled to the model's, "
            if cfg.model.resample
            else f"pixscale +-{cfg.model.pixscale_rtol:.0%}, "
        )
        + f"saturation {cfg.checks.saturation_adu:g} ADU, "
        f"min flux {cfg.checks.min_flux_adu:g} ADU",
        f"loop        gain {lc.gain:g}, {lc.frames_per_update} frames/update, step limit "
        f"{lc.step_limit_nm:g} nm, offset limit {lc.offset_limit_nm:g} nm, "
        f"start {lc.initial_state}",
        f"frames      connect {cfg.endpoints.frames}",
        f"publish     bind {cfg.endpoints.publish}",
        f"control     bind {cfg.endpoints.control}",
        "metrics     "
        + (
            f"http://{cfg.metrics.host}:{cfg.metrics.port}/metrics"
            if cfg.metrics.enabled
            else "off"
        ),
        "background  "
        + (
            f"{cfg.background.file} ({'x'.join(map(str, bg.background.shape))})"
            if bg.background is not None and cfg.background.file is not None
            else "none at start (subtract the border median until 'background')"
        )
        + (f", mask {cfg.background.bad_pixel_mask}" if bg.mask is not None else ""),
        f"state       {cfg.state.path or 'not persisted'}"
        + (" (unusable: set aside at start)" if state_note is not None else ""),
    ]
    print("\n".join(lines))
    return 0


def _state_file_warning(path: Path | None) -> str | None:
    """Warn (stderr, one line) about a state file ``serve`` would set aside; its text or None."""
    import sys

    from service.state import StateFileError, load_state

    if path is None:
        return None
    try:
        load_state(path)
    except StateFileError as exc:
        note = (
            f"state.path: {exc}; serve will set it aside as {path.name}.bad-<UTC time> "
            "and start at offset 0"
        )
        print(f"focusloop: warning: {note}", file=sys.stderr)
        return note
    return None
