"""Helpers shared by the tests that run a real Prometheus with the project's config."""

from __future__ import annotations

import json
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
PROM_DIR = ROOT / "deploy" / "prometheus"


def render_config(target: str, workdir: Path) -> str:
    """The project's prometheus.yml with a 1 s scrape, the real rules file, the `apex-pong`
    job scraping ``target`` (host:port) and the `ray` job reading an empty service-discovery
    file in ``workdir`` (tests that run a Ray head point it at the head's own file)."""
    config = yaml.safe_load((PROM_DIR / "prometheus.yml").read_text())
    config["global"].update(scrape_interval="1s", evaluation_interval="1s", scrape_timeout="1s")
    config["rule_files"] = [str(PROM_DIR / f) for f in config["rule_files"]]
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    assert set(jobs) == {"apex-pong", "ray"}, "update this test with the new scrape jobs"
    jobs["apex-pong"]["static_configs"] = [{"targets": [target]}]
    sd_file = workdir / "prom_metrics_service_discovery.json"
    sd_file.write_text("[]\n")
    jobs["ray"]["file_sd_configs"] = [{"files": [str(sd_file)]}]
    return yaml.safe_dump(config, sort_keys=False)


def query(prom: Any, expr: str) -> list[dict[str, Any]]:
    """An instant query's result list (fails the test if Prometheus rejects the query)."""
    url = f"{prom.url}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as resp:
        body = json.load(resp)
    assert body["status"] == "success", (expr, body)
    return body["data"]["result"]
