"""Every training setting as one typed dataclass, read from TOML and overridden from the CLI.

:class:`TrainConfig` (:mod:`~apex_pong.config.settings`) is the single source of the settings:
``apex-pong train --help`` is generated from its fields' help texts, a run directory's
``config.toml`` is its ``to_dict()``, and ``--config FILE.toml`` plus CLI flags are merged by
:func:`resolve_config` (:mod:`~apex_pong.config.files`). The value checks
(:mod:`~apex_pong.config.checks`), the allowed values (:mod:`~apex_pong.config.constants`),
Redis URLs (:mod:`~apex_pong.config.urls`) and bounded reads of a file a user names
(:mod:`~apex_pong.config.reading`) sit beside it. This package imports nothing of the trainers,
the store or Ray: it is the bottom layer every other one reads its settings from.
"""

from apex_pong.config.constants import (
    ALGOS,
    DEVICES,
    EPSILON_SCHEDULES,
    LEGACY_GROUPS,
    MEDIUM_SYNC,
    OBS_TYPES,
    PIN_MODES,
    PRECISIONS,
    RECORD_TABLES,
    VECTOR_OBS_TYPES,
    is_vector_obs,
    lstm_size_of,
    replay_obs_type,
)
from apex_pong.config.files import (
    SECTION_ALIASES,
    config_from_dict,
    dump_toml,
    known_sections,
    legacy_settings,
    load_records,
    load_toml,
    resolve_config,
    tomllib,
)
from apex_pong.config.settings import FIELD_NAMES, TrainConfig, unknown_setting_message

__all__ = [
    "ALGOS",
    "DEVICES",
    "EPSILON_SCHEDULES",
    "FIELD_NAMES",
    "LEGACY_GROUPS",
    "MEDIUM_SYNC",
    "OBS_TYPES",
    "PIN_MODES",
    "PRECISIONS",
    "RECORD_TABLES",
    "SECTION_ALIASES",
    "VECTOR_OBS_TYPES",
    "TrainConfig",
    "config_from_dict",
    "dump_toml",
    "is_vector_obs",
    "known_sections",
    "legacy_settings",
    "load_records",
    "load_toml",
    "lstm_size_of",
    "replay_obs_type",
    "resolve_config",
    "tomllib",
    "unknown_setting_message",
]
