"""Monitoring: deploy/prometheus (config, alert rules) and deploy/grafana (provisioning, dashboards).

* ``promtool check config|rules`` on the files as committed, and ``promtool test rules`` on each alert;
* every metric name in a dashboard or rule expression, and every ``bilivla_…`` name in README.md and
  docs/*.md, exists in the ``/metrics`` text of a real ``EdgeMetrics`` with its ``FlightRecorder``,
  ``ServerMetrics`` and the console's ``ConsoleAuth`` (so a renamed metric breaks this test, not a
  dashboard, an alert or the runbook in the OR);
* Debian's real Prometheus on loopback scrapes a running router + model server + edge ``--sim``
  with the template's jobs and relabelling, and answers our series, our rules and every dashboard query.

Needs ``prometheus`` and ``promtool`` (``scripts/install-prometheus.sh``, run by ``make setup``);
without them these tests fail, they do not skip.
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from apps.console_auth import REASONS as CONSOLE_REASON_NAMES
from edge_agent.metrics import MODE_VALUES, EdgeMetrics
from model_server.metrics import ServerMetrics
from services.domain import Action, ControlCommand, FallbackReason, Mode, Stage

ROOT = Path(__file__).resolve().parents[1]
PROMETHEUS_YML = ROOT / "deploy/prometheus/prometheus.yml"
RULES_YML = ROOT / "deploy/prometheus/rules.yml"
GRAFANA = ROOT / "deploy/grafana"
DASHBOARDS = sorted((GRAFANA / "dashboards").glob("*.json"))
DATASOURCES = GRAFANA / "provisioning/datasources/prometheus.yaml"
DASHBOARD_PROVIDERS = GRAFANA / "provisioning/dashboards/bilivla.yaml"

EDGE_JOB, SERVER_JOB = "bilivla-edge", "bilivla-server"
CONSOLE_JOB = "bilivla-console"
CONSOLE_REASONS = set(CONSOLE_REASON_NAMES)
# Series Prometheus makes itself, not our exporters.
PROMETHEUS_SERIES = {"up"}


def _tool(name: str) -> str:
    path = shutil.which(name) or (f"/usr/bin/{name}" if Path(f"/usr/bin/{name}").is_file() else None)
    if path is None:
        pytest.fail(
            f"{name} is not installed: run scripts/install-prometheus.sh (or `make setup`), which installs "
            "Debian's prometheus package (/usr/bin/prometheus and /usr/bin/promtool)",
            pytrace=False,
        )
    return path


def _promtool(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([_tool("promtool"), *args], cwd=cwd, capture_output=True, text=True, timeout=60)


# ---------------------------------------------------------------- PromQL expressions and their metrics

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|`[^`]*`')
_GRAFANA_VARIABLE = re.compile(r"\$\{[^}]*\}|\$\w+")
_MATCHERS = re.compile(r"\{[^}]*\}")
_RANGE = re.compile(r"\[[^\]]*\]")
_GROUPING = re.compile(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)")
_OFFSET = re.compile(r"\boffset\s+-?\w+")
_IDENTIFIER = re.compile(r"(?<![\w.:])([A-Za-z_:][\w:]*)(\s*\()?")
# Keywords and operators that look like names; functions and aggregations are told by their "(".
_PROMQL_WORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and", "or", "unless"}
_PROMQL_WORDS |= {"offset", "inf", "nan", "start", "end"}


def metric_names(expr: str) -> set[str]:
    """The metric (series) names an expression selects, e.g. ``…_bucket`` in a histogram_quantile."""
    text = _STRING.sub('""', expr)
    text = _GRAFANA_VARIABLE.sub("", text)
    text = _MATCHERS.sub("", text)
    text = _RANGE.sub("", text)
    text = _GROUPING.sub("", text)
    text = _OFFSET.sub("", text)
    names = set()
    for m in _IDENTIFIER.finditer(text):
        name, call = m.group(1), m.group(2)
        if not call and name.lower() not in _PROMQL_WORDS:
            names.add(name)
    return names


def label_equalities(expr: str, label: str) -> set[str]:
    """Values ``label="…"`` is matched to (exact matches only)."""
    return set(re.findall(rf'\b{label}\s*=\s*"([^"]*)"', expr))


def _variable_expr(query: Any) -> str | None:
    """A Grafana query variable's PromQL: ``label_values(EXPR, label)`` → EXPR, ``query_result(EXPR)`` → EXPR."""
    text = query.get("query", "") if isinstance(query, dict) else str(query)
    if m := re.fullmatch(r"\s*label_values\((.+),\s*\w+\s*\)\s*", text):
        return m.group(1)
    if m := re.fullmatch(r"\s*query_result\((.+)\)\s*", text):
        return m.group(1)
    return None


