"""The sequential trainer (`apex-pong train --num-actors 0`): the paper's "DQN" and "Noisy", and R2D2.

One process, no Ray: a vector env of `envs` games, the n-step adder, a (prioritized) replay and
the learner core, the very objects the Ape-X actors and learner wrap. The learner samples
`samples_per_insert` transitions per transition inserted (the Ape-X rate limiter's ratio): one
update of `batch_size` per `batch_size / samples_per_insert` inserts; priorities go back to the replay; the
target network is copied every `target_update_interval` updates; a greedy evaluation runs every
`eval_interval` env steps and at the end.

R2D2 (``--algo r2d2``) runs the same loop over sequences: the sequence adder, a replay of
sequences, the recurrent learner core and a recurrent acting policy. Its replay ratio counts in
transitions: a sampled sequence trains ``unroll`` of them, an inserted one brings ``period`` new
ones, so an update of ``sequence_batch`` sequences comes every ``sequence_batch * unroll / (R * period)``
inserted sequences (``R`` = ``samples_per_insert``); ``learning_starts`` counts ``period`` a sequence.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from apex_pong.agents import DQNLearnerCore, Policy, exp_epsilon, flush_denormals, linear_epsilon
from apex_pong.agents.acting import ActingLoop
from apex_pong.agents.build import learner_batch, make_learner, make_run_adder, make_run_replay, replay_units
from apex_pong.config import TrainConfig, is_vector_obs
from apex_pong.envs.vector import RefractivePongVectorEnv
from apex_pong.run.lifecycle import RunLifecycle
from apex_pong.run.records import StopFlag


def learner_threads(cfg: TrainConfig) -> int:
    """Torch threads for the learner. The MLP's matrices are too small to gain from a second
    thread, and two threads on two busy cores were seen to slow a step 30x here."""
    if cfg.torch_threads:
        return cfg.torch_threads
    return 1 if is_vector_obs(cfg.obs) else max(1, torch.get_num_threads())


def make_acting_policy(cfg: TrainConfig, learner: DQNLearnerCore) -> Any:
    """One process: act with the learner's own online network (no weight copies); r2d2's
    :class:`~apex_pong.agents.recurrent_policy.RecurrentPolicy` keeps the games' LSTM states.

    The acting noise and epsilon draws get a stream of their own, spawned from the run's seed
    (the learner's noise is seeded ``seed + 1`` by the learner core): acting must not replay the
    learner's noise draws.
    """
    if cfg.recurrent:
        from apex_pong.agents.recurrent_policy import RecurrentPolicy

        return RecurrentPolicy(learner.online, cfg.envs, seed=acting_seed(cfg.seed))
    return Policy.sharing(learner.online, seed=acting_seed(cfg.seed))


def acting_seed(seed: int) -> int:
    """The sequential trainer's acting seed: an independent stream of the run's ``seed``."""
    return int(np.random.SeedSequence([int(seed), 0xAC7]).generate_state(1)[0])


def epsilon_at(cfg: TrainConfig, env_steps: int) -> float:
    if cfg.noisy_net:
        return 0.0
    if cfg.epsilon_schedule == "exp":
        return exp_epsilon(env_steps, cfg.epsilon0, cfg.epsilon_decay_steps, cfg.epsilon_floor)
    return linear_epsilon(env_steps, cfg.epsilon0, cfg.epsilon_floor, cfg.epsilon_decay_steps)


def train_sequential(life: RunLifecycle) -> dict[str, Any]:
    """Train the opened run ``life`` until ``env_steps``; returns the summary (also in summary.json).

    The calling thread keeps torch's thread count and flush-denormal mode set here.
    """
    cfg = life.cfg
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(learner_threads(cfg))
    flush_denormals()  # this thread trains (Adam's subnormal second moments are slow on x86)
    venv = RefractivePongVectorEnv(cfg.envs, **cfg.env_kwargs())
    try:
        return _Sequential(life, venv).train()
    finally:
        venv.close()


class _Sequential:
    """One process plays ``envs`` games and learns from them (the run's files are ``life``'s)."""

    def __init__(self, life: RunLifecycle, venv: RefractivePongVectorEnv) -> None:
        cfg = self.cfg = life.cfg
        self.life = life
        obs_shape = tuple(venv.single_observation_space.shape)
        self.learner = learner = make_learner(cfg, obs_shape, int(venv.single_action_space.n))
        life.load_learner(learner)  # a resume's state, or a fine-tuning source's weights
        state_size = int(learner.policy_kwargs().get("lstm_size", 0))
        self.replay = make_run_replay(cfg, obs_shape, seed=cfg.seed, state_size=state_size)
        snapshot = life.replay_to_restore()
        if snapshot is not None:  # the buffer as it was at the checkpoint, priorities included
            from apex_pong.replay.snapshot import load_replay

            info = load_replay(snapshot, self.replay)
            items = "sequences" if cfg.recurrent else "transitions"
            life.say(f"apex-pong: resume: replay restored from {snapshot.name} ({info['size']} {items})")
        adder = make_run_adder(cfg)
        self.env_steps = life.start_env_steps
        self.loop = ActingLoop(
            venv, make_acting_policy(cfg, learner), adder, seed=cfg.seed + 1000 * life.resumes,
            vector_steps=self.env_steps // cfg.envs,
        )  # fmt: skip
        self.stats: dict[str, Any] = {}
        self.last_eval: dict[str, Any] | None = None
        self.inserted_total = 0
        life.summary_fields = self.fields

    def fields(self) -> dict[str, Any]:
        """What this trainer puts in the summary (also of a run that failed part way)."""
        return {
            "env_steps": self.env_steps,
            "learner_updates": self.learner.num_updates,
            "weights_version": self.learner.num_updates,
            "last_eval": self.last_eval,
            "replay_inserts": self.inserted_total,
            "last_loss": self.stats.get("loss"),
        }

    def checkpoint(self) -> None:
        life, learner = self.life, self.learner
        if life.store is not None:
            life.store.offer_weights(learner.num_updates, learner.get_weights)
        if self.cfg.checkpoint_replay:  # first the replay: a checkpoint never names a missing one
            from apex_pong.replay.snapshot import save_replay

            save_replay(life.replay_path(), self.replay, meta=life.replay_tag(self.env_steps))
        life.checkpoint(learner.state_dict(), self.env_steps)

    def evaluate(self) -> dict[str, Any]:
        started = self.life.wall()
        result = self.life.evaluate(self.learner.online, device=self.learner.device)
        return {**result, "snapshot_wall_time_s": started}

    def train(self) -> dict[str, Any]:
        cfg, life, learner, replay, loop = self.cfg, self.life, self.learner, self.replay, self.loop
        metrics = life.metrics
        beta_horizon = max(1, cfg.env_steps)
        update_credit = 0.0
        per_sample, per_insert = replay_units(cfg)  # transitions per replay item (r2d2: sequences)
        batch_size = learner_batch(cfg)
        updates_per_insert = cfg.samples_per_insert * per_insert / (batch_size * per_sample)
        starts = max(-(-cfg.learning_starts // per_insert), batch_size)
        next_eval = self.env_steps + cfg.eval_interval if cfg.eval_interval else math.inf
        next_ckpt = self.env_steps + cfg.checkpoint_interval
        learning = False
        epsilon = epsilon_at(cfg, self.env_steps)
        with StopFlag() as flag:
            while self.env_steps < cfg.env_steps and not flag.stop:
                epsilon = epsilon_at(cfg, self.env_steps)
                batch = loop.step(epsilon)
                self.env_steps += cfg.envs
                env_steps = self.env_steps
                inserted = 0
                if batch is not None:
                    inserted = replay.add(batch)
                    self.inserted_total += inserted
                metrics.actor_steps(0, cfg.envs)
                if loop.finished:
                    ended = loop.take_finished()
                    base = env_steps - loop.env_steps  # the loop counts from this process's start
                    life.episodes.log(
                        0, ended, [base + ep.env_steps for ep in ended], learner.num_updates,
                        [life.wall_offset + ep.time - life.t0 for ep in ended],
                    )  # fmt: skip
                if not learning:
                    learning = len(replay) >= starts
                if learning:
                    update_credit += inserted * updates_per_insert
                    replay.set_beta_progress(env_steps / beta_horizon)
                    while update_credit >= 1.0 and not flag.stop:
                        update_credit -= 1.0
                        t_s = time.perf_counter()
                        sample = replay.sample(batch_size)
                        t_u = time.perf_counter()
                        self.stats = stats = learner.update(sample)
                        replay.update_priorities(sample["indices"], stats["priorities"])
                        t_e = time.perf_counter()
                        metrics.learner_update(stats["loss"], stats["q_mean"], t_e - t_u, stats["grad_norm"])
                        metrics.replay_sample_seconds(t_u - t_s)
                if env_steps % 1000 < cfg.envs:
                    metrics.actor_epsilon(0, epsilon)
                    metrics.replay(len(replay), replay.inserts, replay.samples)
                    metrics.weights(learner.weights_version)
                    if cfg.noisy_net:
                        metrics.noisy_sigma(learner.noisy_sigma_mean())
                    life.progress.update(env_steps, learner.num_updates, life.dir.avg_reward_10)
                if life.run_log.due(env_steps):
                    life.run_log.metrics(
                        env_steps, life.wall(), learner.num_updates, loss=self.stats.get("loss"),
                        q_mean=self.stats.get("q_mean"), grad_norm=self.stats.get("grad_norm"),
                        noisy_sigma=learner.noisy_sigma_mean(), epsilon=epsilon, replay_size=len(replay),
                    )  # fmt: skip
                if env_steps >= next_eval:
                    next_eval += cfg.eval_interval
                    self.last_eval = self.evaluate()
                    life.log_eval(self.last_eval, env_steps, learner.num_updates)
                if env_steps >= next_ckpt:
                    next_ckpt += cfg.checkpoint_interval
                    self.checkpoint()

            # The run's end (final evaluation, checkpoint, summary) is inside the flag too: a
            # Ctrl-C now is only recorded, so a finished run is not lost in its last seconds; a
            # second one aborts.
            stopped = flag.stop
            if life.final_eval_due(self.last_eval, self.env_steps):
                self.last_eval = self.evaluate()
                life.log_eval(self.last_eval, self.env_steps, learner.num_updates, final=True)
            self.checkpoint()
            return life.finish(self.fields(), stopped=stopped)
