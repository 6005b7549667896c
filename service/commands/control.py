"""``focusloop status|open|close|hold|reset|set|background``: the control client.

Each subcommand sends one request to the daemon's control socket and prints
the reply, readable by default or as JSON with ``--json``. A daemon that does
not answer in time is a one-line error with exit code 2; a reply with
``ok: false`` prints the daemon's error and exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Final

from service.clitools import UserError, validation_message
from service.control_protocol import ControlRequest
from service.protocol import DEFAULT_CONTROL_ENDPOINT

EXIT_REFUSED: Final = 1

_HELP: Final = {
    "status": "show the loop state, offset, gain, counters, uptime and model",
    "open": "keep estimating but stop correcting (state open)",
    "close": "start correcting (state closed)",
    "hold": "freeze the offset (state hold)",
    "reset": "set the accumulated offset back to 0",
    "set": "change the loop gain and/or frames per update",
    "background": "build a new master background from the next N background frames",
}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--endpoint",
        default=DEFAULT_CONTROL_ENDPOINT,
        help=f"daemon control endpoint (default {DEFAULT_CONTROL_ENDPOINT})",
    )
    p.add_argument(
        "--timeout-s", type=float, default=2.0, help="seconds to wait for a reply (default 2)"
    )
    p.add_argument("--json", action="store_true", help="print the reply as JSON")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the control subcommands."""
    for name, text in _HELP.items():
        p = subparsers.add_parser(name, help=text, description=text)
        _common(p)
        if name == "set":
            p.add_argument("--gain", type=float, help="integrator gain, 0 < G <= 1")
            p.add_argument(
                "--frames-per-update", type=int, help="accepted frames per loop update, N >= 1"
            )
        if name == "background":
            p.add_argument(
                "--frames", type=int, required=True, help="background frames to average, N >= 1"
            )
        p.set_defaults(func=_run, control_cmd=name)


def build_request(args: argparse.Namespace) -> ControlRequest:
    """The :class:`~service.control_protocol.ControlRequest` for parsed arguments.

    The protocol's own ranges (:data:`~service.control_protocol.GAIN_MIN` ...) are
    checked here so that a typo is a usage error (exit 2), naming the flag,
    rather than a round trip to the daemon.
    """
    from service.control_protocol import GAIN_MAX, GAIN_MIN, MIN_FRAMES_PER_UPDATE, Command

    cmd = Command(args.control_cmd)
    if cmd is Command.SET:
        if args.gain is None and args.frames_per_update is None:
            raise UserError("set needs --gain and/or --frames-per-update")
        if args.gain is not None and not GAIN_MIN < args.gain <= GAIN_MAX:
            raise UserError(
                f"--gain must satisfy {GAIN_MIN:g} < G <= {GAIN_MAX:g}, got {args.gain:g}"
            )
        fpu = args.frames_per_update
        if fpu is not None and fpu < MIN_FRAMES_PER_UPDATE:
            raise UserError(f"--frames-per-update must be >= {MIN_FRAMES_PER_UPDATE}, got {fpu}")
        return ControlRequest(cmd=cmd, gain=args.gain, frames_per_update=args.frames_per_update)
    if cmd is Command.BACKGROUND:
        if args.frames < 1:
            raise UserError(f"--frames must be >= 1, got {args.frames}")
        return ControlRequest(cmd=cmd, frames=args.frames)
    return ControlRequest(cmd=cmd)


