"""The committed dashboards against Grafana's own schema, as grafana-foundation-sdk types it.

Each ``dashboards/*.json`` is parsed into the SDK's typed models (``Dashboard.from_json``, with
the SDK's panel and datasource plugins registered so that a panel's options, field config and
targets become the timeseries/stat/prometheus types), written back with the SDK's encoder, and
compared with the file: a key the schema does not know is dropped by the SDK, so it shows up as
lost; a value outside one of the schema's enums (draw style, legend mode, ...) is named too.
"""

from __future__ import annotations

import enum
import json
import typing
from pathlib import Path

import pytest

sdk = pytest.importorskip("grafana_foundation_sdk", reason="pip install grafana-foundation-sdk")
from grafana_foundation_sdk.cog.encoder import JSONEncoder  # noqa: E402
from grafana_foundation_sdk.cog.plugins import register_default_plugins  # noqa: E402
from grafana_foundation_sdk.models import dashboard as gdash  # noqa: E402
from grafana_foundation_sdk.models import prometheus, stat, timeseries  # noqa: E402

from apex_pong.telemetry.dashboards import DASHBOARDS, build_all  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
register_default_plugins()


def _lost(ours: typing.Any, theirs: typing.Any, path: str = "") -> list[str]:
    """Paths of what ``ours`` has and ``theirs`` (the SDK's re-encoding) lost or changed."""
    if isinstance(ours, dict):
        if not isinstance(theirs, dict):
            return [path]
        return [p for k, v in ours.items() for p in
                ([f"{path}/{k}"] if k not in theirs else _lost(v, theirs[k], f"{path}/{k}"))]  # fmt: skip
    if isinstance(ours, list):
        if not isinstance(theirs, list) or len(ours) != len(theirs):
            return [path]
        return [p for i, (a, b) in enumerate(zip(ours, theirs)) for p in _lost(a, b, f"{path}[{i}]")]
    return [] if ours == theirs else [f"{path}: {ours!r} != {theirs!r}"]


def _enum_errors(obj: typing.Any, path: str = "") -> list[str]:
    """Values of the typed model that are not members of the enum their field is typed with."""
    if isinstance(obj, list):
        return [e for i, x in enumerate(obj) for e in _enum_errors(x, f"{path}[{i}]")]
    if isinstance(obj, dict) or not hasattr(obj, "__dict__") or isinstance(obj, enum.Enum):
        return []
    try:
        hints = typing.get_type_hints(type(obj).__init__)
    except Exception:
        hints = {}
    errors = []
    for name, value in vars(obj).items():
        kinds = [h for h in typing.get_args(hints.get(name)) or (hints.get(name),) if isinstance(h, type)]
        for kind in kinds:
            allowed = {m.value for m in kind} if issubclass(kind, enum.Enum) else None
            if allowed and value is not None and not isinstance(value, kind) and value not in allowed:
                errors.append(f"{path}.{name}={value!r} (allowed: {sorted(m.value for m in kind)})")
        errors += _enum_errors(value, f"{path}.{name}")
    return errors


def _check(text: str) -> list[str]:
    ours = json.loads(text)
    model = gdash.Dashboard.from_json(ours)
    theirs = json.loads(json.dumps(model, cls=JSONEncoder))
    return _lost(ours, theirs) + _enum_errors(model)


@pytest.mark.parametrize("name", sorted(f"{stem}.json" for stem in DASHBOARDS))
def test_committed_dashboard_is_grafanas_schema(name):
    text = (ROOT / "dashboards" / name).read_text()
    assert text == build_all()[name], "dashboards/ is stale: python -m apex_pong.telemetry.dashboards"
    assert _check(text) == []
    model = gdash.Dashboard.from_json(json.loads(text))
    kinds = {"timeseries": timeseries.Options, "stat": stat.Options}
    for panel in model.panels:
        assert isinstance(panel.options, kinds[panel.type_val]), (panel.title, type(panel.options))
        assert all(isinstance(t, prometheus.Dataquery) for t in panel.targets), panel.title
        assert panel.datasource.uid == "apex-prometheus"


def test_the_schema_check_names_an_unknown_key_and_a_bad_enum_value():
    board = json.loads(build_all()["actors-replay.json"])
    board["panels"][0]["targets"][0]["legendFromat"] = "{{actor}}"
    board["panels"][0]["fieldConfig"]["defaults"]["custom"]["drawStyle"] = "lines"
    problems = _check(json.dumps(board))
    assert any("legendFromat" in p for p in problems), problems
    assert any("draw_style='lines'" in p for p in problems), problems
