"""The deployment files: systemd unit, example config, Prometheus and Grafana."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from prometheus_client import CollectorRegistry

from service.config import DaemonConfig, load_config
from service.metrics import Metrics

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
UNIT = DEPLOY / "focusloop.service"
INSTALLED_CLI = "/opt/focusloop/.venv/bin/focusloop"


def unit_directives() -> dict[str, list[str]]:
    """``key -> [values]`` of the unit (repeated keys such as SystemCallFilter kept)."""
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    local_cli = Path(sys.executable).parent / "focusloop"
    if not local_cli.exists():
        pytest.skip(f"{local_cli} is not installed (pip install -e .)")
    # verify checks that ExecStart's binary exists: point it at this venv's
    # focusloop instead of the bench host's /opt path; nothing else changes
    text = UNIT.read_text()
    assert INSTALLED_CLI in text
    copy = tmp_path / "focusloop.service"
    copy.write_text(text.replace(INSTALLED_CLI, str(local_cli)))
    proc = subprocess.run(
        [analyze, "verify", str(copy)], capture_output=True, text=True, timeout=60, check=False
    )
    # unknown keys are only warnings (exit 0): any output at all is a failure
    assert proc.returncode == 0 and not (proc.stdout + proc.stderr).strip(), proc.stderr


def test_unit_is_a_hardened_notify_service() -> None:
    d = unit_directives()
    expected = {
        "Type": "notify",
        "NotifyAccess": "main",
        "Restart": "on-failure",
        "TimeoutStopSec": "5s",
        "StateDirectory": "focusloop",
        "User": "focusloop",
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "PrivateDevices": "yes",
        "CapabilityBoundingSet": "",
        "SystemCallArchitectures": "native",
        "RestrictAddressFamilies": "AF_INET AF_INET6 AF_UNIX",
    }
    for key, value in expected.items():
        assert d.get(key) == [value], key
    assert d["ExecStart"] == [f"{INSTALLED_CLI} serve --config /etc/focusloop/focusloop.toml"]
    assert "WatchdogSec" in d and "RestartSec" in d


def _fields(model: Any, prefix: str = "") -> Iterator[str]:
    for name, _info in type(model).model_fields.items():
        value = getattr(model, name)
        if hasattr(type(value), "model_fields"):
            yield from _fields(value, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}"


def test_example_config_is_valid_and_complete() -> None:
    path = DEPLOY / "focusloop.toml"
    cfg = load_config(path)
    # the state file lives in the unit's StateDirectory
    assert cfg.state.path == Path("/var/lib/focusloop/state.json")
    text = path.read_text()
    present = set()
    for section, body in tomllib.loads(text).items():
        present |= {f"{section}.{k}" for k in body}
    # optional keys are shown commented out: '# key = ...'
    for m in re.finditer(r"^\[(\w+)\]|^#?\s*(\w+)\s*=", text, re.M):
        if m.group(1):
            section = m.group(1)
        elif m.group(2):
            present.add(f"{section}.{m.group(2)}")
    missing = [k for k in _fields(DaemonConfig()) if k not in present]
    assert not missing, f"example config lacks {missing}"
    # every value that is set equals the default, except the bench-host paths
    defaults, example = DaemonConfig().model_dump(), cfg.model_dump()
    for section, body in defaults.items():
        for key, value in body.items():
            if (section, key) not in {("model", "path"), ("state", "path")}:
                assert example[section][key] == value, f"{section}.{key}"


def test_prometheus_scrapes_the_metrics_port() -> None:
    yaml = pytest.importorskip("yaml")
    conf = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in conf["scrape_configs"]}
    targets = [t for sc in jobs["focusloop"]["static_configs"] for t in sc["targets"]]
    m = DaemonConfig().metrics
    assert targets == [f"{m.host}:{m.port}"]


def registered_names() -> set[str]:
    """Every sample name the daemon's metrics can expose."""
    suffixes = {
        "counter": ("_total", "_created"),
        "histogram": ("_bucket", "_count", "_sum", "_created"),
        "gauge": ("",),
        "info": ("_info",),
        "stateset": ("",),
    }
    names: set[str] = set()
    for family in Metrics(CollectorRegistry()).registry.collect():
        names |= {family.name + s for s in suffixes.get(family.type, ("",))}
        names |= {s.name for s in family.samples}
    return names


