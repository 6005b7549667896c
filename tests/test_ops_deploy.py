"""The deployment files: systemd unit, example config, Prometheus and Grafana.

The dashboard's queries and the alerts of docs/operations.md are checked
against the ``/metrics`` of a daemon started from ``deploy/focusloop.toml``
(fixture ``shipped_run``), not against the source.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
import tomllib
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families
from test_daemon_support import Bench, DaemonProcess, Endpoints, star_frame

from service.config import DaemonConfig, load_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
UNIT = DEPLOY / "focusloop.service"
DOCS = DEPLOY.parent / "docs"
INSTALLED_CLI = "/opt/focusloop/.venv/bin/focusloop"
INSTALLED_CONFIG = "/etc/focusloop/focusloop.toml"
JOB = "focusloop"  # the scrape job of deploy/prometheus.yml
SCRAPE_TIMES = ("scrape_interval", "scrape_timeout")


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
    assert d["ExecStart"] == [f"{INSTALLED_CLI} serve --config {INSTALLED_CONFIG}"]
    # the pre-start check reads the same file the daemon will
    assert d["ExecStartPre"] == [f"{INSTALLED_CLI} check-config {INSTALLED_CONFIG}"]
    assert d["KillSignal"] == ["SIGTERM"]  # what serve handles (service/commands/serve.py)
    assert "WatchdogSec" in d and "RestartSec" in d


def unit_seconds(key: str) -> float:
    """A ``...Sec=`` value of the unit in seconds (the forms the unit uses: ``5s``, ``5``)."""
    (value,) = unit_directives()[key]
    return float(value.removesuffix("s"))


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
    # the state file lives in the unit's StateDirectory, the only place it may write
    (state_dir,) = unit_directives()["StateDirectory"]
    assert cfg.state.path == Path("/var/lib") / state_dir / "state.json"
    # every socket is on loopback as shipped
    ep = cfg.endpoints
    for endpoint in (ep.frames, ep.publish, ep.control):
        assert endpoint.startswith("tcp://127.0.0.1:"), endpoint
    assert cfg.metrics.host == "127.0.0.1"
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


def prometheus_job() -> dict[str, Any]:
    """The ``focusloop`` scrape job of ``deploy/prometheus.yml``."""
    yaml = pytest.importorskip("yaml")
    conf = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in conf["scrape_configs"]}
    job: dict[str, Any] = jobs[JOB]
    return job


def test_prometheus_scrapes_the_metrics_port() -> None:
    job = prometheus_job()
    targets = [t for sc in job["static_configs"] for t in sc["targets"]]
    m = DaemonConfig().metrics
    assert targets == [f"{m.host}:{m.port}"]
    # on the job itself, so that merging only the job into a site's file keeps it
    interval, timeout = (float(job[k].removesuffix("s")) for k in SCRAPE_TIMES)
    assert timeout < interval


# ------------------------------------------------------------ the running daemon


@dataclass(frozen=True)
class Scrape:
    """What a daemon's ``/metrics`` exported."""

    #: sample name -> (its family's type, every label name seen on it)
    samples: dict[str, tuple[str, frozenset[str]]]
    #: exposition names (counters with ``_total``), ``_created`` series left out
    families: frozenset[str]

    @classmethod
    def parse(cls, text: str) -> Scrape:
        samples: dict[str, tuple[str, set[str]]] = {}
        families: set[str] = set()
        for fam in text_string_to_metric_families(text):
            if fam.name.endswith("_created"):
                continue
            families.add(fam.name + ("_total" if fam.type == "counter" else ""))
            for smp in fam.samples:
                samples.setdefault(smp.name, (fam.type, set()))[1].update(smp.labels)
        return cls({k: (t, frozenset(v)) for k, (t, v) in samples.items()}, frozenset(families))


@dataclass(frozen=True)
class ShippedRun:
    """The daemon started from ``deploy/focusloop.toml`` as the unit starts it."""

    scrape: Scrape
    stop_rc: int
    stop_s: float
    state_file: Path
    log: str


_OBSERVED = (
    "focusloop_updates_total",
    'focusloop_frames_rejected_total{reason="band"}',
    "focusloop_inference_latency_seconds_count",
    "focusloop_end_to_end_latency_seconds_count",
)


def _metric_text(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=3) as r:
        text: str = r.read().decode()
    return text


