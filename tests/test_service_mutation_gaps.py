"""Tests for gaps found by the second mutation audit of service/ (2026-12-15).

That audit mutated the code changed after the first audit (fuzz-audit and
operator fixes, 2026-12-15 from 18:40 UTC). Each test here failed with one
surviving mutation applied and passes on the code as it is; the mutation it
kills is named in its docstring.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from conftest import TinyModel
from pydantic import ValidationError
from test_daemon_support import Endpoints, inproc_daemon, star_frame, write_config
from test_intake import msg

import service.endpoints as endpoints
from service import control_protocol as CP
from service import protocol as P
from service.background import judged_master, master_problem
from service.config import ConfigError, DaemonConfig, config_warnings, load_config
from service.frames import MAX_PIXEL_ADU
from service.loop import MAX_OFFSET_LIMIT_NM, LoopParams
from service.source import MAX_SEQ_GAP, SequenceTracker
from service.startup import start


def test_a_seq_jump_up_to_max_seq_gap_is_lost_frames_and_beyond_it_a_reset() -> None:
    """A gap of exactly MAX_SEQ_GAP frames is a loss; one more is a renumbered source.

    The lost-frame counter feeds an alert: a renumbering counted as 10^8 lost
    frames would fire it for good. Kills ``> MAX_SEQ_GAP`` -> ``>=`` and
    MAX_SEQ_GAP raised to 10^10 (the existing test only jumps by 2^64).
    """
    t = SequenceTracker()
    t.observe(0)
    ev = t.observe(MAX_SEQ_GAP + 1)
    assert (ev.lost, ev.reset) == (MAX_SEQ_GAP, False)
    ev = t.observe(MAX_SEQ_GAP + 1 + MAX_SEQ_GAP + 2)
    assert (ev.lost, ev.reset) == (0, True)
    # 10^8 frames ahead (a day at 1 kHz): renumbered, nothing lost
    t.observe(5)
    ev = t.observe(5 + 100_000_000)
    assert (ev.lost, ev.reset) == (0, True)


def test_loop_params_refuse_an_offset_limit_beyond_any_sodium_layer() -> None:
    """LoopParams itself holds offset_limit_nm to 20000 nm, where sodium_km stays finite.

    A FocusLoop built outside the daemon's configuration (a bench, a replay
    tool) must not accept a limit near the -48065 nm divergence. Kills
    dropping ``le=MAX_OFFSET_LIMIT_NM`` from LoopParams.
    """
    base: dict[str, Any] = dict(
        gain=0.5, frames_per_update=2, step_limit_nm=100.0, min_valid_fraction=0.5,
        stale_after_s=2.0, clip_sigma=3.0, clip_iters=5,
    )  # fmt: skip
    assert LoopParams(**base, offset_limit_nm=MAX_OFFSET_LIMIT_NM).offset_limit_nm == 20_000.0
    with pytest.raises(ValidationError, match="offset_limit_nm"):
        LoopParams(**base, offset_limit_nm=MAX_OFFSET_LIMIT_NM + 1.0)


def test_checks_max_frame_px_is_capped_at_16384(tmp_path: Path) -> None:
    """A configured max_frame_px beyond 16384 px is refused, naming the key.

    The cap is what keeps a batch of huge frames from outlasting the
    watchdog; a typo of 100000 must not lift it. Kills dropping ``le=16384``.
    """
    ok = write_config(tmp_path / "ok.toml", {"checks": {"max_frame_px": 16384}})
    assert load_config(ok).checks.max_frame_px == 16384
    bad = write_config(tmp_path / "bad.toml", {"checks": {"max_frame_px": 16385}})
    with pytest.raises(ConfigError, match=r"^checks\.max_frame_px: "):
        load_config(bad)


def test_the_daemon_applies_checks_max_frame_px(tiny_model: TinyModel, tmp_path: Path) -> None:
    """The daemon's own intake rejects a frame larger than checks.max_frame_px as ``shape``.

    The unit test of check_header sets the limit on FrameCriteria directly;
    nothing checked that the daemon passes the configured value on, so the
    setting could be silently ignored. Kills dropping
    ``max_frame_px=cfg.checks.max_frame_px`` from the daemon's FrameCriteria.
    """
    cfg = DaemonConfig.model_validate(
        {
            "endpoints": {
                "frames": "inproc://gapframes",
                "publish": "inproc://gapout",
                "control": "inproc://gapctl",
            },
            "model": {"path": str(tiny_model.path)},
            "checks": {"max_frame_px": 31},
            "state": {"path": str(tmp_path / "state.json")},
        }
    )
    ctx = zmq.Context()
    try:
        d = inproc_daemon(cfg, object(), tiny_model.meta, ctx, tiny_model.path)
        prep = d.intake.prepare([msg(1, star_frame(5000.0))])  # 32 x 32 px
        assert prep is not None
        assert [(it.seq, it.reason) for it in prep.items] == [(1, "shape")]
    finally:
        ctx.destroy(linger=0)


def test_serve_logs_each_config_warning(tmp_path: Path, tiny_model: TinyModel) -> None:
    """``serve`` logs config_warning for an accept_bands that leaves out the model's band.

    check-config prints the warning, but an operator who only starts the
    daemon would see its frames all rejected (band) without a word. Kills
    removing the ``log.warning("config_warning", ...)`` call in startup.start.
    """
    sections = Endpoints.free().sections()
    sections["metrics"]["enabled"] = False
    sections["model"] = {"path": str(tiny_model.path), "warmup_runs": 1, "accept_bands": ["H"]}
    sections["state"] = {"path": str(tmp_path / "state.json")}
    cfg = load_config(write_config(tmp_path / "c.toml", sections))
    out = io.StringIO()
    daemon, cleanup = start(cfg, environ={}, stdout=out)
    try:
        assert daemon.shutdown() == 0
    finally:
        cleanup()
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    warned = sorted(e["message"] for e in events if e["event"] == "config_warning")
    assert len(warned) == 2  # and the tiny model's -600..600 nm falls short of the sodium range
    assert "leaves out the model's own band K" in warned[0]
    assert warned[1].startswith("model.path: the model's valid range -600..600 nm does not cover")


def test_a_master_with_one_pixel_beyond_2_32_adu_is_refused() -> None:
    """One master pixel beyond +-2^32 ADU refuses the master, though its median is fine.

    Object frames are held to the same range (pixel_range); a master with
    such a pixel would be subtracted from every window. Kills the limit
    loosened to ``peak >= 2 * MAX_PIXEL_ADU`` (a uniform master beyond the
    range is refused for its median anyway, so only a hot pixel shows it).
    """
    master = np.zeros((8, 8), np.float32)
    master[3, 3] = MAX_PIXEL_ADU
    assert master_problem(master, 60000.0) is None  # at the limit: a hot pixel, fine
    master[3, 3] = 5e9
    problem = master_problem(master, 60000.0)
    assert problem is not None and "beyond any detector's range" in problem
    master[3, 3] = -5e9
    problem = master_problem(master, 60000.0)
    assert problem is not None and "beyond any detector's range" in problem


def test_infinite_background_frames_are_refused_as_infinite_not_as_out_of_range() -> None:
    """Background frames with inf pixels are refused as NaN/infinite, not as "inf ADU".

    The operator must learn that the frames are broken, not that a detector
    saw an impossible level. Kills dropping ``math.isfinite(peak)`` in
    judged_master's overflow rewording.
    """
    frames = np.zeros((3, 8, 8), np.float32)
    frames[:, 2, 2] = np.inf
    _, problem = judged_master(frames, saturation_adu=60000.0)
    assert problem == "it has NaN or infinite pixels"


def test_an_ipc_socket_this_process_may_not_connect_to_is_in_use(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A socket file whose connect fails other than "refused" counts as in use.

    Binding there would take the socket from its owner (or fail later without
    saying why); only a refused connection marks a socket left by a process
    that is gone. Kills ``except OSError: return True`` -> ``return False``.
    """
    path = tmp_path / "other.sock"
    path.write_bytes(b"")

    class Denied:
        def __init__(self, *args: Any) -> None:
            pass

        def settimeout(self, timeout: float) -> None:
            pass

        def connect(self, address: str) -> None:
            raise PermissionError(13, "Permission denied")

        def close(self) -> None:
            pass

    monkeypatch.setattr(endpoints.socket, "socket", Denied)
    assert endpoints.ipc_path_in_use(str(path))