def _walk(node: Any) -> Iterator[dict[str, Any]]:
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _walk(value)
    elif isinstance(node, list):
        for item in node:
            yield from _walk(item)


def dashboard_expressions(dashboard: dict[str, Any]) -> list[tuple[str, str]]:
    """(where, PromQL) of every panel target, annotation and query variable of a dashboard."""
    out = [(f"panel {p.get('title')!r}", expr) for p in _panels(dashboard) for expr in _panel_exprs(p)]
    annotations = dashboard.get("annotations", {}).get("list", [])
    out += [(f"annotation {a.get('name')!r}", a["expr"]) for a in annotations if "expr" in a]
    for variable in dashboard.get("templating", {}).get("list", []):
        if variable.get("type") == "query" and (expr := _variable_expr(variable.get("query"))):
            out.append((f"variable ${variable['name']}", expr))
    return out


def _panel_exprs(panel: dict[str, Any]) -> list[str]:
    return [t["expr"] for t in panel.get("targets", []) if "expr" in t]


def _panels(dashboard: dict[str, Any]) -> Iterator[dict[str, Any]]:
    for panel in dashboard["panels"]:
        yield panel
        yield from panel.get("panels", [])


def rule_expressions() -> list[tuple[str, str]]:
    rules = yaml.safe_load(RULES_YML.read_text())
    return [(r.get("alert") or r["record"], r["expr"]) for g in rules["groups"] for r in g["rules"]]


def all_expressions() -> list[tuple[str, str]]:
    out = [(f"rules.yml {name}", expr) for name, expr in rule_expressions()]
    for path in DASHBOARDS:
        out += [(f"{path.name} {where}", expr) for where, expr in dashboard_expressions(json.loads(path.read_text()))]
    return out


def _registries() -> list[CollectorRegistry]:
    """The edge's (with its recorder), the server's and the console's registries, one observation on
    every metric that has labels and does not start its series at 0 itself."""
    from apps.console import refused_commands
    from apps.console_auth import ConsoleAuth
    from edge_agent.config import RecorderConfig
    from edge_agent.recorder import FlightRecorder

    edge = EdgeMetrics(CollectorRegistry(), deadline_s=0.25)
    FlightRecorder(RecorderConfig(directory="/nonexistent"), "cart", edge.registry)  # never started: no I/O
    edge.decision_latency.observe(0.1)
    edge.fallbacks.labels(reason=FallbackReason.DEADLINE_MISS.value).inc()
    edge.actions.labels(action=Action.FORWARD.value).inc()
    edge.discarded_replies.labels(reason=FallbackReason.MALFORMED.value).inc()
    edge.drive_faults.labels(node="3", kind="state").inc()
    edge.steps.inc()
    server = ServerMetrics(CollectorRegistry())
    server.e2e_latency.observe(0.05)
    server.requests.labels(outcome="ok").inc()
    server.model_info.info({"name": "reference", "version": "0", "digest": "sha256:0"})
    console = CollectorRegistry()
    ConsoleAuth("token", console, session_s=1, secure=False)  # its counters start at 0 for every reason
    refused_commands(console)  # so do these
    return [edge.registry, server.registry, console]


def exported_series() -> set[str]:
    """Sample names of our /metrics text."""
    names = set()
    for registry in _registries():
        for family in text_string_to_metric_families(generate_latest(registry).decode()):
            names |= {sample.name for sample in family.samples}
    return names


def exported_families() -> set[str]:
    """Metric names as documented: families (``…_seconds``, ``bilivla_server_model``) and samples."""
    names = exported_series()
    for registry in _registries():
        names |= {family.name for family in text_string_to_metric_families(generate_latest(registry).decode())}
    return names


def missing_metrics(expressions: list[tuple[str, str]], exported: set[str]) -> list[str]:
    return [
        f"{where}: {name}"
        for where, expr in expressions
        for name in sorted(metric_names(expr))
        if name not in exported and name not in PROMETHEUS_SERIES
    ]


