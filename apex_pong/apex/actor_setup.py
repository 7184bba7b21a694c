"""What sets actor i of N apart: its games' epsilons, its seed, the policy it acts with and the
initial priorities it sends (an n-step transition's |TD|, or r2d2's sequence priorities)."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apex_pong.agents.exploration import apex_epsilons
from apex_pong.config import TrainConfig, is_vector_obs

__all__ = [
    "actor_epsilons",
    "actor_policy_class",
    "actor_priorities",
    "actor_seed",
    "make_actor_policy",
    "mean_epsilon",
]


def mean_epsilon(cfg: TrainConfig) -> float:
    """The mean epsilon over every game of every actor (0 for noisy nets): ``metrics.csv``'s."""
    return float(np.mean([actor_epsilons(cfg, i, cfg.num_actors).mean() for i in range(cfg.num_actors)]))


def actor_epsilons(cfg: TrainConfig, actor_id: int, num_actors: int) -> np.ndarray:
    """Epsilons ``(K,)`` of actor ``actor_id``'s games: Ape-X's spread over all N x K games (game j
    of actor i takes index i K + j); zeros for noisy-net (greedy on its own noise).

    Ape-X gives every one of its explorers a fixed epsilon; here an explorer is a game, so game j
    of DQN actor i of N (K games each) uses eps_g = base^(1 + alpha g / (N K - 1)) with
    g = i K + j (one epsilon per row of ``Policy.act``). Noisy-net actors act greedily on their
    own noise (the policy's seed differs per actor and per restart: :func:`actor_seed`)."""
    k = int(cfg.envs)
    if cfg.noisy_net:  # algo noisy, or a noisy r2d2
        return np.zeros(k)
    spread = apex_epsilons(num_actors * k, cfg.apex_epsilon_base, cfg.apex_epsilon_alpha)
    return spread[actor_id * k : (actor_id + 1) * k].copy()


def actor_policy_class(cfg: TrainConfig) -> type:
    """The actor's policy for ``cfg.obs``: numpy on vector observations, torch on pixels.

    On vector observations (``state``, ``state-positions``)
    :class:`~apex_pong.agents.numpy_policy.NumpyMLPPolicy`, the same MLP in numpy, so an actor's
    process never imports torch (1.3-1.8 s of CPU and about 200 MB each, while the learner starts
    beside it); on pixels the torch :class:`~apex_pong.agents.Policy` (a
    CNN, one torch thread). Ray starts actor workers with ``OMP_NUM_THREADS=1``, which numpy's
    BLAS follows too."""
    if is_vector_obs(cfg.obs):
        from apex_pong.agents.numpy_policy import NumpyMLPPolicy

        return NumpyMLPPolicy
    from apex_pong.agents.policy import Policy

    return Policy


def make_actor_policy(cfg: TrainConfig, obs_shape: tuple[int, ...], num_actions: int, seed: int) -> Any:
    """The actor's policy copy over its ``cfg.envs`` games: :func:`actor_policy_class`'s, or for
    r2d2 the torch :class:`~apex_pong.agents.recurrent_policy.RecurrentPolicy` (on every
    observation type: it carries the games' LSTM states), built by
    :func:`apex_pong.agents.build.make_policy`."""
    if cfg.recurrent:
        from apex_pong.agents.build import make_policy

        return make_policy(cfg, obs_shape, num_actions, num_envs=cfg.envs, seed=seed)
    return actor_policy_class(cfg)(
        obs_shape,
        num_actions,
        noisy=cfg.algo == "noisy",
        dueling=cfg.dueling,
        hidden=tuple(cfg.hidden),
        sigma_0=cfg.noisy_sigma0,
        seed=seed,
    )


def actor_priorities(cfg: TrainConfig, policy: Any) -> Callable[[Mapping[str, np.ndarray]], np.ndarray]:
    """``batch -> priorities`` the actor stamps its adds with: the policy's n-step |TD|, or for
    r2d2 its sequence priorities with the run's burn-in, n-step, gamma and eta."""
    if not cfg.recurrent:
        return policy.initial_priorities
    return functools.partial(
        policy.initial_priorities, burn_in=cfg.burn_in, n=cfg.n_step, gamma=cfg.gamma,
        eta=cfg.priority_eta, frame_stack=cfg.frame_stack,
    )  # fmt: skip


def actor_seed(cfg: TrainConfig, actor_id: int, incarnation: int = 0) -> int:
    """Seed of actor ``actor_id``'s games, epsilon draws and noise (another one after a restart)."""
    return (cfg.seed * 1_000_003 + 7919 * (actor_id + 1) + 104_729 * incarnation) % (2**31 - 1)
