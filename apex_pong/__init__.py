"""apex-pong: Ape-X style distributed DQN and noisy-net DQN on a refractive Pong.

``import apex_pong`` registers ``apex_pong/RefractivePong-v0`` with gymnasium;
``apex_pong.train(TrainConfig(...))`` trains without the CLI (see :mod:`apex_pong.api`).
"""

__version__ = "0.1.0"

from apex_pong import envs as _envs  # noqa: F401  (registers the environment)
from apex_pong.api import train
from apex_pong.config import TrainConfig

__all__ = ["TrainConfig", "__version__", "train"]
