"""Start-up failures of ``focusloop serve`` and ``focusloop check-config``: exit 2, one line.

Most cases run the CLI in-process (``service.cli.main``) for speed; one runs
the real process to show that no traceback reaches stderr.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import TinyModel, write_tiny_model
from test_daemon_support import Endpoints, run_cli, write_config

from service.cli import main
from service.loopback import free_endpoint
from service.model_meta import sha256_file


def _cfg(tmp: Path, model_path: Path, **model: Any) -> Path:
    ep = Endpoints.free()
    sections = ep.sections()
    sections["model"] = {"path": str(model_path), "warmup_runs": 1, **model}
    return write_config(tmp / "c.toml", sections)


def _check_line(rc: int, stderr: str, *needles: str) -> None:
    assert rc == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("focusloop: error: ")
    for n in needles:
        assert n in lines[0]


def _main(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    rc = main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_real_process_missing_model_no_traceback(tmp_path: Path) -> None:
    proc = run_cli("serve", "--config", str(_cfg(tmp_path, tmp_path / "absent.onnx")))
    assert "Traceback" not in proc.stderr
    _check_line(proc.returncode, proc.stderr, "model.path", "does not exist")


@pytest.mark.parametrize("command", ["serve", "check-config"])
def test_missing_model(tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = str(_cfg(tmp_path, tmp_path / "absent.onnx"))
    args = ["serve", "--config", cfg] if command == "serve" else ["check-config", cfg]
    rc, _, err = _main(capsys, *args)
    _check_line(rc, err, "model.path", "does not exist")


def test_corrupt_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x01garbage" * 100)
    rc, _, err = _main(capsys, "serve", "--config", str(_cfg(tmp_path, bad)))
    _check_line(rc, err, "model.path", "not a loadable ONNX model")


def test_model_without_metadata(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = write_tiny_model(tmp_path / "nometa.onnx", with_metadata=False)
    rc, _, err = _main(capsys, "serve", "--config", str(_cfg(tmp_path, m.path)))
    _check_line(rc, err, "no 'focusloop' metadata")


def test_sha256_mismatch(
    tmp_path: Path, tiny_model: TinyModel, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = str(_cfg(tmp_path, tiny_model.path, sha256="0" * 64))
    _check_line(*_main(capsys, "serve", "--config", cfg)[::2], "model.sha256")
    _check_line(*_main(capsys, "check-config", cfg)[::2], "model.sha256")


def test_invalid_values_name_the_key(
    tmp_path: Path,
    tiny_model: TinyModel,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cfg = _cfg(tmp_path, tiny_model.path)
    monkeypatch.setenv("FOCUSLOOP_LOOP__GAIN", "1.5")
    _check_line(*_main(capsys, "serve", "--config", str(cfg))[::2], "loop.gain")
    monkeypatch.delenv("FOCUSLOOP_LOOP__GAIN")
    (tmp_path / "x.toml").write_text(cfg.read_text() + "[loop]\ngian = 0.3\n")
    rc, _, err = _main(capsys, "check-config", str(tmp_path / "x.toml"))
    _check_line(rc, err, "loop.gian", "unknown key")
    (tmp_path / "y.toml").write_text("[loop\n")
    _check_line(*_main(capsys, "check-config", str(tmp_path / "y.toml"))[::2], "not valid TOML")
    rc, _, err = _main(capsys, "check-config", str(tmp_path / "none.toml"))
    _check_line(rc, err, "does not exist")


def test_check_config_summary_and_env_override(
    tmp_path: Path,
    tiny_model: TinyModel,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cfg = _cfg(tmp_path, tiny_model.path, sha256=sha256_file(tiny_model.path))
    monkeypatch.setenv("FOCUSLOOP_LOOP__GAIN", "0.125")
    rc, out, err = _main(capsys, "check-config", str(cfg))
    assert rc == 0, err
    assert "sha256 pin matches" in out
    assert "gain 0.125" in out
    assert sha256_file(tiny_model.path)[:12] in out
    assert "pixscale +-10%, saturation" in out
    # the tiny model's -600..600 nm: its estimates would be clipped short of the sodium range
    assert "focusloop: warning: model.path: the model's valid range -600..600 nm does not " in err
    monkeypatch.setenv("FOCUSLOOP_MODEL__RESAMPLE", "true")
    rc, out, err = _main(capsys, "check-config", str(cfg))
    assert rc == 0, err
    assert "other pixel scales and bands resampled to the model's" in out
    assert "pixscale +-" not in out


def test_port_in_use_is_one_line(
    tmp_path: Path,
    tiny_model: TinyModel,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import zmq

    ctx = zmq.Context()
    ep = free_endpoint()
    sock = ctx.socket(zmq.PUB)
    sock.bind(ep)
    try:
        monkeypatch.setenv("FOCUSLOOP_ENDPOINTS__CONTROL", ep)
        cfg = _cfg(tmp_path, tiny_model.path)
        _check_line(*_main(capsys, "serve", "--config", str(cfg))[::2], "endpoints.control")
    finally:
        ctx.destroy(linger=0)


def test_background_file_at_start(
    tmp_path: Path, tiny_model: TinyModel, capsys: pytest.CaptureFixture[str]
) -> None:
    import numpy as np

    from service.fitsfiles import FileHeader
    from service.fitswrite import write_frame_file

    hdr = FileHeader(imagetyp="SKY", exptime_s=0.01, band="K", pixscale_arcsec=0.05)
    write_frame_file(tmp_path / "sky.fits", np.full((3, 32, 48), 7.0, np.float32), hdr)
    cfg = _cfg(tmp_path, tiny_model.path)
    good = tmp_path / "g.toml"
    good.write_text(cfg.read_text() + '[background]\nfile = "sky.fits"\n')
    rc, out, err = _main(capsys, "check-config", str(good))
    assert rc == 0, err
    assert "sky.fits (32x48)" in out
    bad = tmp_path / "b.toml"
    (tmp_path / "junk.fits").write_bytes(b"SIMPLE  = nonsense")
    bad.write_text(cfg.read_text() + '[background]\nfile = "junk.fits"\n')
    _check_line(*_main(capsys, "serve", "--config", str(bad))[::2], "background.file")


def test_onnxruntime_writes_nothing_under_home(tmp_path: Path, tiny_model: TinyModel) -> None:
    # onnxruntime's telemetry would write under $HOME at import; under systemd
    # $HOME is the state directory. The CLI turns it off before the import.
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "ORT_DISABLE_TELEMETRY"}
    env["HOME"] = str(home)
    cfg = _cfg(tmp_path, tiny_model.path)
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "check-config", str(cfg)],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert list(home.rglob("*")) == []


def test_check_config_says_when_the_valid_range_was_not_measured(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    given = write_tiny_model(tmp_path / "given.onnx", recipe={"valid_range_source": "given"})
    rc, out, _ = _main(capsys, "check-config", str(_cfg(tmp_path, given.path)))
    assert rc == 0 and "(given at export, not measured)" in out
    measured = write_tiny_model(tmp_path / "m.onnx", recipe={"valid_range_source": "ramp r"})
    rc, out, _ = _main(capsys, "check-config", str(_cfg(tmp_path, measured.path)))
    assert rc == 0 and "not measured" not in out