@pytest.mark.parametrize(
    ("expr", "names"),
    [
        (
            "histogram_quantile(0.99, sum by (cart, le) "
            '(rate(bilivla_edge_decision_latency_seconds_bucket{cart=~"$cart"}[$__rate_interval])))',
            {"bilivla_edge_decision_latency_seconds_bucket"},
        ),
        (
            'sum(rate(a_total{reason="deadline_miss"}[5m])) by (cart) / sum without (outcome) (rate(b_total[5m])) > 1',
            {"a_total", "b_total"},
        ),
        ("count by (job, server) (count_over_time(bilivla_server_model_info[15m])) > 1", {"bilivla_server_model_info"}),
        ('up{job="bilivla-server"} == 0', {"up"}),
        ("1e3 * rate(x_sum[1m] offset 5m) / on (cart) group_left (le) y_count unless z", {"x_sum", "y_count", "z"}),
        ('label_replace(m, "dst", "$1", "src", "(.*)") and bool n', {"m", "n"}),
    ],
)
def test_metric_names_of_an_expression(expr: str, names: set[str]) -> None:
    assert metric_names(expr) == names


def test_the_metric_check_catches_a_wrong_name() -> None:
    exported = exported_series()
    wrong = [
        ("typo", "sum(rate(bilivla_edge_fallbacks_total[5m]))"),
        ("histogram without suffix", "histogram_quantile(0.5, rate(bilivla_edge_decision_latency_seconds[5m]))"),
        ("counter without _total", "rate(bilivla_server_requests[5m])"),
        ("right", 'rate(bilivla_server_requests_total{outcome="ok"}[5m])'),
    ]
    assert missing_metrics(wrong, exported) == [
        "typo: bilivla_edge_fallbacks_total",
        "histogram without suffix: bilivla_edge_decision_latency_seconds",
        "counter without _total: bilivla_server_requests",
    ]


def test_every_dashboard_and_rule_metric_is_exported() -> None:
    expressions = all_expressions()
    assert len(expressions) > 30, "the dashboards or rules lost their queries"
    assert not missing_metrics(expressions, exported_series())


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_DOC_METRIC = re.compile(r"\bbilivla_[a-z0-9_]+")


def test_every_metric_the_docs_name_is_exported() -> None:
    exported = exported_families()
    named = {(path.name, m) for path in DOCS for m in _DOC_METRIC.findall(path.read_text())}
    assert {m for _, m in named} >= {"bilivla_edge_recorder_alarm", "bilivla_edge_fallback_total"}
    assert sorted(f"{where}: {m}" for where, m in named if m not in exported) == []


def test_the_doc_check_catches_a_wrong_name() -> None:
    assert "bilivla_edge_recorder_disk_alarm" not in exported_families()  # the name the docs used to give


def test_label_values_in_expressions_are_ours() -> None:
    reasons = {r.value for r in FallbackReason}
    actions = {a.value for a in Action}
    for where, expr in all_expressions():
        assert label_equalities(expr, "reason") <= reasons | CONSOLE_REASONS, where
        for alternatives in re.findall(r'\breason\s*=~\s*"([^"]*)"', expr):
            assert set(alternatives.split("|")) <= reasons, where
        assert label_equalities(expr, "action") <= actions, where
        assert label_equalities(expr, "job") <= {EDGE_JOB, SERVER_JOB, CONSOLE_JOB}, where


# ---------------------------------------------------------------- Grafana provisioning and dashboards


