"""Settings in and out: a dict or a TOML file onto the defaults (unknown keys, wrong types and
older names handled), and a run's ``config.toml`` with its record tables."""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import fields
from pathlib import Path
from typing import Any

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser as the `tomli` package (a dependency there)
    import tomli as tomllib

from apex_pong.config.constants import LEGACY_GROUPS, RECORD_TABLES
from apex_pong.config.settings import FIELD_NAMES, TrainConfig, unknown_setting_message

__all__ = [
    "SECTION_ALIASES",
    "config_from_dict",
    "dump_toml",
    "known_sections",
    "legacy_settings",
    "load_records",
    "load_toml",
    "resolve_config",
    "tomllib",
]


def config_from_dict(values: dict[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """Overlay `values` on `base` (defaults when None); unknown keys and wrong types raise ValueError."""
    values = legacy_settings(values)
    unknown = sorted(set(values) - set(FIELD_NAMES), key=str)
    if unknown:
        raise ValueError(unknown_setting_message(unknown[0]))
    cfg = dataclasses.replace(base or TrainConfig(), **_coerce(values))
    return cfg


def legacy_settings(values: dict[str, Any]) -> dict[str, Any]:
    """Settings of older runs: ``train_freq`` (env steps per update of the sequential trainer)
    became ``samples_per_insert`` = batch_size / train_freq; Ape-X runs never used it."""
    if "train_freq" not in values:
        return values
    out = dict(values)
    train_freq = out.pop("train_freq")
    if int(out.get("num_actors", 0)) == 0 and isinstance(train_freq, (int, float)) and train_freq > 0:
        out["samples_per_insert"] = float(out.get("batch_size", TrainConfig.batch_size)) / float(train_freq)
    return out


# What a field's declared type accepts from TOML or Python (ints where floats are expected).
_TYPE_CHECKS: dict[str, tuple[str, Any]] = {
    "bool": ("true or false", lambda v: isinstance(v, bool)),
    "int": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "float": ("a number", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)),
    "str": ("a string", lambda v: isinstance(v, str)),
    "list": ("a list", lambda v: isinstance(v, list)),
}


def _coerce(values: dict[str, Any]) -> dict[str, Any]:
    """Check each value against its field's type; ints become floats where floats are expected."""
    out = dict(values)
    types = {f.name: str(f.type) for f in fields(TrainConfig)}
    for key, value in values.items():
        declared = types[key]
        optional = declared.endswith(" | None")
        base = declared.removesuffix(" | None")
        if value is None and optional:
            continue
        check = _TYPE_CHECKS.get(base)
        if check is not None and not check[1](value):
            allowed = check[0] + (" (or unset)" if optional else "")
            raise ValueError(f"{key}={value!r} has the wrong type; allowed: {allowed}")
        if base == "float" and isinstance(value, int):
            out[key] = float(value)
    return out


# Section names of an older layout still read, old name -> current group (e.g. a renamed group).
SECTION_ALIASES: dict[str, str] = LEGACY_GROUPS


def known_sections() -> frozenset[str]:
    """TOML section names a settings file may use: the field groups (from the field metadata),
    with spaces or underscores, plus :data:`SECTION_ALIASES`."""
    groups = {str(f.metadata["group"]) for f in fields(TrainConfig)}
    names = groups | {g.replace(" ", "_") for g in groups} | set(SECTION_ALIASES) | set(LEGACY_GROUPS)
    return frozenset(names)


def _read_toml_file(path: Path) -> dict[str, Any]:
    """The TOML of a settings file; ValueError (one line) for a missing one, a folder, a device,
    a FIFO (refused before it is opened: opening one blocks), more than 1 MiB, text that is not
    UTF-8, a file the OS will not read, or invalid TOML (apex_pong.config.reading)."""
    from apex_pong.config.reading import read_small_text

    text = read_small_text(path, "config file")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {str(path)!r} is not valid TOML: {exc}") from None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a settings file: flat keys, or keys under any [group] tables (merged)."""
    path = Path(path)
    data = _read_toml_file(path)
    flat: dict[str, Any] = {}
    sections = known_sections()
    for key, value in data.items():
        if key in RECORD_TABLES:
            continue
        if isinstance(value, dict) and key not in FIELD_NAMES:
            if key not in sections:
                close = difflib.get_close_matches(key, sorted(sections), n=1, cutoff=0.6)
                hint = (
                    f"did you mean [{close[0]}]?"
                    if close
                    else "allowed: " + ", ".join(sorted(s for s in sections if " " not in s))
                )
                raise ValueError(f"config file {str(path)!r}: unknown section [{key}]; {hint}")
            for name, inner in value.items():
                if isinstance(inner, dict):
                    raise ValueError(
                        f"config file {str(path)!r}: [{key}.{name}] is a table; allowed: settings "
                        "directly under a group section"
                    )
                if name in flat:
                    raise ValueError(f"config file {str(path)!r}: setting {name!r} is given twice")
                flat[name] = inner
        else:
            if key in flat:
                raise ValueError(f"config file {str(path)!r}: setting {key!r} is given twice")
            flat[key] = value
    return flat


def resolve_config(file: str | Path | None, overrides: dict[str, Any]) -> TrainConfig:
    """Defaults < settings file < CLI overrides; validated."""
    cfg = TrainConfig()
    if file is not None:
        cfg = config_from_dict(load_toml(file), cfg)
    cfg = config_from_dict(overrides, cfg)
    return cfg.validate()


def load_records(path: str | Path) -> dict[str, dict[str, Any]]:
    """The record tables (``RECORD_TABLES``) of a run's config.toml ({} when it has none)."""
    path = Path(path)
    if not path.exists():
        return {}
    data = _read_toml_file(path)
    return {k: dict(v) for k, v in data.items() if k in RECORD_TABLES and isinstance(v, dict)}


def dump_toml(cfg: TrainConfig, records: dict[str, dict[str, Any]] | None = None) -> str:
    """The resolved settings as TOML text, grouped as in the dataclass; ``records`` (tables of
    ``RECORD_TABLES``) are written after them."""
    import tomli_w

    groups: dict[str, dict[str, Any]] = {}
    values = cfg.to_saved_dict()
    for f in fields(TrainConfig):
        if f.name in values:
            groups.setdefault(f.metadata["group"].replace(" ", "_"), {})[f.name] = values[f.name]
    for name, table in (records or {}).items():
        if name not in RECORD_TABLES:
            raise ValueError(f"record table {name!r} is not allowed; allowed: {', '.join(RECORD_TABLES)}")
        groups[name] = dict(table)
    return tomli_w.dumps(groups)
