"""apex-pong: Ape-X style distributed DQN and noisy-net DQN on a refractive Pong.

``import apex_pong`` registers ``apex_pong/RefractivePong-v0`` with gymnasium;
``apex_pong.train(TrainConfig(...))`` trains without the CLI (see :mod:`apex_pong.api`) and
``apex_pong.load_policy("runs/<run>")`` gives its greedy policy (see :mod:`apex_pong.inference`).
"""

__version__ = "0.1.0"

from apex_pong import envs as _envs  # noqa: F401  (registers the environment)
from apex_pong.api import train
from apex_pong.config import TrainConfig
from apex_pong.inference import GreedyPolicy, load_policy

__all__ = ["GreedyPolicy", "TrainConfig", "__version__", "load_policy", "train"]