@pytest.fixture(scope="module")
def shipped_run(tiny_model: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ShippedRun]:
    """``focusloop serve --config deploy/focusloop.toml``: frames in, a scrape, SIGTERM.

    Only what a drop-in would change on a host without the bench-host layout
    comes from the environment: the model, the state file and free ports.
    """
    tmp = tmp_path_factory.mktemp("shipped")
    ep = Endpoints.free()
    state_file = tmp / "state.json"
    env = {
        "FOCUSLOOP_MODEL__PATH": str(tiny_model.path),
        "FOCUSLOOP_STATE__PATH": str(state_file),
        "FOCUSLOOP_ENDPOINTS__FRAMES": ep.frames,
        "FOCUSLOOP_ENDPOINTS__PUBLISH": ep.publish,
        "FOCUSLOOP_ENDPOINTS__CONTROL": ep.control,
        "FOCUSLOOP_METRICS__PORT": str(ep.metrics_port),
    }
    proc = DaemonProcess(DEPLOY / "focusloop.toml", tmp / "daemon.log", env=env).start()
    bench = Bench(ep)
    try:
        bench.wait_ready(proc)  # wrong-band frames until one estimate: rejections
        # one window of the shipped frames_per_update, and a few more
        for _ in range(DaemonConfig().loop.frames_per_update + 5):
            bench.send(star_frame(5000.0))
        # until the window's update and the histograms are in (the names are there before)
        deadline = time.monotonic() + 20
        text = _metric_text(ep.metrics_port)
        while not all(re.search(rf"^{re.escape(s)} [1-9]", text, re.M) for s in _OBSERVED):
            assert time.monotonic() < deadline, text[-3000:]
            time.sleep(0.05)
            text = _metric_text(ep.metrics_port)
        rc, stop_s = proc.terminate(timeout=unit_seconds("TimeoutStopSec") + 5)
        yield ShippedRun(Scrape.parse(text), rc, stop_s, state_file, proc.log_text())
    finally:
        bench.close()
        proc.kill()


def dashboard() -> dict[str, Any]:
    dash: dict[str, Any] = json.loads((DEPLOY / "grafana-dashboard.json").read_text())
    return dash


def dashboard_queries(dash: dict[str, Any]) -> list[tuple[str, str]]:
    """``(expr, legendFormat)`` of every panel target and query variable."""
    out = [
        (t["expr"], t.get("legendFormat", "")) for p in dash["panels"] for t in p.get("targets", [])
    ]
    for var in dash["templating"]["list"]:
        query = var.get("query")
        if isinstance(query, dict):
            out.append((query["query"], ""))
        elif var["type"] == "query":
            out.append((str(query), ""))
    return out


def alert_rules() -> list[dict[str, Any]]:
    """The rules of ``deploy/focusloop-alerts.yml``."""
    import yaml

    doc = yaml.safe_load((DEPLOY / "focusloop-alerts.yml").read_text())
    return [r for g in doc["groups"] for r in g["rules"]]


def documented_alerts() -> list[str]:
    """The alert expressions of ``deploy/focusloop-alerts.yml``."""
    return [str(r["expr"]) for r in alert_rules()]


def test_docs_show_the_shipped_alerts() -> None:
    # docs/operations.md shows each rule's name and expression, as the file has them
    text = (DOCS / "operations.md").read_text()
    blocks = re.findall(r"^```promql\n(.*?)^```", text, re.M | re.S)
    shown = {ln.strip() for b in blocks for ln in b.splitlines()}
    for rule in alert_rules():
        assert rule["alert"] in text, rule["alert"]
        assert str(rule["expr"]) in shown, rule["expr"]
        assert rule["labels"]["severity"] in {"warning", "critical"}


def target_labels() -> set[str]:
    """Labels Prometheus adds to every series of the job: instance, job, static labels."""
    job = prometheus_job()
    return {"instance", "job"} | {k for sc in job["static_configs"] for k in sc.get("labels", {})}


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_SELECTOR = re.compile(r"\b(focusloop_\w+)\s*(\{[^}]*\})?")
_HIST_QUANTILE = re.compile(
    r"histogram_quantile\(\s*[0-9.]+\s*,\s*sum\s+by\s*\(([^)]*)\)\s*\(\s*rate\(\s*(\w+)"
)


