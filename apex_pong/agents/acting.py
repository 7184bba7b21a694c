"""The acting loop both trainers run: K games, a policy, the n-step adder and episode bookkeeping.

:class:`ActingLoop` is the one implementation of "play one vector step": the sequential trainer
calls :meth:`ActingLoop.step` between its learner updates, an Ape-X actor
(:class:`apex_pong.apex.actor_core.ActorCore`) between its replay sends. Each step it asks the
policy for K actions (with one epsilon per game, or one for all), steps the vector env, feeds
the n-step adder and returns the adder's finished transitions (or None). A game that ended
becomes an :class:`Episode` in :attr:`ActingLoop.finished`, stamped with what it was when it
ended:

- ``medium_speed``: the ended game's layer speed, from the vector env's ``final_info`` (the
  step's ``info["medium_speed"]`` already holds the next game's, which restarts the random walk);
- ``medium_step``: the medium's clock when it ended: a shared medium's step
  (:mod:`apex_pong.apex.shared_medium`), else this loop's own vector steps since it started (the
  clock a schedule medium counts and the random walk steps on);
- ``env_steps``: this loop's env steps (K per vector step) when it ended;
- ``time``: ``time.perf_counter()`` when it ended.

The trainers turn those into rows of ``episodes.csv`` with :class:`apex_pong.run.records.EpisodeLog`.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np

__all__ = ["ActingLoop", "Episode"]


class Episode(NamedTuple):
    """One finished game (see the module docstring for what each field is stamped with)."""

    reward: float
    length: int
    medium_speed: float
    medium_step: int
    env_steps: int
    time: float


class ActingLoop:
    """Plays vector steps of ``venv`` with ``policy`` and feeds ``adder``.

    Args:
        venv: a reset-able vector env of K games (``RefractivePongVectorEnv``).
        policy: a :class:`~apex_pong.agents.Policy` (``act(obs, epsilon)``), or a
            :class:`~apex_pong.agents.recurrent_policy.RecurrentPolicy` (``recurrent``: its
            ``state`` goes to the adder with each step, ``episodes_ended`` after it).
        adder: an :class:`~apex_pong.replay.NStepAdder` for the K games (a
            :class:`~apex_pong.replay.sequence.SequenceAdder` with a recurrent policy).
        seed: seed of the first reset.
        medium: a shared medium the env reads (it has a ``step`` counter, ``t``), or None.
        vector_steps: vector steps already played (a resumed run's clock).
    """

    def __init__(
        self, venv: Any, policy: Any, adder: Any, seed: int, medium: Any = None, vector_steps: int = 0
    ) -> None:
        self.venv = venv
        self.policy = policy
        self.adder = adder
        self.medium = medium
        self.num_envs = k = int(venv.num_envs)
        # A recurrent policy (r2d2) hands the adder the state entering each step and is told
        # which games ended; its sequence adder takes ``state=``.
        self.recurrent = bool(getattr(policy, "recurrent", False))
        self.obs, _ = venv.reset(seed=seed)
        adder.reset(self.obs)
        if self.recurrent:
            policy.reset_state()
        self.ep_reward = np.zeros(k, dtype=np.float64)
        self.ep_length = np.zeros(k, dtype=np.int64)
        self.vector_steps = int(vector_steps)
        self.env_steps = 0
        self.episodes = 0
        self.finished: list[Episode] = []
        self.info: dict[str, Any] = {}  # the last step's

    @property
    def medium_step(self) -> int:
        """The medium's clock now (see the module docstring)."""
        return int(self.medium.t) if self.medium is not None else self.vector_steps

    def step(self, epsilon: float | np.ndarray) -> dict[str, np.ndarray] | None:
        """One vector step; returns the n-step transitions it completed (or None)."""
        extra = {"state": self.policy.state} if self.recurrent else {}  # the state entering the step
        actions = self.policy.act(self.obs, epsilon)
        obs, reward, terminated, truncated, info = self.venv.step(actions)
        self.obs = obs
        self.info = info
        self.vector_steps += 1
        self.env_steps += self.num_envs
        self.ep_reward += reward
        self.ep_length += 1
        done = terminated | truncated
        if not done.any():
            return self.adder.add(actions, reward, terminated, truncated, obs, None, **extra)
        batch = self.adder.add(actions, reward, terminated, truncated, obs, info["final_obs"], **extra)
        if self.recurrent:  # the next episode starts from the zero state
            self.policy.episodes_ended(done)
        speeds = np.asarray(info["final_info"]["medium_speed"], dtype=np.float64)
        now = time.perf_counter()
        medium_step = self.medium_step
        for i in np.flatnonzero(done).tolist():
            self.finished.append(
                Episode(
                    float(self.ep_reward[i]),
                    int(self.ep_length[i]),
                    float(speeds[i]),
                    medium_step,
                    self.env_steps,
                    now,
                )
            )
        self.ep_reward[done] = 0.0
        self.ep_length[done] = 0
        self.episodes += int(done.sum())
        return batch

    def take_finished(self) -> list[Episode]:
        """The games finished since the last call (and forget them)."""
        out, self.finished = self.finished, []
        return out

    def close(self) -> None:
        self.venv.close()
