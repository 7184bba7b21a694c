"""Actor supervision: chunks handed out, chunks collected, deaths noticed, restarts counted.

The runner drives each Ape-X actor in chunks of env steps (``run_chunk``); this module owns that
bookkeeping so the runner keeps only what a chunk's result means for the run:

- :class:`ActorSlot`: one actor's handle, its outstanding chunk, and its counters for
  ``summary.json`` (:meth:`ActorSlot.report`).
- :class:`Supervisor`: hands a chunk to every idle live actor (:meth:`Supervisor.issue_idle`),
  waits for finished ones (:meth:`Supervisor.finished`), and turns each into its result or, for an
  actor that died (``RayActorError``; Ray restarts it, ``max_restarts=-1``), into None after
  counting the restart and scheduling a retry with a growing pause. An actor that fails
  ``MAX_FAILURES_IN_A_ROW`` chunks in a row is given up on; when every actor is, the run fails.
  An exception raised inside an actor (``RayTaskError``: it is alive, its code failed) ends the
  run, after ``check_infrastructure`` had the chance to name a dead shard or learner instead.

A dead actor's chunk is salvaged by the runner: the env steps and episodes its last add carried
to replay are counted, the rest is handed out again.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from apex_pong.run.errors import one_line

__all__ = ["MAX_FAILURES_IN_A_ROW", "ActorSlot", "RunFailed", "Supervisor", "start_failure"]

MAX_FAILURES_IN_A_ROW = 20  # an actor that never finishes a chunk again is given up on


class RunFailed(Exception):
    """A replay shard or the learner failed: the run ends (checkpoint and summary still written)."""


_STARTED = {"ApexLearner": "the learner", "ReplayShardActor": "a replay shard"}


def start_failure(exc: BaseException) -> str:
    """Why the learner or a replay shard did not start, in one line: which of them (from the
    ``ray::...:Class.__init__()`` header of Ray's error) and the error its ``__init__`` raised
    (the last line of the traceback Ray carries), not the header alone."""
    m = re.search(r"ray::(?:\S*:)?(\w+)\.__init__\(\)", str(exc))
    who = _STARTED.get(m.group(1), m.group(1)) if m else "the learner or a replay shard"
    return f"{who} did not start: {one_line(exc)}"


@dataclass
class ActorSlot:
    actor_id: int
    handle: Any
    ref: Any = None
    steps: int = 0
    issued_at: float = 0.0  # perf_counter when the outstanding chunk was handed out
    issued_env_steps: int = 0  # the run's env steps then
    alive: bool = True
    restarting: bool = False
    failures_in_a_row: int = 0
    retry_at: float = 0.0
    env_steps: int = 0
    episodes: int = 0
    epsilons: list[float] = field(default_factory=list)
    weights_version: int = -1
    max_weights_lag: int = 0
    weight_pulls: int = 0
    transitions_sent: int = 0
    wall_seconds: float = 0.0
    ray_seconds: float = 0.0
    throttled_seconds: float = 0.0
    refused: int = 0
    restarts: int = 0
    dropped: int = 0  # transitions of counted env steps lost with a dead incarnation or at the end
    chunk: int = -1  # the id of the chunk in flight (its adds carry it with the chunk's progress)
    open: int = 0  # env steps counted whose transitions the actor still holds (n-step windows)
    pulls_before: int = 0
    sent_before: int = 0
    extra: dict[str, Any] = field(default_factory=dict)  # node: the node of the last chunk; nodes

    def update(self, res: dict[str, Any]) -> None:
        """Fold a chunk's result into the counters."""
        if self.restarting:  # a new incarnation counts its pulls and sends from zero
            self.pulls_before += self.weight_pulls
            self.sent_before += self.transitions_sent
        self.restarting = False
        self.failures_in_a_row = 0
        self.env_steps += int(res["steps"])
        self.episodes += len(res["episodes"])
        self.epsilons = [float(e) for e in res["epsilons"]]
        self.weights_version = int(res["weights_version"])
        self.max_weights_lag = max(self.max_weights_lag, int(res["max_weights_lag"]))
        self.weight_pulls = int(res["weight_pulls"])
        self.transitions_sent = int(res["transitions_sent"])
        self.wall_seconds += float(res["wall_seconds"])
        self.ray_seconds += float(res["ray_seconds"])
        self.throttled_seconds += float(res["throttled_seconds"])
        self.refused += int(res["refused"])
        node = res.get("node")  # "ADDRESS/NODE_ID" that played this chunk (a restart may move it)
        if node:
            self.extra["node"] = node
            if node not in self.extra.setdefault("nodes", []):
                self.extra["nodes"].append(node)

    def drop(self, transitions: int) -> None:
        """Count transitions of counted env steps that never reached replay."""
        self.dropped += int(transitions)

    @property
    def epsilon(self) -> float:
        """The largest epsilon of the actor's games (its Prometheus gauge)."""
        return max(self.epsilons) if self.epsilons else 0.0

    def report(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "epsilons": self.epsilons,
            "epsilon_min": min(self.epsilons) if self.epsilons else None,
            "epsilon_max": max(self.epsilons) if self.epsilons else None,
            "weights_version": self.weights_version,
            "max_weights_lag": self.max_weights_lag,
            "weight_pulls": self.weight_pulls + self.pulls_before,
            "transitions_sent": self.transitions_sent + self.sent_before,
            "ray_call_share": self.ray_seconds / self.wall_seconds if self.wall_seconds else None,
            "throttled_share": self.throttled_seconds / self.wall_seconds if self.wall_seconds else None,
            "refused_adds": self.refused,
            "restarts": self.restarts,
            "dropped_transitions": self.dropped,
            "alive": self.alive,
            "node": self.extra.get("node"),
            "nodes": self.extra.get("nodes", []),
        }


class Supervisor:
    """Hands out and collects the actors' chunks (see the module docstring).

    Args:
        slots: one per actor.
        games: K, games per actor (chunks are whole vector steps).
        on_restart: called with an actor's id when it died (metrics, counters).
        write: prints a line for people (the progress display's ``write``).
        check_infrastructure: raises RunFailed naming a dead learner or shard.
        restarts: restarts counted before (a resumed run's).
    """

    def __init__(
        self,
        slots: list[ActorSlot],
        games: int,
        on_restart: Callable[[int], None],
        write: Callable[[str], None],
        check_infrastructure: Callable[[], None],
        restarts: int = 0,
    ) -> None:
        self.slots = slots
        self.games = int(games)
        self.on_restart = on_restart
        self.write = write
        self.check_infrastructure = check_infrastructure
        self.actor_restarts = int(restarts)

    def busy(self) -> list[ActorSlot]:
        return [s for s in self.slots if s.ref is not None]

    def idle(self, now: float) -> list[ActorSlot]:
        return [s for s in self.slots if s.alive and s.ref is None and now >= s.retry_at]

    def issue(self, slot: ActorSlot, steps: int, env_steps: int, **kwargs: Any) -> int:
        """Hand ``slot`` a chunk of at least ``steps`` env steps (whole vector steps; ``kwargs``
        go to ``run_chunk``); returns the steps handed out."""
        k = self.games
        slot.steps = max(k, math.ceil(steps / k) * k)
        slot.issued_at = time.perf_counter()
        slot.issued_env_steps = int(env_steps)
        slot.ref = slot.handle.run_chunk.remote(slot.steps, **kwargs)
        return slot.steps

    def finished(self, timeout_s: float) -> list[ActorSlot]:
        """Slots whose chunk is done (waits up to ``timeout_s`` for the first)."""
        import ray

        busy = self.busy()
        if not busy:
            return []
        ready, _ = ray.wait([s.ref for s in busy], num_returns=1, timeout=timeout_s)
        if not ready:
            return []
        ready, _ = ray.wait([s.ref for s in busy], num_returns=len(busy), timeout=0)
        ready_set = set(ready)
        return [s for s in busy if s.ref in ready_set]

    def collect(self, slot: ActorSlot) -> dict[str, Any] | None:
        """The finished chunk's result (counters folded into ``slot``), or None if the actor died."""
        import ray

        ref, slot.ref = slot.ref, None
        try:
            res = ray.get(ref)
        except ray.exceptions.RayTaskError as exc:  # raised inside the actor: it is alive
            self.check_infrastructure()
            raise RunFailed(f"actor {slot.actor_id} failed: {one_line(exc)}") from None
        except ray.exceptions.RayActorError as exc:
            self._on_death(slot, exc)
            return None
        slot.update(res)
        return res

    def _on_death(self, slot: ActorSlot, exc: Exception) -> None:
        slot.failures_in_a_row += 1
        slot.retry_at = time.perf_counter() + min(5.0, 0.2 * slot.failures_in_a_row)
        if not slot.restarting:
            slot.restarting = True
            slot.restarts += 1
            self.actor_restarts += 1
            self.on_restart(slot.actor_id)
            self.write(f"apex-pong: actor {slot.actor_id} died ({one_line(exc)}); Ray restarts it")
        if slot.failures_in_a_row >= MAX_FAILURES_IN_A_ROW:
            slot.alive = False
            self.write(f"apex-pong: warning: actor {slot.actor_id} keeps failing; going on without it")
            if not any(s.alive for s in self.slots):
                raise RunFailed("every actor keeps dying")
