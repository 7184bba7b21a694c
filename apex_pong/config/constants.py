"""The settings' fixed vocabularies: the allowed values of the settings that take one of a few."""

from __future__ import annotations

from importlib import metadata


def package_version() -> str:
    """The installed apex-pong's version (its package metadata: pyproject.toml's ``version``)."""
    try:
        return metadata.version("apex-pong")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "0+unknown"


ALGOS = ("dqn", "noisy", "r2d2")
OBS_TYPES = ("state", "state-positions", "pixels")
#: Observation types that are one float32 vector: an MLP's input, the replay's "state" storage.
#: ``state-positions`` is the state without its velocities, ``frame_stack`` frames of it.
VECTOR_OBS_TYPES = ("state", "state-positions")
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


# R2D2's LSTM units when ``lstm_size`` is 0. Kapturowski et al. 2019 (Atari): 512 after the conv
# stack; for state vectors, this project's choice (apex_pong.agents.recurrent explains it).
DEFAULT_LSTM_PIXELS = 512
DEFAULT_LSTM_STATE = 64


def lstm_size_of(lstm_size: int, obs: str) -> int:
    """``lstm_size``, or for 0 the default of observation type ``obs`` (512 for pixels, 64 for a
    vector). Here, below every layer that needs it, so that a replay shard sizes its sequences'
    stored states without importing torch."""
    if lstm_size:
        return int(lstm_size)
    return DEFAULT_LSTM_STATE if is_vector_obs(obs) else DEFAULT_LSTM_PIXELS


def is_vector_obs(obs: str) -> bool:
    """True for an observation that is one float32 vector (``state``, ``state-positions``)."""
    return obs in VECTOR_OBS_TYPES


def replay_obs_type(obs: str) -> str:
    """How the replay and the n-step adder store ``obs``: ``"state"`` (float32 vectors of any
    length) or ``"pixels"`` (frames, each kept once); ValueError for an unknown type."""
    if obs not in OBS_TYPES:
        raise ValueError(f"obs={obs!r} is not allowed; allowed: {', '.join(OBS_TYPES)}")
    return "state" if is_vector_obs(obs) else "pixels"
