"""Refractive Pong environments (single and vector) and their registration.

``import apex_pong`` registers ``apex_pong/RefractivePong-v0`` (``gymnasium.make`` gives the
single env, ``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`` the numpy
vector env). ``ENV_PRESETS`` holds the paper's four media; ``make_env_kwargs`` merges and
validates.

The env truncates by itself (``max_episode_steps``, default 20,000), so the registration sets no
``TimeLimit``. Note that ``gymnasium.make(ENV_ID, max_episode_steps=N)`` is taken by gymnasium
(it adds a ``TimeLimit(N)`` wrapper over the env's own limit); ``make_vec`` passes it to the
vector env.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from apex_pong.envs.medium import Medium, RandomWalkMedium, ScheduleMedium, StaticMedium
from apex_pong.envs.params import DEFAULTS, EnvParams, Geometry, make_params
from apex_pong.envs.pong import POSITIONS_LAYOUT, STATE_LAYOUT, RefractivePongEnv

ENV_ID = "apex_pong/RefractivePong-v0"

#: The paper's environments (figs. 4-7): keyword arguments for either env class.
ENV_PRESETS: dict[str, dict[str, Any]] = {
    "baseline": {"refraction_speed": 1.0, "medium": "static"},
    "half-speed": {"refraction_speed": 0.5, "medium": "static"},
    "double-speed": {"refraction_speed": 2.0, "medium": "static"},
    "changing": {"refraction_speed": 1.0, "medium": "random_walk"},
}


def make_env_kwargs(preset: str, **overrides: Any) -> dict[str, Any]:
    """The preset's kwargs with ``overrides`` on top, validated (raises ``ValueError``)."""
    if preset not in ENV_PRESETS:
        raise ValueError(f"preset={preset!r} is not one of {sorted(ENV_PRESETS)}")
    kwargs = {**ENV_PRESETS[preset], **overrides}
    make_params(**kwargs)
    return kwargs


if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="apex_pong.envs.pong:RefractivePongEnv",
        vector_entry_point="apex_pong.envs.vector:RefractivePongVectorEnv",
    )

__all__ = [
    "DEFAULTS",
    "ENV_ID",
    "ENV_PRESETS",
    "POSITIONS_LAYOUT",
    "STATE_LAYOUT",
    "EnvParams",
    "Geometry",
    "Medium",
    "RandomWalkMedium",
    "RefractivePongEnv",
    "ScheduleMedium",
    "StaticMedium",
    "make_env_kwargs",
    "make_params",
]
