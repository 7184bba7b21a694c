"""The Ape-X actor: K games, a policy copy, n-step transitions with initial priorities, weight pulls.

This module owns three layers, thinnest last:

- :class:`ActorCore` (no Ray): the actor's body. ``run_chunk(steps, transport)`` plays ``steps``
  env steps (summed over its K games) with the vector env, the :class:`~apex_pong.agents.Policy`
  and the :class:`~apex_pong.replay.NStepAdder` the sequential trainer also uses; it batches the
  n-step transitions (``actor_batch`` at least; up to 8x more while the transport says it is
  not ready, so a slow wire gets fewer, larger calls instead of a waiting actor; and while its
  Ray calls took more than ``actor_ray_budget`` of its last chunk's time, the batch it waits for
  grows by half, shrinking back when they take under half the budget), stamps them
  with initial priorities from its own network (Ape-X) and hands them to the transport; every
  ``weight_sync_interval`` env steps it asks the transport for newer weights. It returns the
  chunk's finished episodes and counters.
- :class:`RayActorTransport`: the actor's side of the wire. ``send`` packs the batch into one
  bytes object (:mod:`apex_pong.replay.wire`: cheaper for Ray than a dict of arrays, and nothing
  for the shard to unpickle) and submits ``add`` to its replay shard with ``.remote()`` without
  waiting: it reads one answer per half window of adds, and when that answer says the shard
  parked transitions (the rate limiter: actors too far ahead of the learner) the actor steps no
  env until they are stored (that is the throttle). Weight pulls are asynchronous: the request
  names the version the actor holds and the learner answers None when it has nothing newer (no
  transfer), else the ObjectRef of weights it ``ray.put`` once for that version. Every Ray call
  is timed (``ray_seconds``) so the benchmark can report the share of an actor's time spent in
  Ray. (A sender thread was tried: it moves the submissions off the acting thread, but they hold
  the GIL, so env steps/s fell by ~5% while the acting thread's "Ray share" looked 4x smaller.)
- :class:`ApexActor`: the Ray actor shell (``torch.set_num_threads(1)`` on pixels; built by
  :func:`apex_actor_class` with fractional CPUs and ``max_restarts``).

The policy: on state observations :class:`~apex_pong.agents.numpy_policy.NumpyMLPPolicy`, the
same MLP in numpy, so an actor's process never imports torch (1.3-1.8 s of CPU and about 200 MB
each, while the learner starts beside it); on pixels the torch :class:`~apex_pong.agents.Policy`
(a CNN, one torch thread). Ray starts actor workers with ``OMP_NUM_THREADS=1``, which numpy's BLAS
follows too.

Exploration: Ape-X gives every one of its explorers a fixed epsilon; here an explorer is a game,
so game j of DQN actor i of N (K games each) uses eps_g = base^(1 + alpha g / (N K - 1)) with
g = i K + j (one epsilon per row of ``Policy.act``). Noisy-net actors act greedily on their own
noise (the policy's seed differs per actor and per restart).

The acting itself (policy, vector env, n-step adder, episode bookkeeping) is
:class:`apex_pong.training.acting.ActingLoop`, the loop the sequential trainer runs too.
"""

from __future__ import annotations

import concurrent.futures
import math
import os
import time
from collections import deque
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from apex_pong.agents.exploration import apex_epsilons
from apex_pong.config import TrainConfig, config_from_dict
from apex_pong.replay import NStepAdder, batch_size, concat_batches
from apex_pong.replay.batches import FrameSender
from apex_pong.replay.wire import pack_batch
from apex_pong.training.acting import ActingLoop

__all__ = [
    "ActorCore",
    "ActorTransport",
    "ApexActor",
    "RayActorTransport",
    "actor_epsilons",
    "apex_actor_class",
]


MAX_BATCH_FACTOR = 8  # an add carries at most 8 x actor_batch transitions


def actor_epsilons(cfg: TrainConfig, actor_id: int, num_actors: int) -> np.ndarray:
    """Epsilons ``(K,)`` of actor ``actor_id``'s games: Ape-X's spread over all N x K games (game j
    of actor i takes index i K + j); zeros for noisy-net (greedy on its own noise)."""
    k = int(cfg.envs)
    if cfg.algo == "noisy":
        return np.zeros(k)
    spread = apex_epsilons(num_actors * k, cfg.apex_epsilon_base, cfg.apex_epsilon_alpha)
    return spread[actor_id * k : (actor_id + 1) * k].copy()


