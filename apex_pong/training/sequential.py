"""The sequential trainer (`apex-pong train --num-actors 0`): the paper's "DQN" and "Noisy".

One process, no Ray: a vector env of `envs` games, the n-step adder, a (prioritized) replay and
the learner core, the very objects the Ape-X actors and learner wrap. The learner samples
`samples_per_insert` transitions per transition inserted (the Ape-X rate limiter's ratio): one
update of `batch_size` per `batch_size / samples_per_insert` inserts; priorities go back to the replay; the
target network is copied every `target_update_interval` updates; a greedy evaluation runs every
`eval_interval` env steps and at the end.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from apex_pong.agents import (
    DQNLearnerCore,
    Policy,
    exp_epsilon,
    flush_denormals,
    linear_epsilon,
    resolve_device,
)
from apex_pong.config import TrainConfig
from apex_pong.envs.vector import RefractivePongVectorEnv
from apex_pong.replay import NStepAdder, make_replay
from apex_pong.run import records as _records
from apex_pong.run.evaluate import evaluate
from apex_pong.run.records import EpisodeLog, StopFlag, checkpoint_payload, run_summary
from apex_pong.run.rundir import RunDir, save_checkpoint
from apex_pong.run.runlog import RunLog
from apex_pong.store import open_store
from apex_pong.telemetry.progress import Progress
from apex_pong.training.acting import ActingLoop


def learner_threads(cfg: TrainConfig) -> int:
    """Torch threads for the learner. The MLP's matrices are too small to gain from a second
    thread, and two threads on two busy cores were seen to slow a step 30x here."""
    if cfg.torch_threads:
        return cfg.torch_threads
    return 1 if cfg.obs == "state" else max(1, torch.get_num_threads())


def make_learner(cfg: TrainConfig, obs_shape: tuple[int, ...], num_actions: int) -> DQNLearnerCore:
    return DQNLearnerCore(
        obs_shape=obs_shape,
        num_actions=num_actions,
        noisy=cfg.algo == "noisy",
        dueling=cfg.dueling,
        hidden=tuple(cfg.hidden),
        sigma_0=cfg.noisy_sigma0,
        lr=cfg.lr,
        adam_eps=cfg.adam_eps,
        grad_clip=cfg.grad_clip,
        target_update_interval=cfg.target_update_interval,
        double_q=cfg.double_q,
        device=str(resolve_device(cfg.device)),
        precision=cfg.precision,
        compile=cfg.compile_learner,
        seed=cfg.seed,
    )


def make_acting_policy(cfg: TrainConfig, learner: DQNLearnerCore) -> Policy:
    """One process: act with the learner's own online network (no weight copies).

    The acting noise and epsilon draws get a stream of their own, spawned from the run's seed
    (the learner's noise is seeded ``seed + 1`` by the learner core): acting must not replay the
    learner's noise draws.
    """
    return Policy.sharing(learner.online, seed=acting_seed(cfg.seed))


def acting_seed(seed: int) -> int:
    """The sequential trainer's acting seed: an independent stream of the run's ``seed``."""
    return int(np.random.SeedSequence([int(seed), 0xAC7]).generate_state(1)[0])


# Re-exported: the exporters bound before a run starts live in run/records.py.
PREOPENED_METRICS = _records.PREOPENED_METRICS
open_metrics = _records.open_metrics


def make_run_replay(cfg: TrainConfig, obs_shape: tuple[int, ...], capacity: int | None = None, seed: int = 0):
    return make_replay(
        obs_type=cfg.obs,
        capacity=capacity or cfg.replay_capacity,
        obs_shape=obs_shape,
        prioritized=cfg.prioritized,
        alpha=cfg.priority_alpha,
        beta0=cfg.priority_beta0,
        eps=cfg.priority_eps,
        seed=seed,
        frame_stack=cfg.frame_stack,
    )


def epsilon_at(cfg: TrainConfig, env_steps: int) -> float:
    if cfg.algo == "noisy":
        return 0.0
    if cfg.epsilon_schedule == "exp":
        return exp_epsilon(env_steps, cfg.epsilon0, cfg.epsilon_decay_steps, cfg.epsilon_floor)
    return linear_epsilon(env_steps, cfg.epsilon0, cfg.epsilon_floor, cfg.epsilon_decay_steps)


def train_sequential(cfg: TrainConfig, run: RunDir, resume: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train until `cfg.env_steps`; returns the summary also written to summary.json.

    The calling thread keeps torch's thread count and flush-denormal mode set here.
    """
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(learner_threads(cfg))
    flush_denormals()  # this thread trains (Adam's subnormal second moments are slow on x86)
    env_kwargs = cfg.env_kwargs()
    venv = RefractivePongVectorEnv(cfg.envs, **env_kwargs)
    obs_shape = tuple(venv.single_observation_space.shape)
    num_actions = int(venv.single_action_space.n)
    learner = make_learner(cfg, obs_shape, num_actions)
    if resume is None and cfg.init_from:  # fine-tuning: the source's online and target weights
        from apex_pong.run.init_from import fine_tune_state
        from apex_pong.run.rundir import load_checkpoint

        fine_tune_state(learner, load_checkpoint(cfg.init_from))
    policy = make_acting_policy(cfg, learner)
    replay = make_run_replay(cfg, obs_shape, seed=cfg.seed)
    beta_horizon = max(1, cfg.env_steps)
    adder = NStepAdder(cfg.envs, cfg.n_step, cfg.gamma, cfg.obs, cfg.frame_stack)

    env_steps = 0
    wall_offset = 0.0
    seed_offset = 0
    if resume is not None:
        learner.load_state_dict(resume["learner"])
        env_steps = int(resume["counters"]["env_steps"])
        wall_offset = float(resume["counters"]["wall_time_s"])
        seed_offset = int(resume["counters"].get("resumes", 0)) + 1
    start_env_steps = env_steps
    counters = {"resumes": seed_offset}

    metrics = open_metrics(cfg, run.path.name, actors=[0])
    store = open_store(cfg, run.path.name, on_error=metrics.store_error)  # None without --redis-url
    run.store = store
    progress = Progress(total=cfg.env_steps, enabled=cfg.progress, initial=env_steps)
    episodes = EpisodeLog(run, metrics, progress)
    loop = ActingLoop(
        venv, policy, adder, seed=cfg.seed + 1000 * seed_offset, vector_steps=env_steps // cfg.envs
    )
    run_log = RunLog.for_run(run.path, cfg, resume)  # metrics.csv, evals.csv, TensorBoard
    update_credit = 0.0
    updates_per_insert = cfg.samples_per_insert / cfg.batch_size
    last_eval: dict[str, Any] | None = None
    next_eval = env_steps + cfg.eval_interval if cfg.eval_interval else math.inf
    next_ckpt = env_steps + cfg.checkpoint_interval
    stats: dict[str, Any] = {}
    t0 = time.perf_counter()
    inserted_total = 0
    learning = False

    def wall() -> float:
        return wall_offset + time.perf_counter() - t0

    def checkpoint() -> None:
        if store is not None:
            store.offer_weights(learner.num_updates, learner.get_weights)
        save_checkpoint(
            run.checkpoint_path,
            checkpoint_payload(
                cfg,
                learner.state_dict(),
                {
                    "env_steps": env_steps,
                    "learner_updates": learner.num_updates,
                    "wall_time_s": wall(),
                    "episodes": run.num_episodes,
                    **counters,
                },
            ),
        )

    with StopFlag() as flag:
        while env_steps < cfg.env_steps and not flag.stop:
            epsilon = epsilon_at(cfg, env_steps)
            batch = loop.step(epsilon)
            env_steps += cfg.envs
            inserted = 0
            if batch is not None:
                inserted = replay.add(batch)
                inserted_total += inserted
            metrics.actor_steps(0, cfg.envs)
            if loop.finished:
                ended = loop.take_finished()
                base = env_steps - loop.env_steps  # the loop counts from this process's start
                episodes.log(
                    0,
                    ended,
                    [base + ep.env_steps for ep in ended],
                    learner.num_updates,
                    [wall_offset + ep.time - t0 for ep in ended],
                )
            if not learning:
                learning = len(replay) >= max(cfg.learning_starts, cfg.batch_size)
            if learning:
                update_credit += inserted * updates_per_insert
                replay.set_beta_progress(env_steps / beta_horizon)
                while update_credit >= 1.0:
                    update_credit -= 1.0
                    t_s = time.perf_counter()
                    sample = replay.sample(cfg.batch_size)
                    t_u = time.perf_counter()
                    stats = learner.update(sample)
                    replay.update_priorities(sample["indices"], stats["priorities"])
                    t_e = time.perf_counter()
                    metrics.learner_update(stats["loss"], stats["q_mean"], t_e - t_u, stats["grad_norm"])
                    metrics.replay_sample_seconds(t_u - t_s)
            if env_steps % 1000 < cfg.envs:
                metrics.actor_epsilon(0, epsilon)
                metrics.replay(len(replay), replay.inserts, replay.samples)
                metrics.weights(learner.weights_version)
                if cfg.algo == "noisy":
                    metrics.noisy_sigma(learner.noisy_sigma_mean())
                progress.update(env_steps, learner.num_updates, run.avg_reward_10)
            if run_log.due(env_steps):
                run_log.metrics(
                    env_steps, wall(), learner.num_updates, loss=stats.get("loss"),
                    q_mean=stats.get("q_mean"), grad_norm=stats.get("grad_norm"),
                    noisy_sigma=learner.noisy_sigma_mean(), epsilon=epsilon, replay_size=len(replay),
                )  # fmt: skip
            if env_steps >= next_eval:
                next_eval += cfg.eval_interval
                last_eval = evaluate(
                    learner.online,
                    env_kwargs,
                    cfg.eval_episodes,
                    seed=cfg.seed + 10_000,
                    device=learner.device,
                )
                last_eval["env_steps"] = env_steps
                run_log.eval(env_steps, wall(), last_eval, learner.num_updates)
                progress.write(f"eval at {env_steps} env steps: mean reward {last_eval['mean_reward']:+.2f}")
            if env_steps >= next_ckpt:
                next_ckpt += cfg.checkpoint_interval
                run.flush()
                checkpoint()

        # The run's end (final evaluation, checkpoint, summary) is inside the flag too: a Ctrl-C
        # now is only recorded, so a finished run is not lost in its last seconds; a second aborts.
        progress.close()
        interrupted = env_steps < cfg.env_steps
        if cfg.eval_episodes and (last_eval is None or last_eval.get("env_steps") != env_steps):
            last_eval = evaluate(
                learner.online, env_kwargs, cfg.eval_episodes, seed=cfg.seed + 10_000, device=learner.device
            )
            run_log.eval(env_steps, wall(), last_eval, learner.num_updates)
        run_log.close()
        run.flush()
        checkpoint()
        summary = run_summary(
            cfg,
            env_steps=env_steps,
            start_env_steps=start_env_steps,
            started=t0,
            learner_updates=learner.num_updates,
            weights_version=learner.num_updates,
            run=run,
            wall_time_s=wall(),
            last_eval=last_eval,
            interrupted=interrupted,
            replay_inserts=inserted_total,
            last_loss=stats.get("loss"),
        )
        run.write_summary(summary)
    run.close()
    if store is not None:
        store.finish(summary)
    metrics.await_final_scrape()
    metrics.close()
    venv.close()
    return summary