def dashboard_queries(dash: dict[str, Any]) -> list[str]:
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]
    for var in dash["templating"]["list"]:
        query = var.get("query")
        if isinstance(query, dict):
            exprs.append(query["query"])
        elif var["type"] == "query":
            exprs.append(str(query))
    return exprs


def test_dashboard_uses_only_registered_metrics() -> None:
    dash = json.loads((DEPLOY / "grafana-dashboard.json").read_text())
    names = registered_names()
    used = {n for e in dashboard_queries(dash) for n in re.findall(r"\bfocusloop_\w+", e)}
    assert used, "the dashboard queries no focusloop metric"
    assert used <= names, f"not registered by service.metrics: {sorted(used - names)}"
    # the brief's panels are all there
    for needed in (
        "focusloop_estimate_nm",
        "focusloop_offset_nm",
        "focusloop_loop_state",
        "focusloop_frames_received_total",
        "focusloop_frames_rejected_total",
        "focusloop_frames_lost_total",
        "focusloop_inference_latency_seconds_bucket",
        "focusloop_end_to_end_latency_seconds_bucket",
        "focusloop_guard_actions_total",
        "focusloop_model_info",
    ):
        assert needed in used, needed


def test_dashboard_is_a_grafana_dashboard() -> None:
    dash = json.loads((DEPLOY / "grafana-dashboard.json").read_text())
    assert dash["schemaVersion"] >= 36
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert variables["datasource"]["type"] == "datasource"
    assert variables["datasource"]["query"] == "prometheus"
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    for p in dash["panels"]:
        assert p["datasource"]["uid"] == "${datasource}", p["title"]
        g = p["gridPos"]
        assert g["x"] >= 0 and g["x"] + g["w"] <= 24
    for e in dashboard_queries(dash):
        if "histogram_quantile" in e:
            assert re.search(r"rate\(focusloop_\w+_bucket", e), e


def test_onnxruntime_maps_no_writable_executable_memory(tmp_path: Path, tiny_model: Any) -> None:
    """MemoryDenyWriteExecute=yes is in the unit: model load + inference must not need W+X."""
    strace = shutil.which("strace")
    if strace is None:
        pytest.skip("strace is not installed")
    model = tiny_model.path
    probe = (
        "import sys, numpy as np, onnxruntime as ort, zmq\n"
        "so = ort.SessionOptions(); so.intra_op_num_threads = 1\n"
        "s = ort.InferenceSession(sys.argv[1], so, providers=['CPUExecutionProvider'])\n"
        "i = s.get_inputs()[0]\n"
        "for b in (1, 32):\n"
        "    s.run(None, {i.name: np.ones((b, 1, 16, 16), np.float32)})\n"
    )
    trace = tmp_path / "trace"
    proc = subprocess.run(
        [
            strace,
            "-f",
            "-qq",
            "-e",
            "trace=mmap,mprotect,pkey_mprotect",
            "-o",
            str(trace),
            sys.executable,
            "-c",
            probe,
            str(model),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if proc.returncode != 0 and "ptrace" in proc.stderr:
        pytest.skip(f"strace cannot trace here: {proc.stderr.strip()[:100]}")
    assert proc.returncode == 0, proc.stderr
    calls = trace.read_text().splitlines()
    assert any("mmap(" in c for c in calls)  # the trace did record something
    wx = [
        c
        for c in calls
        if ("PROT_EXEC" in c and "PROT_WRITE" in c) or ("mprotect(" in c and "PROT_EXEC" in c)
    ]
    assert not wx, wx[:3]
