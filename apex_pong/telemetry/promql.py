"""The PromQL of a dashboard file, read back: its panels' queries and the metric names they read.

What reads the committed ``dashboards/*.json`` (the panel check that stands in for Grafana, the
tests that hold every query to the exported names) takes it from here; the standard library is
all it needs, unlike the generator (:mod:`apex_pong.telemetry.dashboards`, a development tool).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

__all__ = ["all_expressions", "promql_metric_names"]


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
