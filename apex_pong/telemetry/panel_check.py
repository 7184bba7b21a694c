"""What stands in for Grafana where no Grafana can run: every dashboard panel's query, asked of
the cluster's Prometheus the way Grafana's datasource would, with the answers served as JSON.

``python -m apex_pong.telemetry.panel_check --prometheus URL --dashboards DIR --serve HOST:PORT``
reads the same dashboard files and the same datasource URL that Grafana is provisioned with,
substitutes the dashboard variables (``$run`` matches every run, ``$__rate_interval`` and
``$smoothing`` fixed windows), asks Prometheus each query over the last ``--window`` and serves:

- ``/api/health``: ``{"database": "ok"}`` (what Grafana's health check answers),
- ``/api/panels``: ``{"checked_at", "panels": [{"dashboard", "panel", "expr", "series", "error"}]}``,
  refreshed every ``--every`` seconds; ``series`` is how many series had a sample in the window.

Without ``--serve`` it checks once and prints that JSON. Only the standard library is used.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import urllib.parse
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from apex_pong.telemetry.promql import all_expressions

__all__ = ["check_panels", "grafana_variables"]


def grafana_variables(expr: str, rate_interval: str = "1m", smoothing: str = "1m") -> str:
    """``expr`` with the dashboards' variables replaced as a query to Prometheus needs them."""
    return (
        expr.replace("$__rate_interval", rate_interval)
        .replace("$smoothing", smoothing)
        .replace('run=~"$run"', 'run=~".+"')
        .replace("$run", ".+")
    )


def check_panels(prometheus: str, dashboards: Path, window_s: float = 1800.0) -> dict[str, Any]:
    """Every panel query of every ``*.json`` in ``dashboards``, asked of ``prometheus`` over the
    last ``window_s`` seconds (a range query with a 15 s step)."""
    out = []
    end = time.time()
    for path in sorted(dashboards.glob("*.json")):
        board = json.loads(path.read_text(encoding="utf-8"))
        for title, expr in all_expressions(board):
            query = grafana_variables(expr)
            params = urllib.parse.urlencode(
                {"query": query, "start": f"{end - window_s:.0f}", "end": f"{end:.0f}", "step": "15"}
            )
            row: dict[str, Any] = {"dashboard": board.get("title", path.stem), "panel": title, "expr": query}
            try:
                with urllib.request.urlopen(f"{prometheus}/api/v1/query_range?{params}", timeout=30) as resp:
                    data = json.load(resp)["data"]["result"]
                row["series"] = sum(1 for series in data if series.get("values"))
                row["error"] = None
            except Exception as exc:  # Prometheus down, a bad query: reported per panel
                row["series"] = 0
                row["error"] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            out.append(row)
    return {"checked_at": end, "prometheus": prometheus, "panels": out}


def _datasource_url(provisioning: Path) -> str | None:
    """The URL of the provisioned Prometheus datasource (the file Grafana itself reads)."""
    for path in sorted((provisioning / "datasources").glob("*.yml")):
        for line in path.read_text().splitlines():
            key, _, value = line.strip().partition(":")
            if key == "url" and value.strip():
                return value.strip()
    return None


def _serve(address: str, state: dict[str, Any]) -> ThreadingHTTPServer:
    host, _, port = address.rpartition(":")

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            if self.path.startswith("/api/health"):
                body = {"database": "ok", "stand_in": "apex_pong.telemetry.panel_check"}
            elif self.path.startswith("/api/panels"):
                body = state.get("report") or {"checked_at": None, "panels": []}
            else:
                self.send_error(404)
                return
            data = json.dumps(body).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: Any) -> None:  # quiet
            pass

    return ThreadingHTTPServer((host or "127.0.0.1", int(port)), Handler)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m apex_pong.telemetry.panel_check", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--prometheus", help="Prometheus URL (default: the provisioned datasource's)")
    parser.add_argument("--provisioning", type=Path, default=Path("/etc/grafana/provisioning"))
    parser.add_argument("--dashboards", type=Path, default=Path("/var/lib/grafana/dashboards/apex-pong"))
    parser.add_argument("--serve", metavar="HOST:PORT", help="serve /api/health and /api/panels")
    parser.add_argument("--every", type=float, default=15.0, help="seconds between checks when serving")
    parser.add_argument("--window", type=float, default=1800.0, help="seconds of history each query covers")
    args = parser.parse_args(argv)
    prometheus = args.prometheus or _datasource_url(args.provisioning)
    if not prometheus:
        print("panel_check: error: no --prometheus and no provisioned datasource url", file=sys.stderr)
        return 2
    if not args.serve:
        print(json.dumps(check_panels(prometheus, args.dashboards, args.window), indent=1))
        return 0
    state: dict[str, Any] = {}
    server = _serve(args.serve, state)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    print(f"panel_check: serving on {args.serve}, asking {prometheus}", file=sys.stderr)
    while True:
        state["report"] = check_panels(prometheus, args.dashboards, args.window)
        time.sleep(args.every)


if __name__ == "__main__":
    sys.exit(main())