def _run(args: argparse.Namespace) -> int:
    import zmq
    from pydantic import ValidationError

    from service.client import ControlClient, ControlClientConfig, ControlTimeoutError
    from service.control_protocol import encode_request
    from service.protocol import ProtocolError

    if not args.timeout_s > 0:
        raise UserError(f"--timeout-s must be > 0, got {args.timeout_s:g}")
    req = build_request(args)
    try:
        encode_request(req)  # what the client would refuse to send, refused here as input
    except ProtocolError as exc:
        raise UserError(f"not sent: {exc.detail}") from None
    try:
        cfg = ControlClientConfig(endpoint=args.endpoint, timeout_s=args.timeout_s)
    except ValidationError as exc:
        raise UserError(validation_message(exc, {})) from None
    try:
        with ControlClient(cfg) as client:
            reply = client.request(req, check=False)
    except ControlTimeoutError as exc:
        raise UserError(str(exc)) from None
    except ProtocolError as exc:
        raise UserError(f"bad reply from the daemon at {args.endpoint}: {exc}") from None
    except zmq.ZMQError as exc:  # e.g. a malformed endpoint
        raise UserError(f"--endpoint {args.endpoint!r}: {exc}") from None
    if args.json:
        print(json.dumps(reply, indent=2, sort_keys=True, default=str))
    elif reply["ok"]:
        print(format_status(reply) if args.control_cmd == "status" else format_ack(req, reply))
    if not reply["ok"]:
        print(f"focusloop: daemon refused {args.control_cmd}: {reply['error']}", file=sys.stderr)
        return EXIT_REFUSED
    return 0


def _fmt_duration(seconds: float) -> str:
    s = int(seconds)
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return (f"{d}d " if d else "") + f"{h:02d}:{m:02d}:{s:02d}"


def _num(reply: dict[str, Any], key: str, fmt: str, unit: str = "") -> str:
    value = reply.get(key)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return f"{value:{fmt}}{unit}"
    return "?" if value is None else str(value)


def _reasons(reply: dict[str, Any]) -> str:
    """``  (pixscale 49, low_flux 2)``: the rejections by reason, if the daemon gave them."""
    by = reply.get("rejected_by_reason")
    if not isinstance(by, dict) or not by:
        return ""
    return "  (" + ", ".join(f"{k} {v}" for k, v in by.items()) + ")"


def format_status(reply: dict[str, Any]) -> str:
    """Readable multi-line rendering of a ``status`` reply."""
    from service.client import background_summary

    model = reply.get("model") if isinstance(reply.get("model"), dict) else {}
    assert isinstance(model, dict)
    vr = model.get("valid_range_nm")
    valid = (
        f"{vr[0]:+.0f} .. {vr[1]:+.0f} nm" if isinstance(vr, list | tuple) and len(vr) == 2 else "?"
    )
    shape = model.get("input_shape")
    shape_s = "x".join(str(s) for s in shape) if isinstance(shape, list | tuple) else "?"
    uptime = reply.get("uptime_s")
    hold = reply.get("hold_cause")
    lines = [
        f"state              {reply.get('state', '?')}"
        + (f" (automatic: {hold})" if isinstance(hold, str) else ""),
        f"offset             {_num(reply, 'offset_nm', '+.1f', ' nm RMS')}",
        f"gain               {_num(reply, 'gain', 'g')}",
        f"frames per update  {_num(reply, 'frames_per_update', 'd')}",
        f"frames received    {_num(reply, 'frames_received', 'd')}",
        f"frames rejected    {_num(reply, 'frames_rejected', 'd')}{_reasons(reply)}",
        f"background         {background_summary(reply)}",
        "uptime             "
        + (_fmt_duration(float(uptime)) if isinstance(uptime, int | float) else "?"),
        f"model              {model.get('id', '?')}  band {model.get('band', '?')}  "
        f"pixscale {_num(model, 'pixscale', '.4g')} arcsec/px  window {shape_s} px",
        f"valid range        {valid}",
    ]
    return "\n".join(lines)


def format_ack(req: ControlRequest, reply: dict[str, Any]) -> str:
    """One line confirming a non-status command, with any state the daemon returned.

    Offsets are shown to 0.1 nm, as ``status`` shows them; an automatic hold
    is shown beside the state (``state=hold (automatic: stale)``).
    """
    extra = {k: v for k, v in reply.items() if k not in ("ok", "hold_cause")}
    hold = reply.get("hold_cause")

    def shown(key: str, value: Any) -> str:
        if key == "offset_nm" and isinstance(value, int | float):
            return f"{value:+.1f}"
        if key == "state" and isinstance(hold, str):
            return f"{value} (automatic: {hold})"
        return str(value)

    tail = "  ".join(f"{k}={shown(k, v)}" for k, v in sorted(extra.items()))
    return f"ok: {req.cmd}" + (f"  {tail}" if tail else "")
