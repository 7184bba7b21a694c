"""A real Prometheus, with the project's own config and rules, scraping a run's exporter: every
dashboard query returns data. Also promtool's checks and unit tests of the rules, and that
every server started here listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import yaml

from apex_pong.telemetry import dashboards
from apex_pong.telemetry.metrics import METRICS

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
PROM_DIR = ROOT / "deploy" / "prometheus"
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
        [binary, "check", "config", "prometheus.yml"], capture_output=True, text=True, cwd=tmp_path,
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


def render_config(source: Any, workdir: Path) -> str:
    """The project's prometheus.yml with local targets, a 1 s scrape and the real rules file."""
    config = yaml.safe_load((PROM_DIR / "prometheus.yml").read_text())
    config["global"].update(scrape_interval="1s", evaluation_interval="1s", scrape_timeout="1s")
    config["rule_files"] = [str(PROM_DIR / f) for f in config["rule_files"]]
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    assert set(jobs) == {"apex-pong", "ray"}, "update this test with the new scrape jobs"
    jobs["apex-pong"]["static_configs"] = [{"targets": [source.target]}]
    # No Ray cluster here: an empty service-discovery file in Ray's format.
    sd_file = workdir / "prom_metrics_service_discovery.json"
    sd_file.write_text("[]\n")
    jobs["ray"]["file_sd_configs"] = [{"files": [str(sd_file)]}]
    return yaml.safe_dump(config, sort_keys=False)


def query(prom: Any, expr: str) -> list[dict[str, Any]]:
    url = f"{prom.url}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as resp:
        body = json.load(resp)
    assert body["status"] == "success", (expr, body)
    return body["data"]["result"]


def substitute(expr: str, run: str) -> str:
    return (
        expr.replace("$__rate_interval", RATE_INTERVAL)
        .replace("$smoothing", SMOOTHING)
        .replace("$run", run)
    )


@pytest.fixture(scope="module")
def scraped(
    metrics_source: Any, start_prometheus: Any, services: Any, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Any, Any]:
    """Prometheus scraping the run, once it holds enough samples for every rate window."""
    prom = start_prometheus(render_config(metrics_source, tmp_path_factory.mktemp("sd")))
    services.wait_until(
        lambda: any(r["value"][1] == "1" for r in query(prom, 'up{job="apex-pong"}')),
        30, "the first successful scrape of the exporter",
    )
    # 12 scrapes cover the 10 s rate windows; the recording rules need two of them too.
    services.wait_until(
        lambda: float(query(prom, "count_over_time(apex_learner_updates_total[1m])")[0]["value"][1]) >= 12
        and bool(query(prom, "run:apex_actor_env_steps:rate1m")),
        60, "12 scrapes and the first recording-rule results",
    )
    # A run reports its loss only once learning starts (NaN before): wait until the smoothing
    # window holds learner updates only, so smoothed panels are numbers.
    loss = f'avg_over_time(apex_learner_loss{{run="{metrics_source.run}"}}[{SMOOTHING}])'
    services.wait_until(
        lambda: any(math.isfinite(float(r["value"][1])) for r in query(prom, loss)),
        120, "a smoothing window of learner updates",
    )
    return prom, metrics_source