def actor_policy_class(cfg: TrainConfig) -> type:
    """The actor's policy for ``cfg.obs``: numpy on state observations, torch on pixels."""
    if cfg.obs == "state":
        from apex_pong.agents.numpy_policy import NumpyMLPPolicy

        return NumpyMLPPolicy
    from apex_pong.agents.policy import Policy

    return Policy


def actor_seed(cfg: TrainConfig, actor_id: int, incarnation: int = 0) -> int:
    """Seed of actor ``actor_id``'s games, epsilon draws and noise (another one after a restart)."""
    return (cfg.seed * 1_000_003 + 7919 * (actor_id + 1) + 104_729 * incarnation) % (2**31 - 1)


def _as_config(cfg: TrainConfig | Mapping[str, Any]) -> TrainConfig:
    return cfg if isinstance(cfg, TrainConfig) else config_from_dict(dict(cfg))


class ActorTransport(Protocol):
    """What :class:`ActorCore` needs from the wire (Ray, or a replay shard in the same process)."""

    def send(self, batch: dict[str, np.ndarray], progress: dict[str, Any] | None = None) -> None:
        """Hand a batch (and the actor's :meth:`ActorCore.progress`) to replay; may block while
        the replay asks the actor to back off."""

    def ready(self) -> bool:
        """Would :meth:`send` go out at once (fewer than the allowed adds outstanding)?"""

    def request_weights(self, version: int) -> None:
        """Ask for weights newer than ``version`` (no-op while a request is outstanding)."""

    def poll_weights(self) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        """``(weights, version, newest_version)`` if a request came back with newer weights."""

    def fetch_weights(self, version: int) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        """Blocking pull: newer weights than ``version`` or None."""

    def flush(self) -> None:
        """Wait until every batch sent so far is stored."""

    def counters(self) -> dict[str, float]:
        """Cumulative ``ray_seconds``, ``throttled_seconds``, ``refused``, ``weight_pulls``."""

    def drain_pull_seconds(self) -> list[float]:
        """Durations (request to weights in hand) of the pulls since the last call."""


class ActorCore:
    """The body of one Ape-X actor (see the module docstring).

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
        self.policy = actor_policy_class(cfg)(
            obs_shape,
            int(self.venv.single_action_space.n),
            noisy=cfg.algo == "noisy",
            dueling=cfg.dueling,
            hidden=tuple(cfg.hidden),
            sigma_0=cfg.noisy_sigma0,
            seed=self.seed,
        )
        self.adder = NStepAdder(cfg.envs, cfg.n_step, cfg.gamma, cfg.obs, cfg.frame_stack)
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
        windows still waiting for their future steps (at most ``(n - 1) * envs`` of those)."""
        return int(self.env_steps - self.transitions_sent)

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
        batch["priority"] = self.policy.initial_priorities(batch)
        n = batch_size(batch)
        batch = self.frame_sender.strip(batch)  # after the priorities: they need every frame
        self.transitions_sent += n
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


