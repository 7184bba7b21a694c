"""Grafana dashboards, generated from Python: the one source of ``dashboards/*.json``.

Two dashboards, both on the Prometheus datasource with the fixed uid `DATASOURCE_UID` (the
provisioning file in ``deploy/grafana/provisioning/datasources`` gives it that uid):

- "Training": returns and episode lengths per algorithm and actor (smoothed over
  ``$smoothing``), env steps/s, updates/s, loss, Q, grad norm, epsilon and noisy sigma, and
  the medium's speed.
- "Actors and replay": per-actor env steps/s, episodes/min, weights lag and restarts; replay
  size, insert and sample rates, samples per insert; latency quantiles of the learner step,
  the replay sample and the weight pull.

Conventions: every query filters ``run=~"$run"``; counters go through ``rate()`` (or
``increase()``) before any ``sum``; short-range rates use ``$__rate_interval``; quantiles are
``histogram_quantile`` over ``sum by (le) (rate(..._bucket[$__rate_interval]))``.

Write the files with ``python -m apex_pong.telemetry.dashboards`` (default: ``dashboards/``);
``--check`` exits 1 when the committed files differ from what this module generates.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "DASHBOARDS",
    "DATASOURCE_UID",
    "RECORDING_RULES",
    "Panel",
    "Query",
    "all_expressions",
    "build_all",
    "promql_metric_names",
    "render",
    "write_all",
]

DATASOURCE_UID = "apex-prometheus"
DATASOURCE = {"type": "prometheus", "uid": DATASOURCE_UID}
SCHEMA_VERSION = 39
# Recording rules the dashboards use (defined in deploy/prometheus/rules.yml).
RECORDING_RULES = (
    "run:apex_actor_env_steps:rate1m",
    "run:apex_learner_updates:rate1m",
    "run:apex_episodes:rate5m",
)
R = 'run=~"$run"'  # the label filter every query carries


@dataclass(frozen=True)
class Query:
    """One PromQL target of a panel, with its legend template."""

    expr: str
    legend: str = ""


@dataclass(frozen=True)
class Panel:
    """A panel: its kind, title, queries, unit and size on the 24-column grid."""

    title: str
    queries: tuple[Query, ...]
    unit: str = "short"
    kind: str = "timeseries"  # or "stat"
    width: int = 12
    height: int = 8
    description: str = ""
    decimals: int | None = None
    right_axis: tuple[str, ...] = field(default=())  # legends drawn on a right-hand axis


def _rate(metric: str, by: str, window: str = "$__rate_interval", extra: str = "") -> str:
    sel = f"{metric}{{{R}{extra}}}"
    return f"sum by ({by}) (rate({sel}[{window}]))"


def _quantiles(metric: str) -> tuple[Query, ...]:
    return tuple(
        Query(
            f"histogram_quantile({q}, sum by (le) (rate({metric}_bucket{{{R}}}[$__rate_interval])))",
            f"p{round(q * 100)}",
        )
        for q in (0.5, 0.9, 0.99)
    )


def _smoothed_mean(metric: str, by: str) -> str:
    """Mean of a histogram's observations over the last $smoothing: sum / count of increases."""
    return (
        f"sum by ({by}) (increase({metric}_sum{{{R}}}[$smoothing]))"
        f" / sum by ({by}) (increase({metric}_count{{{R}}}[$smoothing]))"
    )


