"""Grafana dashboards, generated from Python: the one source of ``dashboards/*.json``.

The dashboards are built with grafana-foundation-sdk's Python builders (Grafana's own typed
models of its dashboard schema: the dashboard, its timeseries and stat panels, their Prometheus
queries and the template variables); this module only says what is on them. The SDK is a
development dependency (``pip install -e '.[dev]'``) and this module a development tool: it is
run when the dashboards change, and nothing at run time imports it. Grafana and the panel check
read the committed JSON; what reads the queries back out of it is
:mod:`apex_pong.telemetry.promql` (standard library only).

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
``histogram_quantile`` over ``sum by (le) (rate(..._bucket[$__rate_interval]))``. Panels are
laid out left to right in the order given, by the SDK's dashboard builder (a row is full at 24
columns: every row here adds up to exactly 24).

Write the files with ``python -m apex_pong.telemetry.dashboards`` (default: ``dashboards/``);
``--check`` exits 1 when the committed files differ from what this module generates.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from grafana_foundation_sdk.builders import common, dashboard, prometheus, stat, timeseries
from grafana_foundation_sdk.cog.builder import Builder
from grafana_foundation_sdk.cog.encoder import JSONEncoder
from grafana_foundation_sdk.models.common import (
    BigValueColorMode,
    BigValueGraphMode,
    BigValueTextMode,
    GraphDrawStyle,
    LegendDisplayMode,
    LegendPlacement,
    SortOrder,
    TooltipDisplayMode,
    VisibilityMode,
)
from grafana_foundation_sdk.models.dashboard import (
    DashboardCursorSync,
    DataSourceRef,
    DynamicConfigValue,
    VariableOption,
    VariableRefresh,
    VariableSort,
)
from grafana_foundation_sdk.models.prometheus import QueryEditorMode

__all__ = ["DASHBOARDS", "DATASOURCE_UID", "RECORDING_RULES", "build_all", "render", "write_all"]

DATASOURCE_UID = "apex-prometheus"
DATASOURCE = DataSourceRef(type_val="prometheus", uid=DATASOURCE_UID)
# The SDK's models default to schema 36; these dashboards are written for 39 (no migration on load).
SCHEMA_VERSION = 39
# Recording rules the dashboards use (defined in deploy/prometheus/rules.yml).
RECORDING_RULES = (
    "run:apex_actor_env_steps:rate1m",
    "run:apex_learner_updates:rate1m",
    "run:apex_episodes:rate5m",
)
R = 'run=~"$run"'  # the label filter every query carries


def _query(expr: str, legend: str = "__auto") -> prometheus.Dataquery:
    """One PromQL target (a range query in code mode), with its legend template."""
    return (
        prometheus.Dataquery()
        .datasource(DATASOURCE)
        .editor_mode(QueryEditorMode.CODE)
        .expr(expr)
        .legend_format(legend)
        .range()
    )


def _panel(
    panel: Any,
    title: str,
    unit: str,
    queries: tuple[prometheus.Dataquery, ...],
    width: int,
    height: int,
    description: str,
) -> Any:
    """``panel`` with what every panel has: title, description, datasource, unit, size, targets."""
    panel.title(title).description(description).datasource(DATASOURCE).unit(unit).span(width).height(height)
    for i, query in enumerate(queries):
        panel.with_target(query.ref_id(chr(ord("A") + i)))
    return panel


def _series(
    title: str,
    *queries: prometheus.Dataquery,
    unit: str,
    width: int = 12,
    height: int = 8,
    description: str = "",
    decimals: int | None = None,
    right_axis: tuple[str, ...] = (),
) -> timeseries.Panel:
    """A timeseries panel: thin lines through gaps, no points, a list legend, a sorted tooltip;
    the series whose legends are in ``right_axis`` drawn on a right-hand axis."""
    panel = (
        timeseries.Panel()
        .draw_style(GraphDrawStyle.LINE)
        .line_width(1)
        .fill_opacity(0)
        .span_nulls(True)
        .show_points(VisibilityMode.NEVER)
        .legend(
            common.VizLegendOptions()
            .display_mode(LegendDisplayMode.LIST)
            .placement(LegendPlacement.BOTTOM)
            .show_legend(True)
        )
        .tooltip(common.VizTooltipOptions().mode(TooltipDisplayMode.MULTI).sort(SortOrder.DESCENDING))
    )
    if decimals is not None:
        panel.decimals(decimals)
    for name in right_axis:
        panel.override_by_name(name, [DynamicConfigValue("custom.axisPlacement", "right")])
    return _panel(panel, title, unit, queries, width, height, description)


def _stat(title: str, query: prometheus.Dataquery, unit: str, description: str, decimals: int) -> stat.Panel:
    """A headline number (6 x 4): the latest value, with its sparkline."""
    panel = (
        stat.Panel()
        .color_mode(BigValueColorMode.VALUE)
        .graph_mode(BigValueGraphMode.AREA)
        .reduce_options(common.ReduceDataOptions().calcs(["lastNotNull"]).fields("").values(False))
        .text_mode(BigValueTextMode.AUTO)
        .decimals(decimals)
    )
    return _panel(panel, title, unit, (query,), 6, 4, description)


def _rate(metric: str, by: str, window: str = "$__rate_interval", extra: str = "") -> str:
    sel = f"{metric}{{{R}{extra}}}"
    return f"sum by ({by}) (rate({sel}[{window}]))"


def _quantiles(metric: str) -> tuple[prometheus.Dataquery, ...]:
    return tuple(
        _query(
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


def training_panels() -> list[Builder[Any]]:
    """Panels of the "Training" dashboard, top to bottom."""
    q = _query
    return [
        _stat("Env steps/s (1m)", q("sum(run:apex_actor_env_steps:rate1m{" + R + "})"), "short",
              "All actors, from the recording rule.", 0),
        _stat("Updates/s (1m)", q("sum(run:apex_learner_updates:rate1m{" + R + "})"), "short",
              "Learner gradient updates per second.", 1),
        _stat("Env steps", q(f"sum(apex_actor_env_steps_total{{{R}}})"), "short",
              "Total env steps (since the exporter started).", 0),
        _stat("Weights version", q(f"max(apex_weights_version{{{R}}})"), "none",
              "Newest weights the learner published.", 0),
        _series(
            "Episode reward",
            q(f"avg by (run, algo) (apex_episode_reward_mean{{{R}}})", "{{algo}} {{run}} (actors mean)"),
            q(f"apex_episode_reward_mean{{{R}}}", "{{algo}} actor {{actor}}"),
            q("histogram_quantile(0.5, sum by (run, algo, le) "
              f"(increase(apex_episode_reward_bucket{{{R}}}[$smoothing])))",
              "{{algo}} {{run}} median over $smoothing"),
            unit="none", height=9,
            description="Per actor: mean return of its last 100 episodes. Median: of all episodes "
            "that ended in the last $smoothing.",
        ),
        _series(
            "Episode length (mean over $smoothing)",
            q(_smoothed_mean("apex_episode_length", "run, algo"), "{{algo}} {{run}} (all actors)"),
            q(_smoothed_mean("apex_episode_length", "run, algo, actor"), "{{algo}} actor {{actor}}"),
            unit="short", height=9, description="Env steps per finished episode.",
        ),
        _series("Env steps/s", q(_rate("apex_actor_env_steps_total", "run, algo"), "{{algo}} {{run}}"),
                unit="short", description="All actors together."),
        _series("Learner updates/s", q(_rate("apex_learner_updates_total", "run, algo"), "{{algo}} {{run}}"),
                unit="short"),
        _series(
            "Loss",
            q(f"apex_learner_loss{{{R}}}", "{{algo}} {{run}}"),
            q(f"avg_over_time(apex_learner_loss{{{R}}}[$smoothing])", "{{algo}} {{run}} ($smoothing)"),
            unit="none", width=8, description="Huber TD loss of the latest update, IS-weighted.",
        ),
        _series("Mean Q", q(f"apex_learner_q_mean{{{R}}}", "{{algo}} {{run}}"),
                unit="none", width=8, description="Mean online Q(s, a) over the latest batch."),
        _series("Gradient norm", q(f"apex_learner_grad_norm{{{R}}}", "{{algo}} {{run}}"),
                unit="none", width=8, description="Before clipping."),
        _series(
            "Exploration: epsilon and noisy sigma",
            q(f"apex_actor_epsilon{{{R}}}", "epsilon actor {{actor}}"),
            q(f"apex_noisy_sigma_mean{{{R}}}", "noisy sigma {{run}}"),
            unit="none", right_axis=("noisy sigma {{run}}",),
            description="Per-actor epsilon (0 for noisy-net actors); mean |sigma| of the noisy layers.",
        ),
        _series("Medium speed", q(f"apex_medium_speed{{{R}}}", "{{run}} {{actor}}"),
                unit="none", description="Ball speed in the refractive layer relative to the default."),
    ]  # fmt: skip


def actors_replay_panels() -> list[Builder[Any]]:
    """Panels of the "Actors and replay" dashboard, top to bottom."""
    q = _query
    return [
        _series("Env steps/s per actor", q(_rate("apex_actor_env_steps_total", "actor"), "actor {{actor}}"),
                unit="short"),
        _series("Episodes/min per actor",
                q("60 * " + _rate("apex_episodes_total", "actor"), "actor {{actor}}"),
                q("60 * sum(run:apex_episodes:rate5m{" + R + "})", "all actors (5m)"),
                unit="short"),
        _series("Weights lag per actor", q(f"apex_actor_weights_lag{{{R}}}", "actor {{actor}}"),
                unit="none", description="Learner weights version minus the actor's."),
        _series("Actor restarts", q(f"sum by (actor) (apex_actor_restarts_total{{{R}}})", "actor {{actor}}"),
                unit="none", description="Restarts by the runner since the exporter started.", decimals=0),
        _series("Replay size", q(f"sum by (run) (apex_replay_size{{{R}}})", "{{run}}"),
                unit="short", width=8),
        _series("Replay inserts and samples /s",
                q(_rate("apex_replay_inserts_total", "run"), "inserts {{run}}"),
                q(_rate("apex_replay_samples_total", "run"), "samples {{run}}"),
                unit="short", width=8, description="Transitions per second."),
        _series("Samples per insert",
                q(_rate("apex_replay_samples_total", "run") + " / "
                  + _rate("apex_replay_inserts_total", "run"), "recent {{run}}"),
                q(f"apex_replay_samples_per_insert{{{R}}}", "whole run {{run}}"),
                unit="none", width=8),
        _series("Learner step seconds", *_quantiles("apex_learner_step_seconds"), unit="s", width=8),
        _series("Replay sample seconds", *_quantiles("apex_replay_sample_seconds"), unit="s", width=8,
                description="As the learner sees a sample call."),
        _series("Actor weight pull seconds", *_quantiles("apex_actor_weight_pull_seconds"), unit="s", width=8,
                description="All actors together."),
    ]  # fmt: skip


DASHBOARDS: dict[str, tuple[str, str, Callable[[], list[Builder[Any]]]]] = {
    # file stem: (uid, title, panel factory)
    "training": ("apex-training", "apex-pong: Training", training_panels),
    "actors-replay": ("apex-actors-replay", "apex-pong: Actors and replay", actors_replay_panels),
}


def _variables() -> list[Builder[Any]]:
    """``$run`` (every run label Prometheus knows, all selected) and ``$smoothing`` (a window)."""
    windows = ("1m", "5m", "15m", "30m", "1h")
    run = (
        dashboard.QueryVariable("run")
        .label("Run")
        .datasource(DATASOURCE)
        .query({"query": "label_values(apex_learner_updates_total, run)", "refId": "run"})
        .refresh(VariableRefresh.ON_TIME_RANGE_CHANGED)
        .include_all(True)
        .all_value(".*")
        .multi(True)
        .sort(VariableSort.ALPHABETICAL_ASC)
        .current(VariableOption(selected=True, text=["All"], value=["$__all"]))
    )
    smoothing = (
        dashboard.CustomVariable("smoothing")
        .label("Smoothing")
        .values(",".join(windows))
        .current(VariableOption(selected=True, text="5m", value="5m"))
        .options([VariableOption(selected=v == "5m", text=v, value=v) for v in windows])
        .include_all(False)
        .multi(False)
    )
    return [run, smoothing]


def render(stem: str) -> dict[str, Any]:
    """The dashboard JSON (as a dict) for one entry of `DASHBOARDS`."""
    uid, title, factory = DASHBOARDS[stem]
    board = (
        dashboard.Dashboard(title)
        .uid(uid)
        .description(f"{title}. Generated by apex_pong/telemetry/dashboards.py; do not edit by hand.")
        .tags(["apex-pong"])
        .editable()
        .tooltip(DashboardCursorSync.CROSSHAIR)
        .refresh("10s")
        .time("now-1h", "now")
        .timezone("browser")
        .version(1)
        .variables(_variables())
    )
    for panel_id, panel in enumerate(factory(), start=1):
        board.with_panel(panel.id(panel_id))
    model = board.build()
    model.schema_version = SCHEMA_VERSION  # no builder method for it
    return json.loads(json.dumps(model, cls=JSONEncoder))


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


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_out = Path(__file__).resolve().parents[2] / "dashboards"
    parser.add_argument("--out", type=Path, default=default_out, help="folder for the JSON files")
    parser.add_argument("--check", action="store_true", help="exit 1 if the files there differ")
    args = parser.parse_args(argv)
    if args.check:
        stale = [
            name
            for name, text in build_all().items()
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