def promql_problems(expr: str, legend: str, scrape: Scrape, extra: set[str]) -> list[str]:
    """What is wrong with one dashboard or alert query against a real scrape.

    Metrics must be exported; label matchers, ``by (...)`` and legend labels
    must exist on them (or be added by Prometheus, ``extra``); ``rate``/
    ``increase`` only over counters and histogram series; ``histogram_quantile``
    only over a histogram's ``_bucket`` rate summed ``by (le)``.
    """
    bare = _STRING.sub('""', expr)
    problems: list[str] = []
    labels: set[str] = set(extra)
    for name, matchers in _SELECTOR.findall(bare):
        if name not in scrape.samples:
            problems.append(f"{name} is not exported")
            continue
        kind, have = scrape.samples[name]
        labels |= have
        for label in re.findall(r"(\w+)\s*(?:=~|!~|!=|=)", matchers):
            if label not in have | extra:
                problems.append(f"{name} has no label {label}")
    for fn, name in re.findall(r"\b(rate|irate|increase)\(\s*(\w+)", bare):
        kind, _ = scrape.samples.get(name, ("?", frozenset()))
        counter = kind == "counter" and name.endswith("_total")
        hist = kind == "histogram" and name.endswith(("_bucket", "_sum", "_count"))
        if not (counter or hist):
            problems.append(f"{fn}() over {name}, a {kind}")
    quantiles = _HIST_QUANTILE.findall(bare)
    if bare.count("histogram_quantile") != len(quantiles):
        problems.append("histogram_quantile not over sum by (...) (rate(...))")
    for by, name in quantiles:
        kind, _ = scrape.samples.get(name, ("?", frozenset()))
        if not (name.endswith("_bucket") and kind == "histogram"):
            problems.append(f"histogram_quantile over {name}, not a histogram's _bucket")
        if "le" not in {x.strip() for x in by.split(",")}:
            problems.append(f"histogram_quantile of {name} not summed by le")
    if bare.count("_bucket") != len(quantiles):
        problems.append("a _bucket series outside histogram_quantile")
    groups = [
        x.strip() for g in re.findall(r"\b(?:by|without)\s*\(([^)]*)\)", bare) for x in g.split(",")
    ]
    for label in groups:
        if label and label not in labels:
            problems.append(f"grouping by {label}, which no series of the query has")
    for label in re.findall(r"\{\{\s*(\w+)\s*\}\}", legend):
        if label not in (set(groups) | extra if groups else labels):
            problems.append(f"legend label {label} is not on the result")
    return [f"{expr}: {p}" for p in problems]


def test_dashboard_queries_match_the_daemons_metrics(shipped_run: ShippedRun) -> None:
    scrape, extra = shipped_run.scrape, target_labels()
    queries = dashboard_queries(dashboard())
    problems = [p for e, legend in queries for p in promql_problems(e, legend, scrape, extra)]
    assert not problems, "\n".join(problems)
    used = {n for e, _ in queries for n in re.findall(r"\bfocusloop_\w+", e)}
    # every panel the operators rely on is there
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


def test_documented_alerts_match_the_daemons_metrics(shipped_run: ShippedRun) -> None:
    scrape, extra = shipped_run.scrape, target_labels()
    alerts = documented_alerts()
    problems = [p for e in alerts for p in promql_problems(e, "", scrape, extra)]
    assert not problems, "\n".join(problems)
    # a job matcher names the job of deploy/prometheus.yml
    for expr in alerts:
        for job in re.findall(r'\bjob\s*=\s*"([^"]*)"', expr):
            assert job == JOB, expr


def test_documented_metrics_are_the_exported_ones(shipped_run: ShippedRun) -> None:
    exported = shipped_run.scrape.families
    assert {"focusloop_frames_rejected_total", "focusloop_model_info"} <= exported
    for doc in ("operations.md", "daemon.md"):
        text = (DOCS / doc).read_text()
        start, end = ("## Metrics", "\n## ") if doc == "daemon.md" else ("Metrics (`", "\n\n")
        assert start in text, f"docs/{doc} has no {start!r}"
        para = text[text.index(start) :]
        para = para[: para.find(end)]
        listed = set(re.findall(r"`(focusloop_\w+)", para))
        assert listed == exported, (doc, sorted(listed ^ exported))


def test_shipped_daemon_stops_cleanly_on_sigterm(shipped_run: ShippedRun) -> None:
    """What the unit expects: exit 0 (no restart) within TimeoutStopSec, state saved."""
    assert shipped_run.stop_rc == 0, shipped_run.log[-2000:]
    assert shipped_run.stop_s < unit_seconds("TimeoutStopSec")
    state = json.loads(shipped_run.state_file.read_text())
    assert {"offset_nm", "state", "update_seq"} <= state.keys()
    assert '"event": "stopped"' in shipped_run.log


def test_queries_and_config_pass_promtool(tmp_path: Path) -> None:
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool (Prometheus) is not installed")
    check = [promtool, "check", "config", str(DEPLOY / "prometheus.yml")]
    proc = subprocess.run(check, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # Grafana's variables as Grafana would fill them in; label_values() is Grafana's own
    grafana = {"$instance": ".*", "$__rate_interval": "1m", "$__range": "1h"}
    exprs = []
    for e, _ in dashboard_queries(dashboard()):
        if not e.startswith("label_values("):
            for var, value in grafana.items():
                e = e.replace(var, value)
            exprs.append(e)
    rules = [{"record": f"focusloop_check_{i}", "expr": e} for i, e in enumerate(exprs)]
    # JSON is YAML: no YAML writer needed
    path = tmp_path / "rules.yml"
    path.write_text(json.dumps({"groups": [{"name": "focusloop_checks", "rules": rules}]}))
    for rules_file in (path, DEPLOY / "focusloop-alerts.yml"):
        check = [promtool, "check", "rules", str(rules_file)]
        proc = subprocess.run(check, capture_output=True, text=True, timeout=60, check=False)
        assert proc.returncode == 0, proc.stdout + proc.stderr


def test_dashboard_is_a_grafana_dashboard() -> None:
    dash = dashboard()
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