def training_panels() -> list[Panel]:
    """Panels of the "Training" dashboard, top to bottom."""
    return [
        Panel("Env steps/s (1m)", (Query("sum(run:apex_actor_env_steps:rate1m{" + R + "})"),),
              "short", "stat", 6, 4, "All actors, from the recording rule.", 0),
        Panel("Updates/s (1m)", (Query("sum(run:apex_learner_updates:rate1m{" + R + "})"),),
              "short", "stat", 6, 4, "Learner gradient updates per second.", 1),
        Panel("Env steps", (Query(f"sum(apex_actor_env_steps_total{{{R}}})"),),
              "short", "stat", 6, 4, "Total env steps (since the exporter started).", 0),
        Panel("Weights version", (Query(f"max(apex_weights_version{{{R}}})"),),
              "none", "stat", 6, 4, "Newest weights the learner published.", 0),
        Panel(
            "Episode reward",
            (
                Query(
                    f"avg by (run, algo) (apex_episode_reward_mean{{{R}}})", "{{algo}} {{run}} (actors mean)"
                ),
                Query(f"apex_episode_reward_mean{{{R}}}", "{{algo}} actor {{actor}}"),
                Query(
                    "histogram_quantile(0.5, sum by (run, algo, le) "
                    f"(increase(apex_episode_reward_bucket{{{R}}}[$smoothing])))",
                    "{{algo}} {{run}} median over $smoothing",
                ),
            ),
            "none", width=12, height=9,
            description="Per actor: mean return of its last 100 episodes. Median: of all episodes "
            "that ended in the last $smoothing.",
        ),
        Panel(
            "Episode length (mean over $smoothing)",
            (
                Query(_smoothed_mean("apex_episode_length", "run, algo"), "{{algo}} {{run}} (all actors)"),
                Query(_smoothed_mean("apex_episode_length", "run, algo, actor"), "{{algo}} actor {{actor}}"),
            ),
            "short", width=12, height=9, description="Env steps per finished episode.",
        ),
        Panel(
            "Env steps/s",
            (Query(_rate("apex_actor_env_steps_total", "run, algo"), "{{algo}} {{run}}"),),
            "short", description="All actors together.",
        ),
        Panel(
            "Learner updates/s",
            (Query(_rate("apex_learner_updates_total", "run, algo"), "{{algo}} {{run}}"),),
            "short",
        ),
        Panel(
            "Loss",
            (
                Query(f"apex_learner_loss{{{R}}}", "{{algo}} {{run}}"),
                Query(
                    f"avg_over_time(apex_learner_loss{{{R}}}[$smoothing])", "{{algo}} {{run}} ($smoothing)"
                ),
            ),
            "none", width=8, description="Huber TD loss of the latest update, IS-weighted.",
        ),
        Panel(
            "Mean Q",
            (Query(f"apex_learner_q_mean{{{R}}}", "{{algo}} {{run}}"),),
            "none", width=8, description="Mean online Q(s, a) over the latest batch.",
        ),
        Panel(
            "Gradient norm",
            (Query(f"apex_learner_grad_norm{{{R}}}", "{{algo}} {{run}}"),),
            "none", width=8, description="Before clipping.",
        ),
        Panel(
            "Exploration: epsilon and noisy sigma",
            (
                Query(f"apex_actor_epsilon{{{R}}}", "epsilon actor {{actor}}"),
                Query(f"apex_noisy_sigma_mean{{{R}}}", "noisy sigma {{run}}"),
            ),
            "none", right_axis=("noisy sigma {{run}}",),
            description="Per-actor epsilon (0 for noisy-net actors); mean |sigma| of the noisy layers.",
        ),
        Panel(
            "Medium speed",
            (Query(f"apex_medium_speed{{{R}}}", "{{run}} {{actor}}"),),
            "none", description="Ball speed in the refractive layer relative to the default.",
        ),
    ]


