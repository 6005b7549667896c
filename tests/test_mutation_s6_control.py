"""Mutation probe (session 6): the control CLI's own range checks, at their bounds."""

from __future__ import annotations

import argparse

import pytest

from service.clitools import UserError
from service.commands.control import build_request
from service.control_protocol import GAIN_MAX, MIN_FRAMES_PER_UPDATE, encode_request


def _set(gain: float | None, fpu: int | None) -> argparse.Namespace:
    return argparse.Namespace(control_cmd="set", gain=gain, frames_per_update=fpu)


def test_the_largest_gain_and_the_smallest_frames_per_update_are_taken() -> None:
    """``set --gain 1 --frames-per-update 1``: the protocol's bounds are inclusive."""
    req = build_request(_set(GAIN_MAX, MIN_FRAMES_PER_UPDATE))
    assert req.gain == GAIN_MAX and req.frames_per_update == MIN_FRAMES_PER_UPDATE
    encode_request(req)  # and the client sends it


def test_just_beyond_the_bounds_is_a_usage_error_naming_the_flag() -> None:
    with pytest.raises(UserError, match=r"^--gain"):
        build_request(_set(GAIN_MAX * 1.001, None))
    with pytest.raises(UserError, match=r"^--frames-per-update"):
        build_request(_set(None, MIN_FRAMES_PER_UPDATE - 1))
