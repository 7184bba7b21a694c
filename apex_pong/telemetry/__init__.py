"""Telemetry: Prometheus metrics (`Metrics`), the terminal progress display (`Progress`) and the
Grafana dashboards' generator (`apex_pong.telemetry.dashboards`)."""

from apex_pong.telemetry.metric_specs import METRICS, MetricSpec
from apex_pong.telemetry.metrics import Metrics
from apex_pong.telemetry.progress import Progress

__all__ = ["METRICS", "MetricSpec", "Metrics", "Progress"]