def actors_replay_panels() -> list[Panel]:
    """Panels of the "Actors and replay" dashboard, top to bottom."""
    return [
        Panel(
            "Env steps/s per actor",
            (Query(_rate("apex_actor_env_steps_total", "actor"), "actor {{actor}}"),),
            "short",
        ),
        Panel(
            "Episodes/min per actor",
            (Query("60 * " + _rate("apex_episodes_total", "actor"), "actor {{actor}}"),
             Query("60 * sum(run:apex_episodes:rate5m{" + R + "})", "all actors (5m)")),
            "short",
        ),
        Panel(
            "Weights lag per actor",
            (Query(f"apex_actor_weights_lag{{{R}}}", "actor {{actor}}"),),
            "none", description="Learner weights version minus the actor's.",
        ),
        Panel(
            "Actor restarts",
            (Query(f"sum by (actor) (apex_actor_restarts_total{{{R}}})", "actor {{actor}}"),),
            "none", description="Restarts by the runner since the exporter started.", decimals=0,
        ),
        Panel(
            "Replay size",
            (Query(f"sum by (run) (apex_replay_size{{{R}}})", "{{run}}"),),
            "short", width=8,
        ),
        Panel(
            "Replay inserts and samples /s",
            (
                Query(_rate("apex_replay_inserts_total", "run"), "inserts {{run}}"),
                Query(_rate("apex_replay_samples_total", "run"), "samples {{run}}"),
            ),
            "short", width=8, description="Transitions per second.",
        ),
        Panel(
            "Samples per insert",
            (
                Query(
                    _rate("apex_replay_samples_total", "run")
                    + " / "
                    + _rate("apex_replay_inserts_total", "run"),
                    "recent {{run}}",
                ),
                Query(f"apex_replay_samples_per_insert{{{R}}}", "whole run {{run}}"),
            ),
            "none", width=8,
        ),
        Panel("Learner step seconds", _quantiles("apex_learner_step_seconds"), "s", width=8),
        Panel("Replay sample seconds", _quantiles("apex_replay_sample_seconds"), "s", width=8,
              description="As the learner sees a sample call."),
        Panel("Actor weight pull seconds", _quantiles("apex_actor_weight_pull_seconds"), "s", width=8,
              description="All actors together."),
    ]


DASHBOARDS: dict[str, tuple[str, str, Any]] = {
    # file stem: (uid, title, panel factory)
    "training": ("apex-training", "apex-pong: Training", training_panels),
    "actors-replay": ("apex-actors-replay", "apex-pong: Actors and replay", actors_replay_panels),
}


def _panel_json(panel: Panel, panel_id: int, x: int, y: int) -> dict[str, Any]:
    targets = [
        {
            "datasource": DATASOURCE,
            "editorMode": "code",
            "expr": q.expr,
            "legendFormat": q.legend or "__auto",
            "range": True,
            "refId": chr(ord("A") + i),
        }
        for i, q in enumerate(panel.queries)
    ]
    defaults: dict[str, Any] = {"unit": panel.unit}
    if panel.decimals is not None:
        defaults["decimals"] = panel.decimals
    overrides = [
        {
            "matcher": {"id": "byName", "options": name},
            "properties": [{"id": "custom.axisPlacement", "value": "right"}],
        }
        for name in panel.right_axis
    ]
    out: dict[str, Any] = {
        "id": panel_id,
        "type": panel.kind,
        "title": panel.title,
        "description": panel.description,
        "datasource": DATASOURCE,
        "gridPos": {"h": panel.height, "w": panel.width, "x": x, "y": y},
        "targets": targets,
    }
    if panel.kind == "timeseries":
        defaults["custom"] = {"drawStyle": "line", "lineWidth": 1, "fillOpacity": 0, "spanNulls": True,
                              "showPoints": "never"}
        out["options"] = {
            "legend": {"displayMode": "list", "placement": "bottom", "showLegend": True},
            "tooltip": {"mode": "multi", "sort": "desc"},
        }
    else:
        out["options"] = {
            "colorMode": "value",
            "graphMode": "area",
            "reduceOptions": {"calcs": ["lastNotNull"], "fields": "", "values": False},
            "textMode": "auto",
        }
    out["fieldConfig"] = {"defaults": defaults, "overrides": overrides}
    return out


def _templating() -> dict[str, Any]:
    return {
        "list": [
            {
                "name": "run",
                "label": "Run",
                "type": "query",
                "datasource": DATASOURCE,
                "query": {"query": "label_values(apex_learner_updates_total, run)", "refId": "run"},
                "refresh": 2,
                "includeAll": True,
                "allValue": ".*",
                "multi": True,
                "sort": 1,
                "current": {"selected": True, "text": ["All"], "value": ["$__all"]},
            },
            {
                "name": "smoothing",
                "label": "Smoothing",
                "type": "custom",
                "query": "1m,5m,15m,30m,1h",
                "current": {"selected": True, "text": "5m", "value": "5m"},
                "options": [
                    {"selected": v == "5m", "text": v, "value": v} for v in ("1m", "5m", "15m", "30m", "1h")
                ],
                "includeAll": False,
                "multi": False,
            },
        ]
    }


