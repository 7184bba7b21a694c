"""Agents: Q-networks, noisy layers, the n-step double-Q loss, the learner core and the actor policy.

No Ray here: ``apex/`` wraps these objects in Ray actors, and the sequential trainer uses them directly.
"""

from apex_pong.agents.learner import DQNLearnerCore, flush_denormals, resolve_device
from apex_pong.agents.losses import LossOutput, batch_tensors, double_q_loss, double_q_td
from apex_pong.agents.networks import DuelingHead, MLPTorso, NatureEncoder, QHead, QNetwork
from apex_pong.agents.noisy import NoisyLinear, noisy_sigma_mean, reset_noise
from apex_pong.agents.policy import Policy, apex_epsilons, exp_epsilon, linear_epsilon

__all__ = [
    "DQNLearnerCore",
    "DuelingHead",
    "LossOutput",
    "MLPTorso",
    "NatureEncoder",
    "NoisyLinear",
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
