"""Telemetry: Prometheus metrics (`Metrics`), the terminal progress display (`Progress`) and the
Grafana dashboards' generator (`apex_pong.telemetry.dashboards`)."""

from apex_pong.telemetry.metrics import METRICS, Metrics, MetricSpec
from apex_pong.telemetry.progress import Progress

__all__ = ["METRICS", "MetricSpec", "Metrics", "Progress"]
