"""deploy/entrypoints/ray-head.sh on localhost, scraped by a real Prometheus with the project's
config: Ray writes its service-discovery file, Prometheus finds the head's metrics through it and
authenticates with the token the head left, and every port listens on 127.0.0.1.

Its own module, so that no training run (test_prometheus.py keeps one going for its module)
competes with Ray's start-up for the machine's cores.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import yaml
from prom_util import PROM_DIR, ROOT, query, render_config

pytestmark = pytest.mark.integration


def test_ray_head_entrypoint_and_ray_metrics_through_service_discovery(
    start_prometheus: Any, services: Any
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
            [str(ROOT / "deploy" / "entrypoints" / "ray-head.sh")],
            env=env,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        sd_file = temp_dir / "prom_metrics_service_discovery.json"

        def listed() -> bool:
            if head.poll() is not None:
                pytest.fail(f"ray-head.sh exited with {head.returncode}:\n{log.read_text()[-3000:]}")
            targets = json.loads(sd_file.read_text())[0]["targets"]
            return any(t.endswith(f":{ports[2]}") for t in targets)

        try:
            services.wait_until(listed, 180, "Ray's service-discovery file listing the head's metrics port")
        except pytest.fail.Exception:
            listing = sd_file.read_text() if sd_file.exists() else "(no file)"
            dashboard_log = sorted(temp_dir.glob("session_latest/logs/dashboard.log"))
            tail = dashboard_log[0].read_text()[-2000:] if dashboard_log else "(no dashboard.log)"
            pytest.fail(
                f"no target on port {ports[2]} in {sd_file} after 180 s: {listing}\n"
                f"ray-head.sh:\n{log.read_text()[-2000:]}\ndashboard.log:\n{tail}"
            )
        if not (Path.home() / ".ray" / "auth_token").exists():
            # No token anywhere: the head generated one for localhost, readable by its owner only.
            assert (temp_dir / "auth_token").stat().st_mode & 0o077 == 0

        config = yaml.safe_load(render_config(f"127.0.0.1:{services.free_port()}", temp_dir))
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