def test_dashboards_cover_the_issue_and_use_the_provisioned_datasource() -> None:
    datasource = yaml.safe_load(DATASOURCES.read_text())["datasources"][0]
    assert datasource["type"] == "prometheus"
    # $__rate_interval needs Grafana to know the scrape interval.
    assert (
        datasource["jsonData"]["timeInterval"]
        == yaml.safe_load(PROMETHEUS_YML.read_text())["global"]["scrape_interval"]
    )
    provider = yaml.safe_load(DASHBOARD_PROVIDERS.read_text())["providers"][0]
    assert provider["type"] == "file" and provider["options"]["path"].startswith("/")
    assert DASHBOARDS, "no dashboards in deploy/grafana/dashboards"
    used: set[str] = set()
    uids = set()
    for path in DASHBOARDS:
        dashboard = json.loads(path.read_text())
        assert dashboard["uid"] not in uids
        uids.add(dashboard["uid"])
        for node in _walk(dashboard):
            ds = node.get("datasource")
            if isinstance(ds, dict) and ds.get("type") == "prometheus":
                assert ds["uid"] == datasource["uid"], f"{path.name}: {node.get('title')}"
        ids = [p["id"] for p in _panels(dashboard)]
        assert len(ids) == len(set(ids)), f"{path.name}: duplicate panel ids"
        for _where, expr in dashboard_expressions(dashboard):
            used |= metric_names(expr)
    # The issue's panels: latency quantiles and heatmap, deadline misses and fallbacks, actions, server
    # queue/prefill/decode, batch size, model version timeline.
    assert {
        "bilivla_edge_decision_latency_seconds_bucket",
        "bilivla_edge_fallback_total",
        "bilivla_edge_actions_total",
        "bilivla_server_request_queue_time_seconds_bucket",
        "bilivla_server_request_prefill_time_seconds_bucket",
        "bilivla_server_request_decode_time_seconds_bucket",
        "bilivla_server_batch_size_bucket",
        "bilivla_server_model_info",
    } <= used
    panels = {p["title"]: p for path in DASHBOARDS for p in _panels(json.loads(path.read_text()))}
    assert panels["Decision latency heatmap"]["type"] == "heatmap"
    assert panels["Model version timeline"]["type"] == "state-timeline"
    assert any("histogram_quantile(0.99" in e for e in _panel_exprs(panels["Decision latency p50 / p95 / p99"]))
    assert any('reason="deadline_miss"' in e for e in _panel_exprs(panels["Deadline misses (share of decisions)"]))
    assert any("by (cart, reason)" in e for e in _panel_exprs(panels["Fallbacks by reason"]))
    # Per cart: a row repeated over the cart variable, and the mode panel's mapping is the exporter's.
    assert any(p.get("repeat") == "cart" for p in panels.values())
    mapping = panels["Supervisor mode"]["fieldConfig"]["defaults"]["mappings"][0]["options"]
    assert {k: v["text"] for k, v in mapping.items()} == {str(v): m.value for m, v in MODE_VALUES.items()}


# ---------------------------------------------------------------- promtool


def test_promtool_accepts_the_config_and_the_rules() -> None:
    config = _promtool("check", "config", str(PROMETHEUS_YML))
    assert config.returncode == 0, config.stdout + config.stderr
    rules = _promtool("check", "rules", str(RULES_YML))
    assert rules.returncode == 0, rules.stdout + rules.stderr
    template = yaml.safe_load(PROMETHEUS_YML.read_text())
    assert [job["job_name"] for job in template["scrape_configs"]] == [EDGE_JOB, SERVER_JOB]
    names = {name for name, _ in rule_expressions()}
    assert {
        "BiliVLAServerDown",
        "BiliVLADecisionDeadlineMisses",
        "BiliVLAFallbackRate",
        "BiliVLAFormatFailures",
        "BiliVLAModelVersionChanged",
        "BiliVLAFaultLatched",
        "BiliVLADriveFault",
        "BiliVLACanErrors",
        "BiliVLAWallContacts",
        "BiliVLARecorderAlarm",
        "BiliVLAServerAuthFailures",
        "BiliVLAConsoleAuthFailures",
        "BiliVLAWallContactLimit",
        "BiliVLADriveFaultByNode",
    } <= names
    # The fault alert compares the mode gauge with the exporter's number for FAULT.
    (fault,) = [expr for name, expr in rule_expressions() if name == "BiliVLAFaultLatched"]
    assert re.search(r"bilivla_edge_mode\)\s*==\s*(\d+)", fault).group(1) == str(MODE_VALUES[Mode.FAULT])  # type: ignore[union-attr]


def _series(metric: str, values: str, **labels: str) -> dict[str, str]:
    body = ", ".join(f'{k}="{v}"' for k, v in labels.items())
    return {"series": f"{metric}{{{body}}}", "values": values}


def _alert(severity: str, **labels: str) -> dict[str, Any]:
    return {"exp_labels": {"severity": severity, **labels}}


