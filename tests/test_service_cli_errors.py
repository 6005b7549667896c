"""Bad input to the ``focusloop`` tools: one line naming the flag, exit 2, nothing left behind.

Most cases run the CLI in-process (``service.cli.main``) for speed; the ones
that used to hang or print a traceback run the real process, with a
subprocess timeout as a guard against the hang coming back.
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zmq
from conftest import TinyModel, write_tiny_model
from pydantic import BaseModel
from test_e2e_support import loopback

from service.cli import main
from service.config import ConfigError, DaemonConfig, load_config
from service.protocol import EstimateMsg, LoopState, OffsetMsg, encode_estimate, encode_offset

REPO = Path(__file__).resolve().parents[1]
#: a location nothing can be created in, even as root (Linux)
UNWRITABLE = Path("/proc/focusloop-test")
needs_proc = pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs Linux /proc")


def _main(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    rc = main(list(argv))
    return rc, capsys.readouterr().err


def _one_line(rc: int, err: str, *needles: str) -> str:
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("focusloop: error: "), err
    for n in needles:
        assert n in lines[0], err
    return lines[0]


def _process(*argv: str) -> subprocess.CompletedProcess[str]:
    # timeout: a guard against a hang, not a measure of speed
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.fixture()
def no_signal_handlers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Keep long-running commands run in-process from taking over pytest's SIGINT."""
    monkeypatch.setattr("service.clitools.stop_on_signals", threading.Event)


# ------------------------------------------------------------------ estimate


