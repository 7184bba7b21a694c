"""Networks from the run's settings, in one place: the learner core, a torch policy and the
spaces they are built for. Every trainer, the evaluator, ``apex-pong eval`` and the fine-tuning
check build through here, so a new network setting is wired once."""

from __future__ import annotations

from typing import Any

from apex_pong.config import TrainConfig

__all__ = ["make_learner", "make_policy", "network_kwargs", "network_spec"]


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
    cfg: TrainConfig, obs_shape: tuple[int, ...], num_actions: int, *, device: str = "cpu"
) -> Any:
    """A torch :class:`~apex_pong.agents.policy.Policy` of the run's network (for weights from
    the learner: greedy evaluation of a distributed run)."""
    from apex_pong.agents.policy import Policy

    return Policy(
        obs_shape,
        num_actions,
        noisy=cfg.algo == "noisy",
        dueling=cfg.dueling,
        hidden=tuple(cfg.hidden),
        sigma_0=cfg.noisy_sigma0,
        device=device,
    )
