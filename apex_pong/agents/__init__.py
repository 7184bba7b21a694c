"""Agents: Q-networks, noisy layers, the n-step double-Q loss, the learner core and the actor policy;
and the recurrent agent's parts (R2D2): its network, its loss and the value rescaling.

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
    from apex_pong.agents.r2d2_loss import (
        R2D2LossOutput,
        r2d2_loss,
        r2d2_td,
        sequence_priorities,
        sequence_tensors,
    )
    from apex_pong.agents.recurrent import RecurrentQNetwork
    from apex_pong.agents.value_rescale import inverse_value_rescale, value_rescale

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
    "R2D2LossOutput": "apex_pong.agents.r2d2_loss",
    "r2d2_loss": "apex_pong.agents.r2d2_loss",
    "r2d2_td": "apex_pong.agents.r2d2_loss",
    "sequence_priorities": "apex_pong.agents.r2d2_loss",
    "sequence_tensors": "apex_pong.agents.r2d2_loss",
    "RecurrentQNetwork": "apex_pong.agents.recurrent",
    "inverse_value_rescale": "apex_pong.agents.value_rescale",
    "value_rescale": "apex_pong.agents.value_rescale",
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
    "R2D2LossOutput",
    "RecurrentQNetwork",
    "apex_epsilons",
    "batch_tensors",
    "double_q_loss",
    "double_q_td",
    "exp_epsilon",
    "flush_denormals",
    "inverse_value_rescale",
    "linear_epsilon",
    "noisy_sigma_mean",
    "r2d2_loss",
    "r2d2_td",
    "reset_noise",
    "resolve_device",
    "sequence_priorities",
    "sequence_tensors",
    "value_rescale",
]

__getattr__, __dir__ = lazy_names(__name__, _LAZY, globals())