def test_a_master_whose_median_overflows_below_names_the_pixel() -> None:
    """Frames whose median overflows to -inf are refused naming the pixel, not as "infinite".

    The frames are finite: the operator must learn that a pixel lies beyond
    any detector's range, below as above. Kills judging the peak by
    ``abs(cube.max())`` alone (the negative extreme forgotten).
    """
    frames = np.full((2, 4, 4), -3.0e38, np.float32)
    frames[0, 0, 0] = 0.0  # the cube's max is 0: only its min is out of range
    _, problem = judged_master(frames, saturation_adu=60000.0)
    assert problem is not None and problem.startswith("a pixel of 3e+38 ADU is beyond")


def test_localhost_is_loopback_and_a_public_publish_endpoint_is_warned_of(
    tmp_path: Path,
) -> None:
    """config_warnings: ``localhost`` binds are quiet; a public publish endpoint is named.

    A warning on every loopback config teaches operators to ignore it, and
    the estimates bound to the network go unmentioned without the publish
    check. Kills dropping "localhost" from the loopback hosts, and dropping
    endpoints.publish from the endpoints checked.
    """
    quiet = write_config(
        tmp_path / "quiet.toml",
        {"endpoints": {"control": "tcp://localhost:5557", "publish": "tcp://127.0.0.1:5556"}},
    )
    assert config_warnings(load_config(quiet), model_band="K") == []
    loud = write_config(tmp_path / "loud.toml", {"endpoints": {"publish": "tcp://0.0.0.0:5556"}})
    said = config_warnings(load_config(loud), model_band="K")
    assert len(said) == 1
    assert said[0].startswith("endpoints.publish tcp://0.0.0.0:5556 is not loopback")


