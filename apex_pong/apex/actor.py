"""The Ape-X actor's Ray actor shell: an ActorCore and its Ray transport in one restartable Ray actor."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import Any

from apex_pong.apex.actor_core import ActorCore
from apex_pong.apex.actor_transport import RayActorTransport

__all__ = ["ApexActor", "apex_actor_class"]


class ApexActor:
    """Ray actor shell around :class:`~apex_pong.apex.actor_core.ActorCore` and
    :class:`~apex_pong.apex.actor_transport.RayActorTransport` (``torch.set_num_threads(1)`` on
    pixels; its Ray class is :func:`apex_actor_class`'s, with fractional CPUs and ``max_restarts``).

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
        if cfg.get("obs") == "pixels" or cfg.get("algo") == "r2d2":  # DQN on vectors acts in numpy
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
        """Send what is batched and wait for every add; returns
        :meth:`~apex_pong.apex.actor_core.ActorCore.open_transitions`."""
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
