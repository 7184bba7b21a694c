"""The committed dashboards: generated, consistent, and querying only names that exist."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml

from apex_pong.telemetry import dashboards, promql
from apex_pong.telemetry.metric_specs import METRICS

ROOT = Path(__file__).resolve().parents[2]
DASHBOARD_DIR = ROOT / "dashboards"
RULES = ROOT / "deploy" / "prometheus" / "rules.yml"
PROVISIONING = ROOT / "deploy" / "grafana" / "provisioning"

HISTOGRAMS = frozenset(spec.name for spec in METRICS if spec.kind == "histogram")
EXPORTED = frozenset(spec.name for spec in METRICS)


def recording_rules() -> dict[str, str]:
    groups = yaml.safe_load(RULES.read_text())["groups"]
    return {rule["record"]: rule["expr"] for g in groups for rule in g["rules"] if "record" in rule}


def committed() -> dict[str, dict]:
    return {p.name: json.loads(p.read_text()) for p in sorted(DASHBOARD_DIR.glob("*.json"))}


def test_committed_json_equals_the_generator_output() -> None:
    generated = dashboards.build_all()
    on_disk = {p.name: p.read_text() for p in DASHBOARD_DIR.glob("*.json")}
    assert set(on_disk) == set(generated), "run: python -m apex_pong.telemetry.dashboards"
    for name, text in generated.items():
        assert on_disk[name] == text, f"{name} is stale: run python -m apex_pong.telemetry.dashboards"


def test_both_dashboards_exist_with_their_titles() -> None:
    titles = {d["title"] for d in committed().values()}
    assert titles == {"apex-pong: Training", "apex-pong: Actors and replay"}
    uids = [d["uid"] for d in committed().values()]
    assert len(set(uids)) == len(uids)


@pytest.mark.parametrize("name", sorted(dashboards.build_all()))
def test_panel_ids_unique_and_grid_fits(name: str) -> None:
    board = committed()[name]
    ids = [p["id"] for p in board["panels"]]
    assert len(ids) == len(set(ids))
    cells = set()
    for panel in board["panels"]:
        pos = panel["gridPos"]
        assert pos["x"] + pos["w"] <= 24, panel["title"]
        for x in range(pos["x"], pos["x"] + pos["w"]):
            for y in range(pos["y"], pos["y"] + pos["h"]):
                assert (x, y) not in cells, f"{panel['title']} overlaps another panel"
                cells.add((x, y))


def _datasource_refs(node: object) -> list[dict]:
    found = []
    if isinstance(node, dict):
        if "datasource" in node:
            found.append(node["datasource"])
        for value in node.values():
            found.extend(_datasource_refs(value))
    elif isinstance(node, list):
        for value in node:
            found.extend(_datasource_refs(value))
    return found


@pytest.mark.parametrize("name", sorted(dashboards.build_all()))
def test_every_datasource_is_the_fixed_uid(name: str) -> None:
    board = committed()[name]
    refs = _datasource_refs(board)
    targets = sum(len(p["targets"]) for p in board["panels"])
    assert len(refs) >= len(board["panels"]) + targets
    for ref in refs:
        assert ref == {"type": "prometheus", "uid": "apex-prometheus"}


def test_provisioned_datasource_has_that_uid() -> None:
    doc = yaml.safe_load((PROVISIONING / "datasources" / "prometheus.yml").read_text())
    assert doc["apiVersion"] == 1
    (source,) = doc["datasources"]
    assert source["uid"] == dashboards.DATASOURCE_UID and source["type"] == "prometheus"


def test_dashboard_provider_points_at_the_mounted_folder() -> None:
    doc = yaml.safe_load((PROVISIONING / "dashboards" / "apex-pong.yml").read_text())
    assert doc["apiVersion"] == 1
    (provider,) = doc["providers"]
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    mounts = compose["services"]["grafana"]["volumes"]
    assert f"./dashboards:{provider['options']['path']}:ro" in mounts


@pytest.mark.parametrize("name", sorted(dashboards.build_all()))
def test_queries_name_only_served_metrics(name: str) -> None:
    rules = recording_rules()
    for title, expr in promql.all_expressions(committed()[name]):
        names = promql.promql_metric_names(expr, HISTOGRAMS)
        assert names, f"{title}: no metric in {expr!r}"
        unknown = names - EXPORTED - set(rules)
        assert not unknown, f"{title}: {sorted(unknown)} is neither exported nor recorded"
        for bare in names & EXPORTED:
            if bare in HISTOGRAMS:  # a histogram is read through its series, never bare
                assert re.search(rf"\b{bare}(_bucket|_sum|_count)\b", expr), (title, expr)


def test_histogram_sums_are_not_read_where_prometheus_client_omits_them() -> None:
    """A histogram with negative buckets has no _sum series (OpenMetrics)."""
    negative = {s.name for s in METRICS if s.kind == "histogram" and s.buckets[0] < 0}
    assert negative == {"apex_episode_reward"}
    for board in committed().values():
        for title, expr in promql.all_expressions(board):
            for name in negative:
                assert f"{name}_sum" not in expr, title


def test_recording_rules_read_only_exported_metrics_and_dashboards_use_listed_ones() -> None:
    rules = recording_rules()
    assert set(dashboards.RECORDING_RULES) <= set(rules)
    for record, expr in rules.items():
        assert re.fullmatch(r"[a-z_]+:apex_[a-z_]+:[a-z0-9]+", record), record
        assert promql.promql_metric_names(expr, HISTOGRAMS) <= EXPORTED, record


def test_rates_before_sums_and_rate_interval() -> None:
    for board in committed().values():
        for title, expr in promql.all_expressions(board):
            assert 'run=~"$run"' in expr, f"{title}: no $run filter"
            # A counter is never summed or shown raw as a rate source without rate()/increase();
            # `sum(rate(...))`, never `rate(sum(...))`.
            assert not re.search(r"\b(rate|increase)\(\s*(sum|avg|max|min)\b", expr), title
            for window in re.findall(r"\brate\([^\[]*\[([^\]]+)\]", expr):
                assert window == "$__rate_interval", f"{title}: rate over {window}"
            if "histogram_quantile" in expr:
                assert re.search(r"sum by \(([^)]*\b)?le\b", expr), title


def test_run_template_variable() -> None:
    for board in committed().values():
        variables = {v["name"]: v for v in board["templating"]["list"]}
        run = variables["run"]
        assert run["query"]["query"] == "label_values(apex_learner_updates_total, run)"
        assert run["datasource"]["uid"] == "apex-prometheus"
        assert "smoothing" in variables


@pytest.mark.parametrize(
    ("expr", "names"),
    [
        ('sum by (le) (rate(apex_learner_step_seconds_bucket{run="r"}[5m]))', {"apex_learner_step_seconds"}),
        ('run:apex_actor_env_steps:rate1m{job="apex-pong"}', {"run:apex_actor_env_steps:rate1m"}),
        ('a / on (run) group_left (apex_x) apex_replay_size{actor="apex_y"}', {"apex_replay_size"}),
        ("apex_episode_length_count", {"apex_episode_length"}),
        ("apex_something_count", {"apex_something_count"}),  # not a histogram: left as is
    ],
)
def test_promql_metric_names(expr: str, names: set[str]) -> None:
    histograms = HISTOGRAMS
    assert promql.promql_metric_names(expr, histograms) == names


def test_check_mode_detects_a_stale_file(tmp_path: Path) -> None:
    dashboards.write_all(tmp_path)
    assert dashboards._main(["--check", "--out", str(tmp_path)]) == 0
    (tmp_path / "training.json").write_text("{}\n")
    assert dashboards._main(["--check", "--out", str(tmp_path)]) == 1
