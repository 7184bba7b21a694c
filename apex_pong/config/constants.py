"""The settings' fixed vocabularies: the allowed values of the settings that take one of a few."""

from __future__ import annotations

from importlib import metadata


def package_version() -> str:
    """The installed apex-pong's version (its package metadata: pyproject.toml's ``version``)."""
    try:
        return metadata.version("apex-pong")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "0+unknown"


ALGOS = ("dqn", "noisy")
OBS_TYPES = ("state", "pixels")
EPSILON_SCHEDULES = ("exp", "linear")
DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("fp32", "bf16")
PIN_MODES = ("auto", "off")  # apex_pong.apex.placement
MEDIUM_SYNC = ("none", "shared")  # apex_pong.apex.shared_medium
#: Older names of TOML tables, still read (settings are flat keys; tables only group them).
LEGACY_GROUPS = {"environment": "env"}
#: Tables of a run's config.toml that record facts, not settings (never read back as settings):
#: ``init_from_source`` says where fine-tuned weights came from (apex_pong.run.init_from).
RECORD_TABLES = ("init_from_source", "identity")
