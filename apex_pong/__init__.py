"""apex-pong: Ape-X style distributed DQN and noisy-net DQN on a refractive Pong.

``import apex_pong`` registers ``apex_pong/RefractivePong-v0`` with gymnasium.
"""

__version__ = "0.1.0"

from apex_pong import envs as _envs  # noqa: F401  (registers the environment)