def test_alerts_fire_when_they_should(tmp_path: Path) -> None:
    """promtool's rule unit tests on synthetic series. The annotations are stripped from a copy of
    rules.yml, so the test pins expressions, ``for`` and labels (promtool check rules parses the templates)."""
    rules = yaml.safe_load(RULES_YML.read_text())
    for group in rules["groups"]:
        for rule in group["rules"]:
            rule.pop("annotations", None)
    (tmp_path / "rules.yml").write_text(yaml.safe_dump(rules))
    edge = {"job": EDGE_JOB}
    server = {"job": SERVER_JOB}
    a = {**edge, "instance": "cart-a:9101", "cart": "cart-a"}
    b = {**edge, "instance": "cart-b:9101", "cart": "cart-b"}
    c = {**edge, "instance": "cart-c:9101", "cart": "cart-c"}
    gpu1 = {**server, "instance": "gpu-1:9102", "server": "gpu-1"}
    gpu2 = {**server, "instance": "gpu-2:9102", "server": "gpu-2"}
    console_a = {"job": CONSOLE_JOB, "instance": "cart-a:8090", "cart": "cart-a"}
    # 15 s samples: 60 decisions per sample (4 Hz). Cart a misses 10 % (alert), cart b falls back on
    # wall contact for 33 % (fallback alert, no deadline alert), cart c misses 1.7 % (nothing).
    edge_series = [
        _series("bilivla_edge_steps_total", "0+60x40", **a),
        _series("bilivla_edge_fallback_total", "0+6x40", reason=FallbackReason.DEADLINE_MISS.value, **a),
        _series("bilivla_edge_steps_total", "0+60x40", **b),
        _series("bilivla_edge_fallback_total", "0+20x40", reason=FallbackReason.WALL_CONTACT_LOCAL.value, **b),
        _series("bilivla_edge_steps_total", "0+60x40", **c),
        _series("bilivla_edge_fallback_total", "0+1x40", reason=FallbackReason.DEADLINE_MISS.value, **c),
        _series("up", "1x40", **a),
        # Safety: cart a latches a fault at 150 s; cart b's drive faults at 150 s (and b backs off the
        # wall all the time, above); cart c has CAN errors from 300 s and a recorder alarm from 150 s.
        _series("bilivla_edge_mode", f"1x10 {MODE_VALUES[Mode.FAULT]}x30", **a),
        _series("bilivla_edge_fallback_total", "0x10 1x30", reason=FallbackReason.DRIVE_FAULT.value, **b),
        _series("bilivla_edge_can_errors_total", "0x20 3x20", **c),
        _series("bilivla_edge_recorder_alarm", "0x10 1x30", **c),
        # Access: wrong tokens from 150 s, one per 15 s, at gpu-2's API and at cart a's console.
        _series("bilivla_server_auth_failures_total", "0x10 0+1x30", route="inference", reason="wrong", **gpu2),
        _series("bilivla_console_auth_failures_total", "0x10 0+1x30", reason="wrong_token", **console_a),
        # Cart a latches the wall-contact limit at 2m15s; cart b's drive 3 falls silent at the same time.
        _series("bilivla_edge_fallback_total", "0x8 1x31", reason=FallbackReason.WALL_CONTACT_LIMIT.value, **a),
        _series("bilivla_edge_fallback_total", "0x40", reason=FallbackReason.WALL_CONTACT_LIMIT.value, **b),
        _series("bilivla_edge_drive_faults_total", "0x8 1x31", node="3", kind="heartbeat", **b),
        _series("bilivla_edge_drive_faults_total", "0x40", node="3", kind="heartbeat", **a),
    ]
    server_series = [
        # gpu-1 stops answering at 30 s; gpu-2 answers, with 5 % format failures.
        _series("up", "1 1 0x40", **gpu1),
        _series("up", "1x40", **gpu2),
        _series("bilivla_server_requests_total", "0+100x40", outcome="ok", **gpu2),
        _series("bilivla_server_format_failures_total", "0+5x40", **gpu2),
    ]
    # 1 min samples: gpu-1 switches from 1.0 to 1.1 at 21 min (a new Info series); gpu-2 keeps 1.0.
    info = "bilivla_server_model_info"
    model_series = [
        _series(info, "1x20 _x40", name="bilivla", version="1.0", digest="sha256:aa", **gpu1),
        _series(info, "_x21 1x40", name="bilivla", version="1.1", digest="sha256:bb", **gpu1),
        _series(info, "1x61", name="bilivla", version="1.0", digest="sha256:aa", **gpu2),
    ]
    tests = {
        "rule_files": ["rules.yml"],
        "evaluation_interval": "15s",
        "tests": [
            {
                "interval": "15s",
                "input_series": edge_series + server_series,
                "alert_rule_test": [
                    {"eval_time": "15s", "alertname": "BiliVLAServerDown", "exp_alerts": []},
                    {"eval_time": "2m", "alertname": "BiliVLAServerDown", "exp_alerts": [_alert("critical", **gpu1)]},
                    {"eval_time": "2m", "alertname": "BiliVLAEdgeDown", "exp_alerts": []},
                    {
                        "eval_time": "5m",
                        "alertname": "BiliVLADecisionDeadlineMisses",
                        "exp_alerts": [_alert("warning", **a)],
                    },
                    {"eval_time": "8m", "alertname": "BiliVLAFallbackRate", "exp_alerts": [_alert("warning", **b)]},
                    {"eval_time": "2m", "alertname": "BiliVLAWallContactLimit", "exp_alerts": []},
                    {
                        "eval_time": "3m",
                        "alertname": "BiliVLAWallContactLimit",
                        "exp_alerts": [_alert("critical", **a)],
                    },
                    # Five minutes on, the window no longer holds the increase (the cart's mode still shows it).
                    {"eval_time": "9m", "alertname": "BiliVLAWallContactLimit", "exp_alerts": []},
                    {"eval_time": "2m", "alertname": "BiliVLADriveFaultByNode", "exp_alerts": []},
                    {
                        "eval_time": "3m",
                        "alertname": "BiliVLADriveFaultByNode",
                        "exp_alerts": [_alert("critical", node="3", kind="heartbeat", **b)],
                    },
                    {
                        "eval_time": "8m",
                        "alertname": "BiliVLAFormatFailures",
                        "exp_alerts": [_alert("warning", **gpu2)],
                    },
                    {"eval_time": "2m", "alertname": "BiliVLAFaultLatched", "exp_alerts": []},
                    {"eval_time": "3m", "alertname": "BiliVLAFaultLatched", "exp_alerts": [_alert("critical", **a)]},
                    {"eval_time": "2m", "alertname": "BiliVLADriveFault", "exp_alerts": []},
                    {"eval_time": "3m", "alertname": "BiliVLADriveFault", "exp_alerts": [_alert("critical", **b)]},
                    {"eval_time": "9m", "alertname": "BiliVLADriveFault", "exp_alerts": []},  # 5 min without one
                    {"eval_time": "4m", "alertname": "BiliVLACanErrors", "exp_alerts": []},
                    {"eval_time": "6m", "alertname": "BiliVLACanErrors", "exp_alerts": [_alert("warning", **c)]},
                    {"eval_time": "8m", "alertname": "BiliVLAWallContacts", "exp_alerts": [_alert("warning", **b)]},
                    {"eval_time": "3m", "alertname": "BiliVLARecorderAlarm", "exp_alerts": []},
                    {"eval_time": "4m", "alertname": "BiliVLARecorderAlarm", "exp_alerts": [_alert("warning", **c)]},
                    {"eval_time": "2m", "alertname": "BiliVLAServerAuthFailures", "exp_alerts": []},
                    {
                        "eval_time": "5m",
                        "alertname": "BiliVLAServerAuthFailures",
                        "exp_alerts": [_alert("warning", **gpu2)],
                    },
                    {
                        "eval_time": "5m",
                        "alertname": "BiliVLAConsoleAuthFailures",
                        "exp_alerts": [_alert("warning", **console_a)],
                    },
                ],
            },
            {
                "interval": "1m",
                "input_series": model_series,
                "alert_rule_test": [
                    {"eval_time": "10m", "alertname": "BiliVLAModelVersionChanged", "exp_alerts": []},
                    {
                        "eval_time": "25m",
                        "alertname": "BiliVLAModelVersionChanged",
                        "exp_alerts": [_alert("info", **gpu1)],
                    },
                    # 15 minutes after the change only 1.1 is in the window: resolved.
                    {"eval_time": "45m", "alertname": "BiliVLAModelVersionChanged", "exp_alerts": []},
                ],
            },
        ],
    }
    (tmp_path / "tests.yml").write_text(yaml.safe_dump(tests))
    result = _promtool("test", "rules", "tests.yml", cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr


# ---------------------------------------------------------------- the real Prometheus against the real stack

CART = "prom-cart"
# The test needs decisions, not video: a 10 fps simulated camera leaves the shared CPUs to the rest,
# and a 0.5 s frame-age limit keeps a starved scheduler from faulting the cart on a stale frame.
LIGHT_CAMERA = ["--set", "camera.fps=10", "--set", "camera.max_frame_age_s=0.5"]


@dataclass
class Stack:
    prometheus: httpx.Client
    logs: Path

    def query(self, expr: str) -> dict[str, Any]:
        reply = self.prometheus.get("/api/v1/query", params={"query": expr})
        body: dict[str, Any] = reply.json()
        assert reply.status_code == 200 and body["status"] == "success", f"{expr}: {reply.text}"
        return body

    def vector(self, expr: str) -> list[dict[str, Any]]:
        result: list[dict[str, Any]] = self.query(expr)["data"]["result"]
        return result

    def eventually(self, what: str, check: Callable[[], bool], timeout_s: float = 60.0) -> None:
        end = time.monotonic() + timeout_s
        while not check():
            if time.monotonic() > end:
                tails = "\n".join(
                    f"--- {log.name}\n" + "\n".join(log.read_text(errors="replace").splitlines()[-15:])
                    for log in sorted(self.logs.glob("*.log"))
                )
                pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}\n{tails}")
            time.sleep(0.5)


