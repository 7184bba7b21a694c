"""A real Prometheus, with the project's own config and rules, scraping a run's exporter: every
dashboard query returns data. Also promtool's checks and unit tests of the rules, and that
every server started here listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import yaml
from prom_util import PROM_DIR, ROOT, query, render_config

from apex_pong.telemetry import dashboards
from apex_pong.telemetry.metric_specs import METRICS
from apex_pong.telemetry.promql import all_expressions, promql_metric_names

pytestmark = pytest.mark.integration

HISTOGRAMS = frozenset(s.name for s in METRICS if s.kind == "histogram")
# Stand-ins for Grafana's variables when a query is sent to Prometheus directly.
RATE_INTERVAL = "10s"
SMOOTHING = "30s"


def promtool(services, *args: str) -> subprocess.CompletedProcess:
    binary = services.require_binary("promtool")
    return subprocess.run([binary, *args], capture_output=True, text=True, cwd=PROM_DIR, timeout=60)


def test_promtool_check_config(services, tmp_path) -> None:
    """The project's prometheus.yml as is, but for the Ray token file: promtool wants it to exist,
    and it lives in Ray's temp dir (written by ray-head.sh), so it points at a stand-in here."""
    text = (PROM_DIR / "prometheus.yml").read_text()
    assert text.count("credentials_file: /tmp/ray/metrics_token") == 1
    (tmp_path / "metrics_token").write_text("0" * 64)
    text = text.replace("/tmp/ray/metrics_token", str(tmp_path / "metrics_token"))
    (tmp_path / "prometheus.yml").write_text(text)
    for rules in yaml.safe_load(text)["rule_files"]:
        shutil.copy(PROM_DIR / rules, tmp_path / rules)
    binary = services.require_binary("promtool")
    result = subprocess.run(
        [binary, "check", "config", "prometheus.yml"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=60,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_promtool_check_rules(services) -> None:
    result = promtool(services, "check", "rules", "rules.yml")
    assert result.returncode == 0, result.stdout + result.stderr


def test_promtool_rule_unit_tests(services) -> None:
    """deploy/prometheus/rules_test.yml: recording rules' values and when each alert fires."""
    result = promtool(services, "test", "rules", "rules_test.yml")
    assert result.returncode == 0, result.stdout + result.stderr


def substitute(expr: str, run: str) -> str:
    return (
        expr.replace("$__rate_interval", RATE_INTERVAL).replace("$smoothing", SMOOTHING).replace("$run", run)
    )


@pytest.fixture(scope="module")
def scraped(
    metrics_source: Any, start_prometheus: Any, services: Any, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Any, Any]:
    """Prometheus scraping the run, once it holds enough samples for every rate window."""
    prom = start_prometheus(render_config(metrics_source.target, tmp_path_factory.mktemp("sd")))
    services.wait_until(
        lambda: any(r["value"][1] == "1" for r in query(prom, 'up{job="apex-pong"}')),
        30,
        "the first successful scrape of the exporter",
    )
    # 12 scrapes cover the 10 s rate windows; the recording rules need two of them too.
    services.wait_until(
        lambda: (
            float(query(prom, "count_over_time(apex_learner_updates_total[1m])")[0]["value"][1]) >= 12
            and bool(query(prom, "run:apex_actor_env_steps:rate1m"))
        ),
        60,
        "12 scrapes and the first recording-rule results",
    )
    # A run reports its loss only once learning starts (NaN before): wait until the smoothing
    # window holds learner updates only, so smoothed panels are numbers.
    loss = f'avg_over_time(apex_learner_loss{{run="{metrics_source.run}"}}[{SMOOTHING}])'
    services.wait_until(
        lambda: any(math.isfinite(float(r["value"][1])) for r in query(prom, loss)),
        120,
        "a smoothing window of learner updates",
    )
    return prom, metrics_source


def _panel_problem(prom: Any, source: Any, expr: str) -> str | None:
    """Why one dashboard expression shows nothing now (None: it shows numbers)."""
    promql = substitute(expr, source.run)
    result = query(prom, promql)
    if not result:
        return f"empty result for {promql}"
    if promql_metric_names(expr, HISTOGRAMS) & source.not_applicable:
        return None
    values = [float(r["value"][1]) for r in result]
    if not any(math.isfinite(v) for v in values):
        return f"only {values} for {promql}"
    return None


def test_every_dashboard_query_returns_data(scraped: tuple[Any, Any]) -> None:
    """Every panel's query shows numbers. Some series move in bursts (an actor pulls weights
    every few hundred env steps, and a busy 2-core machine can go 10 s without one): a rate over
    a window with no new observation is NaN, so a query that shows nothing is asked again for up
    to a minute before it counts as a failure."""
    prom, source = scraped
    exprs = [
        (stem, title, expr)
        for stem in dashboards.DASHBOARDS
        for title, expr in all_expressions(dashboards.render(stem))
    ]
    assert len(exprs) >= 30
    pending = {(stem, title, expr): _panel_problem(prom, source, expr) for stem, title, expr in exprs}
    pending = {key: why for key, why in pending.items() if why}

    deadline = time.monotonic() + 60
    while pending and time.monotonic() < deadline:
        time.sleep(1.0)
        for key in list(pending):
            why = _panel_problem(prom, source, key[2])
            if why:
                pending[key] = why
            else:
                del pending[key]
    assert not pending, "\n".join(f"[{stem}] {title}: {why}" for (stem, title, _), why in pending.items())


def test_rules_load_and_evaluate(scraped: tuple[Any, Any]) -> None:
    prom, source = scraped
    with urllib.request.urlopen(f"{prom.url}/api/v1/rules", timeout=10) as resp:
        groups = json.load(resp)["data"]["groups"]
    rules = {rule["name"]: rule for group in groups for rule in group["rules"]}
    expected = yaml.safe_load((PROM_DIR / "rules.yml").read_text())["groups"]
    names = {r.get("record") or r.get("alert") for g in expected for r in g["rules"]}
    assert set(rules) == names
    for name, rule in rules.items():
        assert rule["health"] == "ok", (name, rule.get("lastError"))
    # A healthy run fires nothing.
    alerts = [rule for rule in rules.values() if rule["type"] == "alerting"]
    assert len(alerts) == 4
    assert all(rule.get("state", "inactive") == "inactive" for rule in alerts), alerts
    (steps,) = query(prom, f'run:apex_actor_env_steps:rate1m{{run="{source.run}"}}')
    assert float(steps["value"][1]) > 0
    assert steps["metric"]["algo"] == source.algo


def test_servers_listen_on_loopback_only(scraped: tuple[Any, Any], services: Any) -> None:
    prom, source = scraped
    prom_addrs = services.listening_addresses(pid=prom.proc.pid)
    assert prom_addrs == [f"127.0.0.1:{prom.port}"], prom_addrs
    exporter_addrs = services.listening_addresses(port=source.port)
    assert exporter_addrs == [f"127.0.0.1:{source.port}"], exporter_addrs


def test_redis_fixture_listens_on_loopback_only(redis_server: Any, redis_url: str, services: Any) -> None:
    """The `redis_url` fixture that the store's integration tests use."""
    import redis

    client = redis.Redis.from_url(redis_url)
    assert client.ping()
    client.set("apex:test", b"1")
    assert client.get("apex:test") == b"1"
    assert services.listening_addresses(pid=redis_server.proc.pid) == [f"127.0.0.1:{redis_server.port}"]


def test_training_dashboard_picture(scraped: tuple[Any, Any], tmp_path: Path) -> None:
    """dashboards/plot_from_prometheus.py draws the Training panels from the same queries.

    With APEX_PONG_DASHBOARD_PNG=path the picture is kept there (docs/img/ was made this way).
    """
    prom, source = scraped
    out = Path(os.environ.get("APEX_PONG_DASHBOARD_PNG") or tmp_path / "training.png")
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "dashboards" / "plot_from_prometheus.py"),
            "--prometheus",
            prom.url,
            "--run",
            source.run,
            "--minutes",
            "2",
            "--rate-interval",
            RATE_INTERVAL,
            "--smoothing",
            SMOOTHING,
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert out.stat().st_size > 10_000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
