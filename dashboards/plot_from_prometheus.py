#!/usr/bin/env python3
"""Draw the "Training" dashboard's panels as one PNG, from a Prometheus server.

No Grafana needed: the panels and their PromQL come from the dashboard files beside this script
(dashboards/<name>.json, what Grafana loads); each query runs through Prometheus'
/api/v1/query_range with Grafana's variables replaced (``$run`` by a regex, ``$__rate_interval``
and ``$smoothing`` by the windows given here). Stat panels are drawn as their latest value.

    python dashboards/plot_from_prometheus.py --prometheus http://127.0.0.1:9090 \\
        --minutes 30 --out docs/img/training-dashboard.png
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent  # the committed dashboards/*.json


def query_range(url: str, expr: str, start: float, end: float, step: float) -> list[dict[str, Any]]:
    """Series of one range query: a list of {"metric": labels, "values": [[t, "v"], ...]}."""
    params = urllib.parse.urlencode({"query": expr, "start": start, "end": end, "step": step})
    with urllib.request.urlopen(f"{url.rstrip('/')}/api/v1/query_range?{params}", timeout=30) as resp:
        body = json.load(resp)
    if body.get("status") != "success":
        raise RuntimeError(f"query failed: {expr}: {body}")
    return body["data"]["result"]


def legend(template: str, labels: dict[str, str]) -> str:
    """Grafana's ``{{label}}`` legend templates."""
    if not template or template == "__auto":
        return ", ".join(f"{k}={v}" for k, v in sorted(labels.items())) or "value"
    return re.sub(r"\{\{\s*(\w+)\s*\}\}", lambda m: labels.get(m.group(1), ""), template)


def substitute(expr: str, run: str, rate_interval: str, smoothing: str) -> str:
    expr = expr.replace("$__rate_interval", rate_interval).replace("$smoothing", smoothing)
    return expr.replace("$run", run)


def plot(
    url: str, run: str, minutes: float, rate_interval: str, smoothing: str, out: Path, stem: str = "training"
) -> Path:
    """Query every panel of dashboard `stem` over the last `minutes` and save a PNG to `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    board = json.loads((HERE / f"{stem}.json").read_text(encoding="utf-8"))
    panels = board["panels"]
    stats = [p for p in panels if p["type"] == "stat"]
    series_panels = [p for p in panels if p["type"] != "stat"]
    end = time.time()
    start = end - minutes * 60
    step = max(1.0, (end - start) / 300)

    cols = 2
    rows = 1 + math.ceil(len(series_panels) / cols)
    fig = plt.figure(figsize=(14, 3.1 * rows), constrained_layout=True)
    grid = fig.add_gridspec(rows, cols * len(stats) if stats else cols)
    # Headline stats in the top row.
    for i, panel in enumerate(stats):
        ax = fig.add_subplot(grid[0, i * cols : (i + 1) * cols] if stats else grid[0, 0])
        ax.axis("off")
        value = math.nan
        for target in panel["targets"]:
            expr = substitute(target["expr"], run, rate_interval, smoothing)
            for s in query_range(url, expr, start, end, step):
                value = float(s["values"][-1][1])
        decimals = panel["fieldConfig"]["defaults"].get("decimals", 1)
        text = "-" if math.isnan(value) else f"{value:,.{decimals}f}"
        ax.text(0.5, 0.62, text, ha="center", va="center", fontsize=22, weight="bold", color="#1f77b4")
        ax.text(0.5, 0.18, panel["title"], ha="center", va="center", fontsize=10)
    width = len(stats) if stats else 1
    for i, panel in enumerate(series_panels):
        r, c = 1 + i // cols, i % cols
        ax = fig.add_subplot(grid[r, c * width : (c + 1) * width])
        drawn = 0
        for target in panel["targets"]:
            expr = substitute(target["expr"], run, rate_interval, smoothing)
            for s in query_range(url, expr, start, end, step):
                ts = [(float(t) - end) / 60.0 for t, _ in s["values"]]
                vs = [float(v) for _, v in s["values"]]
                if not any(math.isfinite(v) for v in vs):
                    continue
                label = legend(target.get("legendFormat", ""), s["metric"]).replace("$smoothing", smoothing)
                ax.plot(ts, vs, linewidth=1.2, label=label)
                drawn += 1
        ax.set_title(panel["title"].replace("$smoothing", smoothing), fontsize=10)
        ax.set_xlabel("minutes before now", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=7, loc="best")
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes, color="grey")
    fig.suptitle(f"{board['title']}  (run =~ {run}, from {url})", fontsize=12)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prometheus", default="http://127.0.0.1:9090", help="Prometheus base URL")
    parser.add_argument("--run", default=".*", help="regex for the run label (default: every run)")
    parser.add_argument("--minutes", type=float, default=30.0, help="time range, ending now")
    parser.add_argument("--rate-interval", default="1m", help="stands in for $__rate_interval")
    parser.add_argument("--smoothing", default="5m", help="stands in for $smoothing")
    parser.add_argument(
        "--dashboard", default="training", choices=sorted(p.stem for p in HERE.glob("*.json"))
    )
    parser.add_argument("--out", type=Path, default=Path("docs/img/training-dashboard.png"))
    args = parser.parse_args(argv)
    if args.minutes <= 0:
        parser.error(f"--minutes must be > 0, got {args.minutes}")
    try:
        path = plot(
            args.prometheus,
            args.run,
            args.minutes,
            args.rate_interval,
            args.smoothing,
            args.out,
            args.dashboard,
        )
    except OSError as exc:  # URLError is an OSError
        print(f"plot_from_prometheus: cannot query {args.prometheus}: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
