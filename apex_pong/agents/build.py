"""Networks from the run's settings, in one place: the learner core, a torch policy and the
spaces they are built for, and the replay pieces the algorithm goes with (its adder, its replay,
its learner batch and what a replay item counts in the replay ratio). Every trainer, the
evaluator, ``apex-pong eval`` and the fine-tuning check build through here, so a new network
setting is wired once, and ``cfg.recurrent`` (r2d2: sequences) is chosen here, not in each
trainer. Importing this module imports no torch (the DQN actors act in numpy)."""

from __future__ import annotations

from typing import Any

from apex_pong.config import TrainConfig, lstm_size_of, replay_obs_type
from apex_pong.replay import NStepAdder, SequenceAdder, make_replay, make_sequence_replay

__all__ = [
    "learner_batch",
    "make_learner",
    "make_policy",
    "make_run_adder",
    "make_run_replay",
    "network_kwargs",
    "network_spec",
    "replay_units",
    "state_size",
]


def network_spec(cfg: TrainConfig) -> tuple[tuple[int, ...], int]:
    """The observation shape and number of actions of ``cfg``'s env (from a probe env)."""
    from apex_pong.envs import RefractivePongEnv

    probe = RefractivePongEnv(**cfg.env_kwargs())
    try:
        return tuple(int(d) for d in probe.observation_space.shape), int(probe.action_space.n)
    finally:
        probe.close()


def network_kwargs(cfg: TrainConfig, obs_shape: tuple[int, ...], num_actions: int) -> dict[str, Any]:
    """The network a run with ``cfg`` builds, as ``DQNLearnerCore`` records it (``network``)."""
    kwargs: dict[str, Any] = {
        "obs_shape": [int(d) for d in obs_shape],
        "num_actions": int(num_actions),
        "noisy": cfg.noisy_net,
        "dueling": bool(cfg.dueling),
        "hidden": [int(h) for h in cfg.hidden],
    }
    if cfg.recurrent:
        from apex_pong.agents.r2d2_learner import RECURRENT, resolve_lstm_size

        kwargs.update(kind=RECURRENT, lstm_size=resolve_lstm_size(cfg.lstm_size, obs_shape))
    return kwargs


def make_run_replay(
    cfg: TrainConfig,
    obs_shape: tuple[int, ...],
    capacity: int | None = None,
    seed: int = 0,
    state_size: int = 0,
) -> Any:
    """The run's replay: transitions, or for r2d2 ``cfg.replay_slots()`` sequences of
    ``burn_in + unroll`` steps with LSTM states of ``state_size`` (:func:`state_size`);
    ``capacity`` in the replay's items (default: the run's, :meth:`TrainConfig.replay_slots`)."""
    if cfg.recurrent:
        return make_sequence_replay(
            obs_type=replay_obs_type(cfg.obs), capacity=capacity or cfg.replay_slots(),
            sequence_length=cfg.burn_in + cfg.unroll, obs_shape=obs_shape, state_size=state_size,
            prioritized=cfg.prioritized, alpha=cfg.priority_alpha, beta0=cfg.priority_beta0,
            eps=cfg.priority_eps, seed=seed,
        )  # fmt: skip
    return make_replay(
        obs_type=replay_obs_type(cfg.obs),
        capacity=capacity or cfg.replay_capacity,
        obs_shape=obs_shape,
        prioritized=cfg.prioritized,
        alpha=cfg.priority_alpha,
        beta0=cfg.priority_beta0,
        eps=cfg.priority_eps,
        seed=seed,
        frame_stack=cfg.frame_stack,
    )


def make_run_adder(cfg: TrainConfig) -> Any:
    """The run's adder: n-step transitions, or r2d2's sequences."""
    if cfg.recurrent:
        return SequenceAdder(
            cfg.envs, burn_in=cfg.burn_in, unroll=cfg.unroll, period=cfg.period,
            obs_type=replay_obs_type(cfg.obs), frame_stack=cfg.frame_stack,
        )  # fmt: skip
    return NStepAdder(cfg.envs, cfg.n_step, cfg.gamma, replay_obs_type(cfg.obs), cfg.frame_stack)


