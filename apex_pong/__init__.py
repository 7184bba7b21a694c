"""apex-pong: Ape-X style distributed DQN and noisy-net DQN on a refractive Pong.

``import apex_pong`` registers ``apex_pong/RefractivePong-v0`` with gymnasium;
``apex_pong.train(TrainConfig(...))`` trains without the CLI (see :mod:`apex_pong.api`) and
``apex_pong.load_policy("runs/<run>")`` gives its greedy policy (see :mod:`apex_pong.policy`).

``train``, ``load_policy`` and ``GreedyPolicy`` are imported on first use: a process that only
needs numpy (a replay shard's Ray worker) imports the package without torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from apex_pong import envs as _envs  # noqa: F401  (registers the environment)
from apex_pong.agents.lazy import lazy_names
from apex_pong.config import TrainConfig
from apex_pong.config.constants import package_version

__version__ = package_version()

if TYPE_CHECKING:
    from apex_pong.api import train
    from apex_pong.policy.greedy import GreedyPolicy, load_policy

__all__ = ["GreedyPolicy", "TrainConfig", "__version__", "load_policy", "train"]

_LAZY = {
    "train": "apex_pong.api",
    "GreedyPolicy": "apex_pong.policy.greedy",
    "load_policy": "apex_pong.policy.greedy",
}

__getattr__, __dir__ = lazy_names(__name__, _LAZY, globals())