def test_an_unknown_command_is_echoed_in_40_characters_at_most() -> None:
    """The error for an unknown ``cmd`` quotes at most 40 of its characters.

    A reply (and the log line) must not grow with what a client sends.
    Kills MAX_ECHO_CHARS raised from 40.
    """
    raw = P.pack({"cmd": "x" * 1000})
    with pytest.raises(P.ProtocolError) as caught:
        CP.decode_request(raw)
    assert f"'{'x' * 40}...'" in str(caught.value)
    assert "x" * 41 not in str(caught.value)


def test_a_resampled_band_whose_nm_narrow_the_valid_range_is_warned_of(tmp_path: Path) -> None:
    """Review 2026-12-25: with model.resample, another band reads the range in its own nm.

    A K model's -1100..+1100 nm covers the sodium range in K, but H frames'
    focus is the model's times lambda_H / lambda_K: about +-835 nm.
    """
    cfg = load_config(
        write_config(
            tmp_path / "c.toml", {"model": {"resample": True, "accept_bands": ["H", "K", "Ks"]}}
        )
    )
    said = config_warnings(cfg, model_band="K", valid_range_nm=(-1100.0, 1100.0))
    assert [w.split(",")[0] for w in said] == [
        "model.resample: for H frames",
        "model.resample: for Ks frames",
    ]
    assert "valid range -834.97..834.97 nm does not cover" in said[0]
    # an H model read in K (longer wavelength: a wider range) is not warned of
    assert config_warnings(cfg, model_band="H", valid_range_nm=(-1250.0, 1500.0)) == []
    # nor without model.resample: frames of another band are read as the model's, unconverted
    plain = load_config(write_config(tmp_path / "p.toml", {"model": {"accept_bands": ["H", "K"]}}))
    assert config_warnings(plain, model_band="K", valid_range_nm=(-1100.0, 1100.0)) == []