def replay_units(cfg: TrainConfig) -> tuple[int, int]:
    """What one replay item counts as in the replay ratio: ``(transitions a sampled item
    trains, transitions an inserted item adds)``; a transition is 1 and 1, an r2d2 sequence
    ``unroll`` and ``period`` (the steps it trains on, the new steps it brings)."""
    return (cfg.unroll, cfg.period) if cfg.recurrent else (1, 1)


def learner_batch(cfg: TrainConfig) -> int:
    """Replay items per learner update: ``batch_size`` transitions, or r2d2's ``sequence_batch``."""
    return cfg.sequence_batch if cfg.recurrent else cfg.batch_size


def state_size(cfg: TrainConfig, obs_shape: tuple[int, ...]) -> int:
    """The recurrent state's size of ``cfg``'s network (0 for a feed-forward one); no torch."""
    if not cfg.recurrent:
        return 0
    return lstm_size_of(cfg.lstm_size, "pixels" if len(obs_shape) == 3 else "state")


def make_learner(
    cfg: TrainConfig,
    obs_shape: tuple[int, ...] | None = None,
    num_actions: int | None = None,
    *,
    device: str | None = None,
) -> Any:
    """The run's :class:`~apex_pong.agents.learner.DQNLearnerCore`, or for r2d2 its
    :class:`~apex_pong.agents.r2d2_learner.R2D2LearnerCore` (``device``: ``cfg.device``)."""
    from apex_pong.agents.learner import DQNLearnerCore, resolve_device

    if obs_shape is None or num_actions is None:
        obs_shape, num_actions = network_spec(cfg)
    if cfg.recurrent:
        from apex_pong.agents.r2d2_learner import R2D2LearnerCore

        return R2D2LearnerCore(
            obs_shape=obs_shape, num_actions=num_actions, noisy=cfg.noisy_net, dueling=cfg.dueling,
            hidden=tuple(cfg.hidden), sigma_0=cfg.noisy_sigma0, lstm_size=cfg.lstm_size,
            burn_in=cfg.burn_in, n=cfg.n_step, gamma=cfg.gamma, eta=cfg.priority_eta, lr=cfg.lr,
            adam_eps=cfg.adam_eps, grad_clip=cfg.grad_clip,
            target_update_interval=cfg.target_update_interval,
            device=str(resolve_device(device or cfg.device)), precision=cfg.precision, seed=cfg.seed,
        )  # fmt: skip
    return DQNLearnerCore(
        obs_shape=obs_shape,
        num_actions=num_actions,
        noisy=cfg.noisy_net,
        dueling=cfg.dueling,
        hidden=tuple(cfg.hidden),
        sigma_0=cfg.noisy_sigma0,
        lr=cfg.lr,
        adam_eps=cfg.adam_eps,
        grad_clip=cfg.grad_clip,
        target_update_interval=cfg.target_update_interval,
        double_q=cfg.double_q,
        device=str(resolve_device(device or cfg.device)),
        precision=cfg.precision,
        compile=cfg.compile_learner,
        seed=cfg.seed,
    )


def make_policy(
    cfg: TrainConfig,
    obs_shape: tuple[int, ...],
    num_actions: int,
    *,
    device: str = "cpu",
    num_envs: int = 1,
    seed: int | None = None,
) -> Any:
    """A torch policy of the run's network for weights from the learner (``set_weights``, its
    ``net``): :class:`~apex_pong.agents.policy.Policy`, or for r2d2 a
    :class:`~apex_pong.agents.recurrent_policy.RecurrentPolicy` over ``num_envs`` games (greedy
    evaluation of a distributed run, which carries the LSTM state; an Ape-X R2D2 actor)."""
    if cfg.recurrent:
        from apex_pong.agents.r2d2_learner import network_from_record
        from apex_pong.agents.recurrent_policy import RecurrentPolicy

        record = {**network_kwargs(cfg, obs_shape, num_actions), "sigma_0": cfg.noisy_sigma0}
        net = network_from_record(record).to(device).requires_grad_(False)
        return RecurrentPolicy(net, num_envs, seed=seed)
    from apex_pong.agents.policy import Policy

    return Policy(
        obs_shape,
        num_actions,
        noisy=cfg.algo == "noisy",
        dueling=cfg.dueling,
        hidden=tuple(cfg.hidden),
        sigma_0=cfg.noisy_sigma0,
        device=device,
        seed=seed,
    )