def prometheus_config(edge_port: int, server_port: int) -> dict[str, Any]:
    """The template with loopback targets and a 1 s scrape: its jobs, relabelling and rules as they are.
    The edge target carries its cart label; the server target has none, so relabelling names it."""
    config: dict[str, Any] = yaml.safe_load(PROMETHEUS_YML.read_text())
    config["global"].update(scrape_interval="1s", scrape_timeout="1s", evaluation_interval="1s")
    config["rule_files"] = [str(RULES_YML)]
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    jobs[EDGE_JOB]["static_configs"] = [{"targets": [f"127.0.0.1:{edge_port}"], "labels": {"cart": CART}}]
    jobs[SERVER_JOB]["static_configs"] = [{"targets": [f"127.0.0.1:{server_port}"]}]
    return config


@contextlib.contextmanager
def _prometheus(config: dict[str, Any], workdir: Path) -> Iterator[httpx.Client]:
    from services.processes import free_port, wait_port

    binary = _tool("prometheus")
    path = workdir / "prometheus.yml"
    path.write_text(yaml.safe_dump(config))
    check = _promtool("check", "config", str(path))
    assert check.returncode == 0, check.stdout + check.stderr
    port = free_port()
    with open(workdir / "logs" / "prometheus.log", "wb") as log:
        proc = subprocess.Popen(
            [
                binary,
                f"--config.file={path}",
                f"--storage.tsdb.path={workdir / 'tsdb'}",
                f"--web.listen-address=127.0.0.1:{port}",
                "--storage.tsdb.retention.time=1h",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            try:
                wait_port(port, 30.0, proc)
            except (RuntimeError, TimeoutError) as exc:
                pytest.fail(f"prometheus did not start ({exc}):\n{(workdir / 'logs' / 'prometheus.log').read_text()}")
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as client:
                yield client
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Router, model server (HTTP /metrics), edge --sim (/metrics) and Prometheus, all on loopback;
    the cart is instructed (entry navigation) and enabled so decisions flow."""
    from apps.demo import SIM_CAN_ARGS
    from services.config import ZenohConfig
    from services.operator import CartLink
    from services.processes import ProcessGroup, free_port, wait_port
    from services.wire import STAGE_TO_PB
    from services.zenoh_session import open_session
    from tests.trust import server_keys_file, signing_args

    _tool("prometheus")  # fail before starting anything
    workdir = tmp_path_factory.mktemp("monitoring")
    logs = workdir / "logs"
    router_port, server_port, edge_port = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    with ProcessGroup(logs) as procs:
        router = procs.start("router", ["router", "--listen", endpoint])
        wait_port(router_port, 30.0, router)
        serve = ["serve", "--connect", endpoint, "--server-id", "prom-server", "--http-port", str(server_port)]
        server = procs.start("server", [*serve, *signing_args()])
        edge_args = ["--cart-id", CART, "--connect", endpoint, "--step-hz", "4", "--deadline", "0.2"]
        edge_args += ["--set", f"trust.server_keys_file={server_keys_file(['prom-server'])}"]
        edge_args += ["--metrics-port", str(edge_port), *SIM_CAN_ARGS, *LIGHT_CAMERA]
        edge = procs.start("edge", ["edge", "--sim", "--sim-seed", "7", *edge_args])
        config = prometheus_config(edge_port, server_port)
        with _prometheus(config, workdir) as client:
            wait_port(server_port, 60.0, server)
            wait_port(edge_port, 60.0, edge)
            session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
            link = CartLink(session, CART, operator_id="test-monitoring")
            try:
                assert link.wait_alive(30.0), "the edge agent did not come up: see its log"
                link.send_stage(Stage.ENTRY_NAVIGATION)
                wanted = STAGE_TO_PB[Stage.ENTRY_NAVIGATION]
                assert link.wait_for(lambda s: s.stage == wanted, 10.0) is not None, "the edge did not take the stage"
                link.send_control(ControlCommand.ENABLE, "monitoring test")
                yield Stack(client, logs)
            finally:
                link.send_control(ControlCommand.PAUSE, "monitoring test done")
                link.close()
                session.close()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_prometheus_scrapes_our_series(stack: Stack) -> None:
    edge = f'job="{EDGE_JOB}", cart="{CART}"'

    def decisions_counted() -> bool:
        return any(
            float(s["value"][1]) > 0 for s in stack.vector(f"bilivla_edge_decision_latency_seconds_count{{{edge}}}")
        )

    def requests_ok() -> bool:
        series = stack.vector(f'bilivla_server_requests_total{{job="{SERVER_JOB}", outcome="ok"}}')
        return any(float(s["value"][1]) > 0 for s in series)

    stack.eventually("the edge's decision latency count > 0 in Prometheus", decisions_counted)
    stack.eventually("the server's ok requests > 0 in Prometheus", requests_ok)
    up = {s["metric"]["job"]: s for s in stack.vector("up")}
    assert set(up) == {EDGE_JOB, SERVER_JOB} and all(s["value"][1] == "1" for s in up.values())
    # The edge target's own cart label; the server target had none, so relabelling named it by host.
    assert up[EDGE_JOB]["metric"]["cart"] == CART
    assert up[SERVER_JOB]["metric"]["server"] == "127.0.0.1"
    (model,) = stack.vector(f'bilivla_server_model_info{{job="{SERVER_JOB}"}}')
    assert model["value"][1] == "1"
    assert all(model["metric"].get(label) for label in ("name", "version", "digest")), model
    assert stack.vector(f"bilivla_edge_actions_total{{{edge}}}"), "no actions reached the drives"


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_prometheus_loads_and_evaluates_our_rules(stack: Stack) -> None:
    wanted = {name for name, _ in rule_expressions()}

    def evaluated() -> bool:
        groups = stack.prometheus.get("/api/v1/rules").json()["data"]["groups"]
        rules = {r["name"]: r for g in groups for r in g["rules"]}
        return set(rules) == wanted and all(r["health"] == "ok" for r in rules.values())

    stack.eventually("our rules loaded and evaluated without error", evaluated, timeout_s=30.0)
    alerts = stack.prometheus.get("/api/v1/alerts").json()["data"]["alerts"]
    firing = [a["labels"]["alertname"] for a in alerts if a["state"] == "firing"]
    assert "BiliVLAServerDown" not in firing and "BiliVLAModelVersionChanged" not in firing, alerts


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_every_dashboard_query_runs_in_prometheus(stack: Stack) -> None:
    """Grafana's variables replaced as Grafana would ($cart: All, $__rate_interval: a few scrapes)."""
    stack.eventually(
        "three scrapes of the edge", lambda: bool(stack.vector(f'count_over_time(up{{job="{EDGE_JOB}"}}[1m]) >= 3'))
    )
    empty = []
    for where, expr in all_expressions():
        promql = re.sub(r"\$__(rate_)?interval|\$__range", "1m", expr)
        promql = _GRAFANA_VARIABLE.sub(".*", promql)
        if not stack.vector(promql) and "latency" in where.lower():
            empty.append(where)
    assert not empty, f"latency panels without data: {empty}"