@pytest.mark.parametrize("where", ["directory", pytest.param("unwritable", marks=needs_proc)])
def test_estimate_checks_out_before_any_work(
    tmp_path: Path, where: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path if where == "directory" else UNWRITABLE
    # PATH holds no FITS file: an error about --out shows it was checked first
    rc, err = _main(capsys, "estimate", str(tmp_path), "--out", str(out))
    _one_line(rc, err, "--out: ")
    assert list(tmp_path.iterdir()) == []  # no temporary or probe left


def test_estimate_refuses_a_model_whose_input_the_metadata_does_not_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import onnx

    model = write_tiny_model(tmp_path / "x.onnx").path
    graph = onnx.load(str(model))
    graph.graph.input[0].name = "x"
    for node in graph.graph.node:
        node.input[:] = ["x" if name == "window" else name for name in node.input]
    onnx.save(graph, str(model))
    out = tmp_path / "e.csv"
    rc, err = _main(capsys, "estimate", str(tmp_path), "--model", str(model), "--out", str(out))
    line = _one_line(rc, err, "--model: x.onnx has no input 'window'")
    assert not out.exists()
    # the same check, shared with check-config, which names the config key instead
    (tmp_path / "c.toml").write_text(f'[model]\npath = "{model}"\n')
    rc, err = _main(capsys, "check-config", str(tmp_path / "c.toml"))
    assert _one_line(rc, err).split("x.onnx")[1] == line.split("x.onnx")[1]


# ------------------------------------------------------------------ record


@pytest.mark.parametrize("endpoint", ["garbage", "tcp://garbage"])
def test_record_bad_endpoint_leaves_no_directory(
    tmp_path: Path, endpoint: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rec1"
    rc, err = _main(capsys, "record", "--endpoint", endpoint, "--out", str(out))
    _one_line(rc, err, "--endpoint: ")
    assert not out.exists()


@needs_proc
def test_record_unwritable_out(capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _main(capsys, "record", "--out", str(UNWRITABLE), "--duration-s", "1")
    _one_line(rc, err, "--out: ", "cannot create files")


@pytest.mark.usefixtures("no_signal_handlers")
def test_record_without_frames_creates_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rec"
    rc, err = _main(
        capsys, "record", "--endpoint", loopback(), "--out", str(out), "--duration-s", "0.2"
    )
    assert rc == 0, err
    assert "recorded 0 frames in 0 files" in err
    assert not out.exists()


# ------------------------------------------------------------------ watch


@pytest.mark.parametrize(
    ("plot", "needle"),
    [
        ("{tmp}", "is a directory"),
        ("{tmp}/missing/w.png", "does not exist"),
        ("{tmp}/w.txt", "image format"),
        pytest.param(str(UNWRITABLE) + ".png", "cannot create files", marks=needs_proc),
    ],
)
def test_watch_checks_plot_up_front(
    tmp_path: Path, plot: str, needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    t0 = time.monotonic()
    rc, err = _main(
        capsys,
        "watch",
        "--control-endpoint",
        "none",
        "--duration-s",
        "30",
        "--plot",
        plot.format(tmp=tmp_path),
    )
    _one_line(rc, err, "--plot: ", needle)
    assert time.monotonic() - t0 < 30  # refused before the session, not after it
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("flag", ["--endpoint", "--control-endpoint"])
def test_watch_refuses_a_malformed_endpoint(flag: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _main(capsys, "watch", flag, "garbage", "--duration-s", "1")
    _one_line(rc, err, f"{flag}: endpoint 'garbage' must start with tcp://")


def test_watch_control_endpoint_that_cannot_connect_exits() -> None:
    """It used to print a ZMQError traceback and then hang in ``Context.term``."""
    r = _process("watch", "--control-endpoint", "tcp://garbage", "--duration-s", "1")
    assert "Traceback" not in r.stderr
    _one_line(r.returncode, r.stderr, "--control-endpoint: cannot connect tcp://garbage")


def _messages(t0: float) -> list[list[bytes]]:
    est = [
        EstimateMsg(
            frame_seq=i,
            t=t0 + 0.01 * i,
            accepted=True,
            reason=None,
            estimate_nm=100.0 + i,
            raw_estimate_nm=100.0 + i,
            latency_s=0.001,
        )
        for i in range(3)
    ]
    off = OffsetMsg(
        seq=0,
        t=t0 + 0.05,
        state=LoopState.CLOSED,
        estimate_nm=101.0,
        estimate_err_nm=1.0,
        frames_used=3,
        frames_rejected=0,
        first_frame_seq=0,
        last_frame_seq=2,
        delta_nm=30.3,
        offset_nm=30.3,
        sodium_km=-0.1,
        guards=(),
        model="0123456789ab",
    )
    return [encode_estimate(m) for m in est] + [encode_offset(off)]


@pytest.mark.usefixtures("no_signal_handlers")
def test_watch_keeps_the_time_series_when_the_plot_fails_at_the_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def full_disk(state: Any, path: Path, **kw: Any) -> Path:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("service.watch.plot", full_disk)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    endpoint = loopback()
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(endpoint)
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            for parts in _messages(time.time()):
                pub.send_multipart(parts)
            time.sleep(0.05)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        rc, err = _main(
            capsys,
            "watch",
            "--endpoint",
            endpoint,
            "--control-endpoint",
            "none",
            "--duration-s",
            "0.8",
            "--plot",
            str(tmp_path / "w.png"),
        )
    finally:
        stop.set()
        th.join(2)
        ctx.destroy(linger=0)
    line = _one_line(rc, err, "--plot: cannot write", "No space left on device")
    (saved,) = (tmp_path / "tmp").glob("focusloop-watch-*.csv")
    assert str(saved) in line
    with saved.open() as f:
        rows = list(csv.DictReader(f))
    kinds = {r["kind"] for r in rows}
    assert kinds == {"frame", "update"}, rows
    assert any(r["kind"] == "update" and float(r["offset_nm"]) == 30.3 for r in rows)
    assert not (tmp_path / "w.png").exists()


# ------------------------------------------------------------------ config


@pytest.mark.parametrize("command", ["check-config", "serve"])
def test_binary_config_file(
    tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "frames.toml"
    f.write_bytes(b"SIMPLE  =                    T" + bytes(range(128, 256)) * 20)
    argv = [command, str(f)] if command == "check-config" else [command, "--config", str(f)]
    rc, err = _main(capsys, *argv)
    _one_line(rc, err, f"{f}: not a UTF-8 TOML file")


def _float_keys() -> list[str]:
    """Every float key of the configuration, ``section.key``."""
    keys = []
    for section, info in DaemonConfig.model_fields.items():
        model = info.annotation
        assert isinstance(model, type) and issubclass(model, BaseModel)
        keys += [
            f"{section}.{key}" for key, f in model.model_fields.items() if f.annotation is float
        ]
    return keys


def test_the_offset_limit_keeps_the_sodium_altitude_meaningful(tmp_path: Path) -> None:
    from service.sodium import sodium_change_km

    p = tmp_path / "c.toml"
    p.write_text("[loop]\noffset_limit_nm = 20000.0\n")
    limit = load_config(p).loop.offset_limit_nm
    # at the largest limit the layer is still between 60 and 160 km up
    assert 60.0 < 90.0 + sodium_change_km(limit) < 90.0 + sodium_change_km(-limit) < 160.0
    p.write_text("[loop]\noffset_limit_nm = 48064.65\n")  # sodium_km diverges here
    with pytest.raises(ConfigError, match=r"^loop\.offset_limit_nm: .*20000"):
        load_config(p)


def test_config_has_float_limits() -> None:
    assert {"loop.step_limit_nm", "loop.offset_limit_nm", "checks.saturation_adu"} <= set(
        _float_keys()
    )


@pytest.mark.parametrize("key", _float_keys())
@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_every_float_key_must_be_finite(
    key: str, value: float, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    section, name = key.split(".")
    toml = {math.inf: "inf", -math.inf: "-inf"}.get(value, "nan")
    p = tmp_path / "c.toml"
    p.write_text(f"[{section}]\n{name} = {toml}\n")
    with pytest.raises(ConfigError, match=rf"^{section}\.{name}: "):
        load_config(p)
    monkeypatch.setenv(f"FOCUSLOOP_{section.upper()}__{name.upper()}", toml)
    with pytest.raises(ConfigError, match=rf"^{section}\.{name}: "):
        load_config(None)


def test_infinite_limit_from_the_environment_on_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "c.toml").write_text("[loop]\nstep_limit_nm = inf\n")
    rc, err = _main(capsys, "check-config", str(tmp_path / "c.toml"))
    _one_line(rc, err, "loop.step_limit_nm: ", "finite")
    (tmp_path / "c.toml").write_text("")
    monkeypatch.setenv("FOCUSLOOP_LOOP__OFFSET_LIMIT_NM", "inf")
    rc, err = _main(capsys, "check-config", str(tmp_path / "c.toml"))
    _one_line(rc, err, "loop.offset_limit_nm: ", "finite")


@pytest.mark.parametrize(
    "name", ["FOCUSLOOP_LOOPS__GAIN", "FOCUSLOOP_LOOP_GAIN", "focusloop_loop__gian"]
)
@pytest.mark.parametrize("command", ["check-config", "serve"])
def test_mistyped_environment_variable_is_refused(
    name: str,
    command: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "c.toml").write_text("")
    monkeypatch.setenv(name, "0.9")
    argv = [command, str(tmp_path / "c.toml")]
    if command == "serve":
        argv.insert(1, "--config")
    rc, err = _main(capsys, *argv)
    _one_line(rc, err, f"environment variable {name}: ", "did you mean FOCUSLOOP_LOOP__GAIN?")


def test_valid_environment_variables_still_apply(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FOCUSLOOP_LOOP__GAIN", "0.9")
    monkeypatch.setenv("focusloop_state__min_interval_s", "0.5")  # read case-insensitively
    monkeypatch.setenv("FOCUSLOOP_METRICS", '{"enabled": false}')  # a whole section
    cfg = load_config(None)
    assert cfg.loop.gain == 0.9 and cfg.state.min_interval_s == 0.5
    assert not cfg.metrics.enabled


# ------------------------------------------------------------------ check-config: state.path


def _state_config(tmp_path: Path, model: TinyModel, state_path: Path) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(
        f'[model]\npath = "{model.path}"\nwarmup_runs = 1\n[state]\npath = "{state_path}"\n'
    )
    return p


@pytest.mark.parametrize(
    ("where", "needle"),
    [
        ("directory", "is a directory"),
        pytest.param("unwritable", "cannot create files in /proc", marks=needs_proc),
    ],
)
@pytest.mark.parametrize("command", ["check-config", "serve"])
def test_state_path_that_can_never_be_written(
    tmp_path: Path,
    tiny_model: TinyModel,
    where: str,
    needle: str,
    command: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    state = tmp_path / "state.json" if where == "directory" else UNWRITABLE / "state.json"
    if where == "directory":
        state.mkdir()
    cfg = _state_config(tmp_path, tiny_model, state)
    argv = [command, str(cfg)] if command == "check-config" else [command, "--config", str(cfg)]
    rc, err = _main(capsys, *argv)
    _one_line(rc, err, "state.path: ", needle)


MODEL_RANGE_WARNING = "focusloop: warning: model.path: the model's valid range"


@pytest.mark.parametrize("content", [b"hello\n", b'{"offset_nm": 12.5, "sta'])
def test_check_config_warns_about_an_unusable_state_file(
    tmp_path: Path, tiny_model: TinyModel, content: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state.json"
    state.write_bytes(content)
    rc = main(["check-config", str(_state_config(tmp_path, tiny_model, state))])
    out, err = capsys.readouterr()
    assert rc == 0, err
    # the other line: the tiny model's valid range falls short of the sodium range
    (warning,) = [w for w in err.strip().splitlines() if not w.startswith(MODEL_RANGE_WARNING)]
    assert warning.startswith("focusloop: warning: state.path: ")
    assert "set it aside as state.json.bad-" in warning
    assert "set aside at start" in out
    assert state.read_bytes() == content  # check-config itself changes nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml", "state.json"]


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["set", "--gain", "abc"], "focusloop set: error: argument --gain: invalid float value"),
        (["background"], "focusloop background: error: the following arguments are required"),
        (["bogus"], "focusloop: error: argument COMMAND: invalid choice: 'bogus'"),
    ],
)
def test_argparse_errors_are_one_line_too(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # argparse would print its usage block first; the project's errors are one line
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(says) and "--help)" in lines[0], lines


def test_check_config_warns_of_settings_an_operator_may_not_mean(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.config import config_warnings

    # the defaults: loopback only, the model's own band
    assert config_warnings(load_config(None), model_band="H") == []
    p = tmp_path / "c.toml"
    p.write_text(
        '[model]\naccept_bands = ["K", "Ks"]\n'
        '[endpoints]\ncontrol = "tcp://*:5557"\npublish = "tcp://[::1]:5556"\n'
        '[metrics]\nhost = "0.0.0.0"\n'
    )
    said = config_warnings(load_config(p), model_band="H")
    assert len(said) == 3
    assert "leaves out the model's own band H" in said[0]
    assert said[1].startswith("endpoints.control tcp://*:5557 is not loopback")
    assert said[2].startswith("metrics.host 0.0.0.0 is not loopback")
    rc, err = _main(capsys, "check-config", str(p))
    assert rc == 0
    assert [line.split(": ", 2)[1] for line in err.strip().splitlines()] == ["warning"] * 3


def test_an_invalid_environment_value_names_its_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[loop]\nstep_limit_nm = -1\n")
    with pytest.raises(ConfigError) as info:
        load_config(p)  # from the file: no variable to name
    assert "environment" not in str(info.value)
    p.write_text("")
    monkeypatch.setenv("FOCUSLOOP_LOOP__GAIN", "2")
    with pytest.raises(ConfigError, match=r"^loop\.gain: .*\(set by the environment variable "
                       r"FOCUSLOOP_LOOP__GAIN\)$"):  # fmt: skip
        load_config(p)
    monkeypatch.delenv("FOCUSLOOP_LOOP__GAIN")
    monkeypatch.setenv("FOCUSLOOP_MODEL__ACCEPT_BANDS", "K")
    with pytest.raises(ConfigError, match=r"FOCUSLOOP_MODEL__ACCEPT_BANDS\), a JSON list"):
        load_config(p)
    # pydantic's "Value error, " prefix is not the operator's business
    p.write_text('[endpoints]\nframes = "garbage"\n')
    monkeypatch.delenv("FOCUSLOOP_MODEL__ACCEPT_BANDS")
    with pytest.raises(ConfigError, match=r"^endpoints\.frames: endpoint 'garbage' must start"):
        load_config(p)
