"""Agents: Q-networks, noisy layers, the n-step double-Q loss, the learner core and the actor policy.

No Ray here: ``apex/`` wraps these objects in Ray actors, and the sequential trainer uses them directly.

The names below are imported on first use (PEP 562): a state-observation Ape-X actor needs only
the exploration schedules and :class:`~apex_pong.agents.numpy_policy.NumpyMLPPolicy`, and its
process does without torch (``from apex_pong.agents import Policy`` imports torch as before).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from apex_pong.agents.lazy import lazy_names

if TYPE_CHECKING:
    from apex_pong.agents.exploration import apex_epsilons, exp_epsilon, linear_epsilon
    from apex_pong.agents.learner import DQNLearnerCore, flush_denormals, resolve_device
    from apex_pong.agents.losses import LossOutput, batch_tensors, double_q_loss, double_q_td
    from apex_pong.agents.networks import DuelingHead, MLPTorso, NatureEncoder, QHead, QNetwork
    from apex_pong.agents.noisy import NoisyLinear, noisy_sigma_mean, reset_noise
    from apex_pong.agents.numpy_policy import NumpyMLPPolicy
    from apex_pong.agents.policy import Policy

_LAZY = {
    "apex_epsilons": "apex_pong.agents.exploration",
    "exp_epsilon": "apex_pong.agents.exploration",
    "linear_epsilon": "apex_pong.agents.exploration",
    "DQNLearnerCore": "apex_pong.agents.learner",
    "flush_denormals": "apex_pong.agents.learner",
    "resolve_device": "apex_pong.agents.learner",
    "LossOutput": "apex_pong.agents.losses",
    "batch_tensors": "apex_pong.agents.losses",
    "double_q_loss": "apex_pong.agents.losses",
    "double_q_td": "apex_pong.agents.losses",
    "DuelingHead": "apex_pong.agents.networks",
    "MLPTorso": "apex_pong.agents.networks",
    "NatureEncoder": "apex_pong.agents.networks",
    "QHead": "apex_pong.agents.networks",
    "QNetwork": "apex_pong.agents.networks",
    "NoisyLinear": "apex_pong.agents.noisy",
    "noisy_sigma_mean": "apex_pong.agents.noisy",
    "reset_noise": "apex_pong.agents.noisy",
    "NumpyMLPPolicy": "apex_pong.agents.numpy_policy",
    "Policy": "apex_pong.agents.policy",
}

__all__ = [
    "DQNLearnerCore",
    "DuelingHead",
    "LossOutput",
    "MLPTorso",
    "NatureEncoder",
    "NoisyLinear",
    "NumpyMLPPolicy",
    "Policy",
    "QHead",
    "QNetwork",
    "apex_epsilons",
    "batch_tensors",
    "double_q_loss",
    "double_q_td",
    "exp_epsilon",
    "flush_denormals",
    "linear_epsilon",
    "noisy_sigma_mean",
    "reset_noise",
    "resolve_device",
]

__getattr__, __dir__ = lazy_names(__name__, _LAZY, globals())