def render(stem: str) -> dict[str, Any]:
    """The dashboard JSON (as a dict) for one entry of `DASHBOARDS`."""
    uid, title, factory = DASHBOARDS[stem]
    panels: list[dict[str, Any]] = []
    x = y = row_height = 0
    for panel_id, panel in enumerate(factory(), start=1):
        if x + panel.width > 24:  # wrap to the next row
            x, y, row_height = 0, y + row_height, 0
        panels.append(_panel_json(panel, panel_id, x, y))
        x += panel.width
        row_height = max(row_height, panel.height)
    return {
        "annotations": {"list": []},
        "description": f"{title}. Generated by apex_pong/telemetry/dashboards.py; do not edit by hand.",
        "editable": True,
        "graphTooltip": 1,
        "links": [],
        "panels": panels,
        "refresh": "10s",
        "schemaVersion": SCHEMA_VERSION,
        "tags": ["apex-pong"],
        "templating": _templating(),
        "time": {"from": "now-1h", "to": "now"},
        "timepicker": {},
        "timezone": "browser",
        "title": title,
        "uid": uid,
        "version": 1,
    }


def dumps(dashboard: dict[str, Any]) -> str:
    """The exact text written to disk (stable key order, trailing newline)."""
    return json.dumps(dashboard, indent=2, sort_keys=True) + "\n"


def build_all() -> dict[str, str]:
    """File name -> file text for every dashboard."""
    return {f"{stem}.json": dumps(render(stem)) for stem in DASHBOARDS}


def write_all(out_dir: Path) -> list[Path]:
    """Write every dashboard into `out_dir`; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in build_all().items():
        path = out_dir / name
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    return paths


def all_expressions(dashboard: dict[str, Any]) -> Iterator[tuple[str, str]]:
    """(panel title, PromQL) for every target of every panel of a dashboard dict."""
    for panel in dashboard["panels"]:
        for target in panel.get("targets", []):
            yield panel["title"], target["expr"]


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'')
_BRACES = re.compile(r"\{[^{}]*\}")
_BRACKETS = re.compile(r"\[[^\[\]]*\]")
_GROUPING = re.compile(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^()]*\)")
_IDENT = re.compile(r"[A-Za-z_:][A-Za-z0-9_:]*")
_HISTOGRAM_SUFFIXES = ("_bucket", "_sum", "_count")


def promql_metric_names(expr: str, histograms: frozenset[str] | set[str] = frozenset()) -> set[str]:
    """Metric names a PromQL expression reads: ``apex_*`` names and recording rules (with ``:``).

    Label matchers, strings, ranges and grouping clauses are removed first. A name in
    `histograms` followed by ``_bucket``, ``_sum`` or ``_count`` is reported as the histogram.
    """
    text = _STRING.sub('""', expr)
    text = _BRACES.sub(" ", text)
    text = _BRACKETS.sub(" ", text)
    text = _GROUPING.sub(" ", text)
    names = set()
    for ident in _IDENT.findall(text):
        if not (ident.startswith("apex_") or ":" in ident):
            continue
        for suffix in _HISTOGRAM_SUFFIXES:
            if ident.endswith(suffix) and ident[: -len(suffix)] in histograms:
                ident = ident[: -len(suffix)]
                break
        names.add(ident)
    return names


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_out = Path(__file__).resolve().parents[2] / "dashboards"
    parser.add_argument("--out", type=Path, default=default_out, help="folder for the JSON files")
    parser.add_argument("--check", action="store_true", help="exit 1 if the files there differ")
    args = parser.parse_args(argv)
    if args.check:
        stale = [
            name for name, text in build_all().items()
            if not (args.out / name).is_file() or (args.out / name).read_text(encoding="utf-8") != text
        ]
        for name in stale:
            print(f"{args.out / name} is stale: python -m apex_pong.telemetry.dashboards", file=sys.stderr)
        return 1 if stale else 0
    for path in write_all(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