class RayActorTransport:
    """The actor's side of the wire over Ray (see the module docstring).

    Adds are fire-and-forget with a window: at most ``window`` are unanswered; when it is full,
    the answer of the add ``window // 2`` back is read (Ray runs one caller's calls to an actor in
    order, so every earlier add is done too) and the older half is forgotten. An answer is the
    shard's parked transitions (:class:`~apex_pong.apex.replay_actor.ReplayShard`): above 0 the
    actor pauses and polls ``parked()`` until the learner's samples have let them in (the
    throttle), the pause doubling while it lasts and halving after. Fetching every answer cost
    ~0.45 ms of CPU per add in this process and ~0.47 ms in the shard; with most answers never
    fetched, ~0.23 and ~0.25 (Ray 2.60, this 2-core machine).

    Args:
        replay: the actor's replay shard (an actor handle).
        learner: the learner actor's handle (``get_weights(version)``).
        window: unanswered adds at most (>= 2).
        backoff_s: shortest and longest pause while the shard holds parked transitions.
    """

    def __init__(
        self,
        replay: Any,
        learner: Any,
        window: int = 16,
        backoff_s: tuple[float, float] = (0.002, 0.05),
    ) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 2:
            raise ValueError(f"window={window!r} is out of range; allowed: an integer >= 2")
        self.replay = replay
        self.learner = learner
        self.window = window
        self.backoff_s = backoff_s
        self._delay = backoff_s[0]
        self._unanswered: deque[Any] = deque()  # ObjectRefs of adds, oldest first
        self.add_errors = 0  # adds whose answer was an error (the shard died, or add raised)
        self._weights_request: concurrent.futures.Future | None = None
        self._request_t = 0.0
        self.ray_seconds = 0.0
        self.submit_seconds = 0.0  # the part of ray_seconds spent submitting adds
        self.pack_seconds = 0.0  # packing batches (our code, not Ray's; not in ray_seconds)
        self.throttled_seconds = 0.0
        self.refused = 0  # answers that said "parked": times the actor was throttled
        self.weight_pulls = 0
        self._pull_seconds: deque[float] = deque(maxlen=64)

    # ------------------------------------------------------------------ adds
    def _get(self, ref: Any) -> Any:
        import ray

        t = time.perf_counter()
        value = ray.get(ref)
        self.ray_seconds += time.perf_counter() - t
        return value

    def _throttle(self, parked: int) -> None:
        """Pause until the shard has stored every parked transition."""
        import ray

        while parked > 0:
            time.sleep(self._delay)
            self.throttled_seconds += self._delay
            try:
                parked = self._get(self.replay.parked.remote())
            except ray.exceptions.RayActorError:  # the shard died: what it parked is gone
                parked = 0
            if parked > 0:
                self._delay = min(2 * self._delay, self.backoff_s[1])
        # The pause that worked this time may be too long next time.
        self._delay = max(self.backoff_s[0], self._delay / 2)

    def _answer(self, upto: int) -> None:
        """Read the answer of the ``upto``-th oldest add, forget it and the older ones.

        An error answer is counted in ``add_errors`` and the actor goes on: the shard died
        (Ray restarts it, empty; the runner says so) or its ``add`` raised (the shard counts
        those itself and the runner ends the run if they keep coming)."""
        import ray

        ref = self._unanswered[upto - 1]
        for _ in range(upto):
            self._unanswered.popleft()
        try:
            parked = self._get(ref)
        except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError):
            self.add_errors += 1
            return
        if parked > 0:
            self.refused += 1
            self._throttle(parked)

    def ready(self) -> bool:
        return len(self._unanswered) < self.window

    def send(self, batch: dict[str, np.ndarray], progress: dict[str, Any] | None = None) -> None:
        t = time.perf_counter()
        packed = pack_batch(batch)
        t1 = time.perf_counter()
        self.pack_seconds += t1 - t
        self._unanswered.append(self.replay.add.remote(packed, progress))
        dt = time.perf_counter() - t1
        self.ray_seconds += dt
        self.submit_seconds += dt
        if len(self._unanswered) >= self.window:
            self._answer(self.window // 2)

    def flush(self) -> None:
        """Wait until every add sent so far has been answered and nothing is parked."""
        if self._unanswered:
            self._answer(len(self._unanswered))

    # ------------------------------------------------------------------ weights
    def request_weights(self, version: int) -> None:
        if self._weights_request is not None:
            return
        t = time.perf_counter()
        self._request_t = t
        self._weights_request = self.learner.get_weights.remote(int(version)).future()
        self.ray_seconds += time.perf_counter() - t

    def _resolve(self, reply: Any) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        import ray

        if reply is None:
            return None
        version, ref, newest = reply
        t = time.perf_counter()
        weights = ray.get(ref)
        self.ray_seconds += time.perf_counter() - t
        self.weight_pulls += 1
        self._pull_seconds.append(time.perf_counter() - self._request_t)
        return weights, int(version), int(newest)

    def poll_weights(self) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        fut = self._weights_request
        if fut is None or not fut.done():
            return None
        self._weights_request = None
        t = time.perf_counter()
        reply = fut.result()
        self.ray_seconds += time.perf_counter() - t
        return self._resolve(reply)

    def fetch_weights(self, version: int) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        self.request_weights(version)
        fut = self._weights_request
        self._weights_request = None
        t = time.perf_counter()
        reply = fut.result()
        self.ray_seconds += time.perf_counter() - t
        return self._resolve(reply)

    def counters(self) -> dict[str, float]:
        return {
            "ray_seconds": self.ray_seconds,
            "submit_seconds": self.submit_seconds,
            "pack_seconds": self.pack_seconds,
            "throttled_seconds": self.throttled_seconds,
            "refused": self.refused,
            "weight_pulls": self.weight_pulls,
            "add_errors": self.add_errors,
        }

    def drain_pull_seconds(self) -> list[float]:
        recent = list(self._pull_seconds)
        self._pull_seconds.clear()
        return recent


class ApexActor:
    """Ray actor shell around :class:`ActorCore` and :class:`RayActorTransport`.

    ``replay`` and ``learner`` are actor handles or, better, the names of those actors: a name
    is a plain string in the constructor's arguments, so a restart never depends on handles
    kept alive elsewhere (Ray warns about handles in the arguments of a restartable actor).
    """

    def __init__(
        self,
        cfg: Mapping[str, Any],
        actor_id: int,
        num_actors: int,
        replay: Any,
        learner: Any,
        cpus: list[int] | None = None,
        trace_medium: bool = False,
    ) -> None:
        import ray

        from apex_pong.apex.placement import pin_this_process

        pin_this_process(cpus)  # before torch starts threads: they inherit the CPU set
        if cfg.get("obs") == "pixels":  # state actors act in numpy and never import torch
            import torch

            torch.set_num_threads(1)  # many actors share the cores; batch-K inference is small
        nice = int(cfg.get("actor_nice", 0))
        if nice:
            # Actors produce more than the learner consumes; on a busy CPU the learner should win.
            os.nice(nice)
        replay = ray.get_actor(replay) if isinstance(replay, str) else replay
        learner = ray.get_actor(learner) if isinstance(learner, str) else learner
        ctx = ray.get_runtime_context()
        # A restarted actor plays new games rather than replaying its first life's seeds.
        incarnation = (
            int.from_bytes(os.urandom(2), "little") + 1 if ctx.was_current_actor_reconstructed else 0
        )
        self.core = ActorCore(cfg, actor_id, num_actors, incarnation=incarnation, trace_medium=trace_medium)
        self.transport = RayActorTransport(replay, learner)
        self.incarnation = incarnation
        # Where this incarnation runs: "ADDRESS/NODE_ID" (summary.json, actors.<i>.node).
        self.node = f"{ray.util.get_node_ip_address()}/{ctx.get_node_id()}"

    def run_chunk(
        self, steps: int, medium_step: int | None = None, chunk: int | None = None
    ) -> dict[str, Any]:
        cpu = time.process_time()
        result = self.core.run_chunk(steps, self.transport, medium_step, chunk)
        if self.core.trace is not None:
            result["trace"] = self.core.take_trace()
        result["cpu_seconds"] = time.process_time() - cpu  # this process, all its threads
        result["incarnation"] = self.incarnation
        result["pid"] = os.getpid()
        result["node"] = self.node
        return result

    def flush(self) -> int:
        """Send what is batched and wait for every add; returns :meth:`ActorCore.open_transitions`."""
        self.core.flush(self.transport)
        return self.core.open_transitions()

    def ping(self) -> int:
        return os.getpid()

    def placement(self) -> dict[str, Any]:
        """This process's pid and the CPUs it may run on (what pinning did)."""
        from apex_pong.apex.placement import process_placement

        return process_placement()


def apex_actor_class(num_cpus: float, max_restarts: int = -1) -> Any:
    """The Ray actor class of :class:`ApexActor` with ``num_cpus`` (may be fractional).

    No task events for its calls (``enable_task_events=False``, every method: the driver calls
    ``run_chunk`` a few times a second for the whole run): Ray's GCS keeps the events of every
    task, up to 100,000 tasks and then a million dropped attempts' ids, which grew it by about
    a megabyte a minute (benchmarks/README.md, the soak). Errors still reach the caller."""
    import ray

    return ray.remote(
        num_cpus=float(num_cpus), max_restarts=max_restarts, max_task_retries=0, enable_task_events=False
    )(ApexActor)
