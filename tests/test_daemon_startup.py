"""Start-up failures of ``focusloop serve`` and ``focusloop check-config``: exit 2, one line."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from conftest import TinyModel, free_endpoint, free_port, write_tiny_model
from test_daemon_support import Endpoints, run_cli, write_config

from service.model_meta import sha256_file


def _cfg(tmp: Path, model_path: Path, **model: Any) -> Path:
    ep = Endpoints(free_endpoint(), free_endpoint(), free_endpoint(), free_port())
    sections = ep.sections()
    sections["model"] = {"path": str(model_path), "warmup_runs": 1, **model}
    return write_config(tmp / "c.toml", sections)


def _one_line_error(proc: Any, *needles: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("focusloop: error: ")
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in lines[0]


@pytest.mark.parametrize("command", ["serve", "check-config"])
def test_missing_model(tmp_path: Path, command: str) -> None:
    cfg = _cfg(tmp_path, tmp_path / "absent.onnx")
    args = ["serve", "--config", str(cfg)] if command == "serve" else ["check-config", str(cfg)]
    _one_line_error(run_cli(*args), "model.path", "does not exist")


def test_corrupt_model(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x01garbage" * 100)
    _one_line_error(run_cli("serve", "--config", str(_cfg(tmp_path, bad))), "model.path")


def test_model_without_metadata(tmp_path: Path) -> None:
    m = write_tiny_model(tmp_path / "nometa.onnx", with_metadata=False)
    _one_line_error(run_cli("serve", "--config", str(_cfg(tmp_path, m.path))), "focusloop")


def test_sha256_mismatch(tmp_path: Path, tiny_model: TinyModel) -> None:
    cfg = _cfg(tmp_path, tiny_model.path, sha256="0" * 64)
    _one_line_error(run_cli("serve", "--config", str(cfg)), "model.sha256")
    _one_line_error(run_cli("check-config", str(cfg)), "model.sha256")


def test_invalid_values_name_the_key(tmp_path: Path, tiny_model: TinyModel) -> None:
    cfg = _cfg(tmp_path, tiny_model.path)
    proc = run_cli("serve", "--config", str(cfg), env={"FOCUSLOOP_LOOP__GAIN": "1.5"})
    _one_line_error(proc, "loop.gain")
    (tmp_path / "x.toml").write_text(cfg.read_text() + "[loop]\ngian = 0.3\n")
    _one_line_error(run_cli("check-config", str(tmp_path / "x.toml")), "loop.gian", "unknown key")
    (tmp_path / "y.toml").write_text("[loop\n")
    _one_line_error(run_cli("check-config", str(tmp_path / "y.toml")), "not valid TOML")
    _one_line_error(run_cli("check-config", str(tmp_path / "none.toml")), "does not exist")


def test_check_config_summary_and_env_override(tmp_path: Path, tiny_model: TinyModel) -> None:
    cfg = _cfg(tmp_path, tiny_model.path, sha256=sha256_file(tiny_model.path))
    proc = run_cli("check-config", str(cfg), env={"FOCUSLOOP_LOOP__GAIN": "0.125"})
    assert proc.returncode == 0, proc.stderr
    assert "sha256 pin matches" in proc.stdout
    assert "gain 0.125" in proc.stdout
    assert sha256_file(tiny_model.path)[:12] in proc.stdout


def test_port_in_use_is_one_line(tmp_path: Path, tiny_model: TinyModel) -> None:
    import zmq

    ctx = zmq.Context()
    ep = free_endpoint()
    sock = ctx.socket(zmq.PUB)
    sock.bind(ep)
    try:
        cfg = _cfg(tmp_path, tiny_model.path)
        proc = run_cli("serve", "--config", str(cfg), env={"FOCUSLOOP_ENDPOINTS__CONTROL": ep})
        _one_line_error(proc, "endpoints.control")
    finally:
        ctx.destroy(linger=0)