def test_every_dashboard_query_returns_data(scraped: tuple[Any, Any]) -> None:
    prom, source = scraped
    failures = []
    checked = 0
    for stem in dashboards.DASHBOARDS:
        for title, expr in dashboards.all_expressions(dashboards.render(stem)):
            promql = substitute(expr, source.run)
            result = query(prom, promql)
            checked += 1
            if not result:
                failures.append(f"[{stem}] {title}: empty result for {promql}")
                continue
            names = dashboards.promql_metric_names(expr, HISTOGRAMS)
            if names & source.not_applicable:
                continue
            values = [float(r["value"][1]) for r in result]
            if not any(math.isfinite(v) for v in values):
                failures.append(f"[{stem}] {title}: only {values} for {promql}")
    assert checked >= 30
    assert not failures, "\n".join(failures)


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
        [sys.executable, str(ROOT / "dashboards" / "plot_from_prometheus.py"), "--prometheus", prom.url,
         "--run", source.run, "--minutes", "2", "--rate-interval", RATE_INTERVAL, "--smoothing", SMOOTHING,
         "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert out.stat().st_size > 10_000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ray_head_entrypoint_and_ray_metrics_through_service_discovery(
    start_prometheus: Any, services: Any, metrics_source: Any
) -> None:
    """deploy/entrypoints/ray-head.sh on localhost: Ray comes up, writes its service-discovery
    file where prometheus.yml's `ray` job looks, Prometheus scrapes Ray's nodes through it,
    and SIGTERM stops the script and its Ray node."""
    ray_bin = Path(sys.executable).with_name("ray")
    if not ray_bin.exists():
        pytest.skip(f"no 'ray' next to {sys.executable}: pip install 'ray[default]'")
    temp_dir = Path(tempfile.mkdtemp(prefix="apxray", dir="/tmp"))  # Ray's socket paths must be short
    ports = [services.free_port() for _ in range(5)]
    env = {
        **os.environ,
        "RAY_BIN": str(ray_bin),
        "RAY_TEMP_DIR": str(temp_dir),
        "RAY_PORT": str(ports[0]),
        "RAY_DASHBOARD_PORT": str(ports[1]),
        "RAY_METRICS_EXPORT_PORT": str(ports[2]),
        "RAY_HEAD_ARGS": f"--ray-client-server-port={ports[3]} --dashboard-agent-listen-port={ports[4]}",
        "RAY_NUM_CPUS": "1",
        "APEX_TRAIN": "0",
    }
    for var in ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_ADDRESS"):
        env.pop(var, None)
    log = temp_dir / "ray-head.log"
    with log.open("wb") as log_file:
        head = subprocess.Popen(
            [str(ROOT / "deploy" / "entrypoints" / "ray-head.sh")], env=env, stdout=log_file,
            stderr=subprocess.STDOUT, start_new_session=True,
        )
    try:
        sd_file = temp_dir / "prom_metrics_service_discovery.json"

        def listed() -> bool:
            if head.poll() is not None:
                pytest.fail(f"ray-head.sh exited with {head.returncode}:\n{log.read_text()[-3000:]}")
            targets = json.loads(sd_file.read_text())[0]["targets"]
            return any(t.endswith(f":{ports[2]}") for t in targets)

        services.wait_until(listed, 90, "Ray's service-discovery file listing the head's metrics port")
        if not (Path.home() / ".ray" / "auth_token").exists():
            # No token anywhere: the head generated one for localhost, readable by its owner only.
            assert (temp_dir / "auth_token").stat().st_mode & 0o077 == 0

        config = yaml.safe_load(render_config(metrics_source, temp_dir))
        ray_job = next(j for j in config["scrape_configs"] if j["job_name"] == "ray")
        original = yaml.safe_load((PROM_DIR / "prometheus.yml").read_text())
        (ray_sd,) = next(j for j in original["scrape_configs"] if j["job_name"] == "ray")["file_sd_configs"]
        assert ray_sd["files"] == ["/tmp/ray/prom_metrics_service_discovery.json"]  # Ray's default temp dir
        ray_job["file_sd_configs"] = [{"files": [str(sd_file)], "refresh_interval": "1s"}]
        # Ray's token auth covers /metrics: the head left its token for Prometheus (owner and
        # group only), and the project's config sends it.
        assert ray_job["authorization"] == {"type": "Bearer", "credentials_file": "/tmp/ray/metrics_token"}
        metrics_token = temp_dir / "metrics_token"
        assert metrics_token.stat().st_mode & 0o777 == 0o640
        assert re.fullmatch(r"[0-9a-f]{64}", metrics_token.read_text())
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(f"http://127.0.0.1:{ports[2]}/metrics", timeout=10)
        assert refused.value.code == 401
        ray_job["authorization"]["credentials_file"] = str(metrics_token)
        prom = start_prometheus(yaml.safe_dump(config, sort_keys=False))

        def ray_scraped() -> bool:
            ups = query(prom, f'up{{job="ray", instance=~".*:{ports[2]}"}}')
            return bool(ups) and ups[0]["value"][1] == "1"

        services.wait_until(ray_scraped, 60, "a successful scrape of the Ray head's metrics")
        assert query(prom, 'count({job="ray", __name__=~"ray_.+"})')
        # On localhost (RAY_NODE_IP's default) the head's servers listen on 127.0.0.1 only.
        for port in ports[:3]:
            addresses = services.listening_addresses(port=port)
            hosts = [a.rsplit(":", 1)[0].strip("[]") for a in addresses]
            assert hosts and all(h.endswith("127.0.0.1") for h in hosts), (port, addresses)
    finally:
        head.terminate()  # SIGTERM to the script only; it stops its own Ray node
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=10)
            pytest.fail(f"ray-head.sh did not stop on SIGTERM:\n{log.read_text()[-3000:]}")
    gcs_port = ports[0]
    services.wait_until(lambda: not services.listening_addresses(port=gcs_port), 30, "the Ray GCS to stop")
    shutil.rmtree(temp_dir, ignore_errors=True)
