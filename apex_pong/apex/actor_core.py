"""The Ape-X actor's body: its games and policy copy, batched n-step adds (r2d2: sequences) with
initial priorities."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from apex_pong.agents.acting import ActingLoop
from apex_pong.agents.build import make_run_adder, replay_units
from apex_pong.apex.actor_setup import actor_epsilons, actor_priorities, actor_seed, make_actor_policy
from apex_pong.apex.actor_transport import ActorTransport
from apex_pong.config import TrainConfig, config_from_dict
from apex_pong.replay import batch_size, concat_batches
from apex_pong.replay.batches import FrameSender

__all__ = ["ActorCore"]


MAX_BATCH_FACTOR = 8  # an add carries at most 8 x actor_batch transitions


def _as_config(cfg: TrainConfig | Mapping[str, Any]) -> TrainConfig:
    return cfg if isinstance(cfg, TrainConfig) else config_from_dict(dict(cfg))


class ActorCore:
    """The body of one Ape-X actor: K games, a policy copy, n-step transitions with initial priorities.

    :meth:`run_chunk` plays ``steps`` env steps (summed over its K games) with the vector env, the
    :class:`~apex_pong.agents.Policy` (:func:`~apex_pong.apex.actor_setup.actor_policy_class`)
    and the :class:`~apex_pong.replay.NStepAdder` the sequential trainer also uses; it batches
    the n-step transitions (``actor_batch`` at least; up to 8x more while the transport says it
    is not ready, so a slow wire gets fewer, larger calls instead of a waiting actor; and while
    its Ray calls took more than ``actor_ray_budget`` of its last chunk's time, the batch it
    waits for grows by half, shrinking back when they take under half the budget), stamps them
    with initial priorities from its own network (Ape-X) and hands them to the transport
    (:class:`~apex_pong.apex.actor_transport.ActorTransport`); every ``weight_sync_interval`` env
    steps it asks the transport for newer weights. It returns the chunk's finished episodes and
    counters. Each game explores with its own epsilon
    (:func:`~apex_pong.apex.actor_setup.actor_epsilons`).

    The acting itself (policy, vector env, n-step adder, episode bookkeeping) is
    :class:`apex_pong.agents.acting.ActingLoop`, the loop the sequential trainer runs too. For
    r2d2 the same body plays the recurrent policy (torch, its games' LSTM states;
    :func:`~apex_pong.apex.actor_setup.make_actor_policy`) into the sequence adder
    (:func:`~apex_pong.agents.build.make_run_adder`) and stamps the sequences with their
    priorities (:func:`~apex_pong.apex.actor_setup.actor_priorities`): "transitions" below are
    then sequences, and ``transitions_sent`` counts ``period`` env steps a sequence.

    Args:
        cfg: the run's settings (``envs``, ``n_step``, ``gamma``, ``actor_batch``,
            ``weight_sync_interval``, network and exploration fields).
        actor_id: 0..N-1.
        num_actors: N (for the Ape-X epsilons).
        incarnation: 0 at first start, another number after a restart (fresh seeds).
        trace_medium: record every vector step's medium step and speeds (:meth:`take_trace`).
    """

    def __init__(
        self,
        cfg: TrainConfig | Mapping[str, Any],
        actor_id: int,
        num_actors: int,
        incarnation: int = 0,
        trace_medium: bool = False,
    ) -> None:
        from apex_pong.apex.shared_medium import shared_medium_view
        from apex_pong.envs.vector import RefractivePongVectorEnv

        cfg = _as_config(cfg)
        if not 0 <= actor_id < num_actors:
            raise ValueError(f"actor_id={actor_id!r} is out of range; allowed: 0..{num_actors - 1}")
        self.cfg = cfg
        self.actor_id = int(actor_id)
        self.num_actors = int(num_actors)
        self.seed = actor_seed(cfg, actor_id, incarnation)
        env_kwargs = cfg.env_kwargs()
        self.medium = shared_medium_view(cfg, env_kwargs)  # None unless medium_sync is shared
        if self.medium is not None:
            env_kwargs["medium"] = self.medium
        self.venv = RefractivePongVectorEnv(cfg.envs, **env_kwargs)
        self.num_envs = int(cfg.envs)
        obs_shape = tuple(self.venv.single_observation_space.shape)
        self.policy = make_actor_policy(cfg, obs_shape, int(self.venv.single_action_space.n), self.seed)
        self.initial_priorities = actor_priorities(cfg, self.policy)
        self.adder = make_run_adder(cfg)  # n-step transitions, or r2d2's sequences
        self._steps_per_item = replay_units(cfg)[1]  # env steps an item brings (r2d2: period)
        self.epsilon = actor_epsilons(cfg, actor_id, num_actors)
        self.loop = ActingLoop(self.venv, self.policy, self.adder, seed=self.seed, medium=self.medium)
        self._pending: list[dict[str, np.ndarray]] = []
        # Pixels: each frame goes to the shard once; later batches name it by id.
        self.frame_sender = FrameSender()
        self._pending_n = 0
        self.max_batch = MAX_BATCH_FACTOR * cfg.actor_batch
        self.batch_target = int(cfg.actor_batch)  # grows and shrinks with the Ray share
        self.env_steps = 0
        self.transitions_sent = 0
        self.batches_sent = 0
        self._next_sync = 0
        self._newest_seen = -1
        self.trace: list[tuple[int, list[float]]] | None = [] if trace_medium else None
        self._chunk: int | None = None  # the runner's id of the chunk being played
        self._chunk_start = 0  # env_steps when it began
        self._chunk_loop_start = 0  # the acting loop's env steps when it began
        self._chunk_t0 = 0.0
        self._chunk_episodes: list[list[float]] = []  # its finished games so far (progress)

    # ------------------------------------------------------------------ weights
    def _apply(self, pulled: tuple[Mapping[str, np.ndarray], int, int] | None) -> int:
        """Load pulled weights; returns the lag (newest - held) seen at the pull, in updates."""
        if pulled is None:
            return 0
        weights, version, newest = pulled
        lag = max(0, int(newest) - self.policy.version) if self.policy.version >= 0 else 0
        self.policy.set_weights(weights, version)
        self._newest_seen = max(self._newest_seen, int(newest))
        return lag

    # ------------------------------------------------------------------ sending
    def open_transitions(self) -> int:
        """Env steps played whose transitions have not been sent: batched ones and n-step
        windows still waiting for their future steps (at most ``(n - 1) * envs`` of those).
        For r2d2 an estimate: a sent sequence counts ``period`` steps (an episode's tail
        sequences bring fewer), never below 0."""
        return max(0, int(self.env_steps - self.transitions_sent))

    def progress(self) -> dict[str, Any]:
        """The chunk so far, sent with every add: if this process dies, the replay shard still
        has it, and the runner counts the env steps and episodes that reached replay (and, as
        dropped, the ``open`` transitions of steps played before this add)."""
        return {
            "actor": self.actor_id,
            "chunk": self._chunk,
            "steps": int(self.env_steps - self._chunk_start),
            "episodes": list(self._chunk_episodes),
            "open": self.open_transitions(),
            "seconds": time.perf_counter() - self._chunk_t0,
        }

    def _episode_rows(self, ended: list[Any]) -> list[list[float]]:
        """``[reward, length, medium_speed, medium_step, step, seconds]`` of finished games:
        ``step`` and ``seconds`` are the env steps and time into the chunk when each ended."""
        start, t0 = self._chunk_loop_start, self._chunk_t0
        return [
            [ep.reward, ep.length, ep.medium_speed, ep.medium_step, ep.env_steps - start, ep.time - t0]
            for ep in ended
        ]

    def _send(self, transport: ActorTransport) -> None:
        batch = self._pending[0] if len(self._pending) == 1 else concat_batches(self._pending)
        self._pending = []
        self._pending_n = 0
        batch["priority"] = self.initial_priorities(batch)
        n = batch_size(batch)
        batch = self.frame_sender.strip(batch)  # after the priorities: they need every frame
        self.transitions_sent += n * self._steps_per_item
        self.batches_sent += 1
        transport.send(batch, self.progress())

    def flush(self, transport: ActorTransport) -> None:
        """Send what is batched, however little, and wait for every add."""
        if self._pending_n:
            self._send(transport)
        transport.flush()

    # ------------------------------------------------------------------ the chunk
    @property
    def episodes(self) -> int:
        """Games this actor finished since it started."""
        return self.loop.episodes

    def run_chunk(
        self,
        steps: int,
        transport: ActorTransport,
        medium_step: int | None = None,
        chunk: int | None = None,
    ) -> dict[str, Any]:
        """Play at least ``steps`` env steps (whole vector steps); returns episodes and counters.

        ``medium_step``: with a shared medium, the medium step the chunk's first vector step plays
        at (the runner's clock; :mod:`apex_pong.apex.shared_medium`); each further vector step
        plays the next one.

        The result: ``actor``, ``steps`` (this chunk), ``env_steps`` (since the actor started),
        ``episodes`` (``[reward, length, medium_speed, medium_step, step, seconds]`` per finished
        game: ``step`` and ``seconds`` are the env steps and time into the chunk when it ended),
        ``epsilons`` (one per game), ``medium_steps`` (first and last played, or None),
        ``weights_version``, ``max_weights_lag`` (largest newest-minus-held version seen at a
        pull), ``wall_seconds``, ``ray_seconds``, ``throttled_seconds`` (this chunk's), the
        cumulative ``transitions_sent`` and ``weight_pulls``, ``chunk`` (the runner's id, echoed)
        and ``open`` (:meth:`open_transitions` at the end). The chunk's last transitions are
        sent before it returns, however few: the end of a chunk (and of a run) leaves nothing
        batched, only n-step windows still open.
        """
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"steps={steps!r} is out of range; allowed: an integer >= 1")
        t0 = time.perf_counter()
        before = transport.counters()
        if self.policy.version < 0:  # first chunk: act with the learner's weights, not a random init
            self._apply(transport.fetch_weights(self.policy.version))
            self._next_sync = self.env_steps + self.cfg.weight_sync_interval
        medium_range = None
        if self.medium is not None:
            if medium_step is not None:
                self.medium.seek(int(medium_step))
            medium_range = [self.medium.t + 1]
        start = self.env_steps
        target = start + int(steps)
        loop = self.loop
        loop_start = loop.env_steps
        episodes: list[list[float]] = []
        self._chunk, self._chunk_start, self._chunk_episodes = chunk, start, episodes
        self._chunk_loop_start, self._chunk_t0 = loop_start, t0
        max_lag = 0
        cfg = self.cfg
        k = self.num_envs
        epsilon = self.epsilon
        while self.env_steps < target:
            if self.env_steps >= self._next_sync:
                transport.request_weights(self.policy.version)
                self._next_sync = self.env_steps + cfg.weight_sync_interval
            pulled = transport.poll_weights()
            if pulled is not None:
                max_lag = max(max_lag, self._apply(pulled))
            batch = loop.step(epsilon)
            self.env_steps += k
            if loop.finished:  # before the send: an add's progress has the episodes of its steps
                episodes.extend(self._episode_rows(loop.take_finished()))
            if batch is not None:
                self._pending.append(batch)
                self._pending_n += batch_size(batch)
                # At least actor_batch per add; while the last adds are still on their way, keep
                # batching (up to max_batch) instead of waiting: fewer, larger calls exactly when
                # the shard or Ray is the bottleneck.
                n = self._pending_n
                if n >= self.max_batch or (n >= self.batch_target and transport.ready()):
                    self._send(transport)
            if self.trace is not None:
                self.trace.append((loop.medium_step, _step_speeds(loop.info)))
        if self._pending_n:  # nothing stays batched between chunks
            self._send(transport)
        if medium_range is not None:
            medium_range.append(self.medium.t)
        after = transport.counters()
        wall = time.perf_counter() - t0
        self._adapt_batch(
            after["ray_seconds"] - before["ray_seconds"],
            wall - (after["throttled_seconds"] - before["throttled_seconds"]),
        )
        return {
            "actor": self.actor_id,
            "steps": int(self.env_steps - start),
            "env_steps": int(self.env_steps),
            "episodes": episodes,
            "epsilons": self.epsilon.tolist(),
            "medium_steps": medium_range,
            "weights_version": int(self.policy.version),
            "newest_version_seen": int(self._newest_seen),
            "max_weights_lag": int(max_lag),
            "wall_seconds": wall,
            "batch_target": int(self.batch_target),
            "batches_sent": int(self.batches_sent),
            "ray_seconds": after["ray_seconds"] - before["ray_seconds"],
            "submit_seconds": after.get("submit_seconds", 0.0) - before.get("submit_seconds", 0.0),
            "pack_seconds": after.get("pack_seconds", 0.0) - before.get("pack_seconds", 0.0),
            "throttled_seconds": after["throttled_seconds"] - before["throttled_seconds"],
            "refused": int(after["refused"] - before["refused"]),
            "weight_pull_seconds": transport.drain_pull_seconds(),
            "transitions_sent": int(self.transitions_sent),
            "weight_pulls": int(after["weight_pulls"]),
            "add_errors": int(after.get("add_errors", 0) - before.get("add_errors", 0)),
            "chunk": chunk,
            "open": self.open_transitions(),
        }

    def take_trace(self) -> list[tuple[int, list[float]]]:
        """``(medium_step, [speed of each game])`` of every vector step since the last call
        (recorded only when the actor was made with ``trace_medium``; for tests)."""
        if self.trace is None:
            return []
        out, self.trace = self.trace, []
        return out

    def _adapt_batch(self, ray_seconds: float, busy_seconds: float) -> None:
        """Grow the batch by half while Ray took more than the budget of the chunk's unthrottled
        time, shrink it back (never below ``actor_batch``) while it took under half the budget."""
        budget = self.cfg.actor_ray_budget
        if budget <= 0 or busy_seconds <= 0:
            return
        share = ray_seconds / busy_seconds
        if share > budget:
            self.batch_target = min(self.max_batch, math.ceil(self.batch_target * 1.5))
        elif share < budget / 2:
            self.batch_target = max(self.cfg.actor_batch, math.floor(self.batch_target / 1.5))

    def close(self) -> None:
        self.venv.close()


def _step_speeds(info: Mapping[str, Any]) -> list[float]:
    """The layer speed each game played its last step at (an ended game's from ``final_info``)."""
    speeds = np.array(info["medium_speed"], dtype=np.float64)
    if "final_info" in info:
        done = info["_final_info"]
        speeds[done] = np.asarray(info["final_info"]["medium_speed"], dtype=np.float64)[done]
    return speeds.tolist()
