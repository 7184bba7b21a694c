"""The Ape-X learner's Ray actor shell: the learner core, its loop in a thread, weights served beside it."""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from typing import Any

from apex_pong.apex.learner_loop import LearnerLoop
from apex_pong.apex.learner_transport import RayLearnerTransport
from apex_pong.config import TrainConfig, config_from_dict

__all__ = ["ApexLearner", "apex_learner_class"]


class ApexLearner:
    """Ray actor shell: the learner core, its loop in a thread, weights served beside it.

    A threaded actor: :class:`~apex_pong.apex.learner_loop.LearnerLoop` runs in its own thread
    while ``get_weights``, ``stats``, ``state_dict`` and ``set_progress`` are served beside it.

    Args:
        cfg: the run's settings as a dict.
        obs_shape, num_actions: the env's.
        shards: replay shard handles.
        state: a learner ``state_dict`` to resume from (or None).
        torch_threads: intra-op threads of the learner's torch.
    """

    def __init__(
        self,
        cfg: Mapping[str, Any],
        obs_shape: Sequence[int],
        num_actions: int,
        shards: Sequence[Any],
        state: Mapping[str, Any] | None = None,
        torch_threads: int = 1,
    ) -> None:
        # torch here, not at the module's top: an actor that looks the learner up by name
        # (ray.get_actor) loads this class, and with it this module, for the method table.
        import dataclasses

        import ray
        import torch

        from apex_pong.agents.build import learner_batch, make_learner

        torch.set_num_threads(max(1, int(torch_threads)))
        self.cfg: TrainConfig = config_from_dict(dict(cfg))
        self.gpu_ids = [str(i) for i in ray.get_gpu_ids()]
        if self.gpu_ids and self.cfg.device.startswith("cuda:"):
            # Ray made the one GPU it gave this actor the only one it sees: cuda:0, whatever N was.
            self.cfg = dataclasses.replace(self.cfg, device="cuda")
        self.core = make_learner(self.cfg, tuple(obs_shape), int(num_actions))
        if state is not None:
            self.core.load_state_dict(state)
        self.transport = RayLearnerTransport(shards)
        self.loop = LearnerLoop(
            self.core,
            self.transport,
            batch_size=learner_batch(self.cfg),  # transitions, or r2d2's sequences
            prefetch=max(2, self.cfg.replay_shards),
            publish_interval=self.cfg.weights_publish_interval,
            batches_per_request=self.cfg.sample_batches,
            # Published when an actor (or the driver) pulls, in that call's thread: the weights
            # snapshot and ray.put (1-2 ms for the noisy state MLP) leave the learner thread, and
            # no version is published that nobody pulls (it published about 8 a second for 4 pulls).
            publish_in_loop=False,
        )
        self.loop.publish()
        self._thread: threading.Thread | None = None

    def start(self) -> bool:
        if self._thread is None:
            self._thread = threading.Thread(target=self.loop.run_safely, name="apex-learner", daemon=True)
            self._thread.start()
        return True

    def stop(self, timeout_s: float = 30.0) -> int:
        """Stop the loop (after its current update); returns the update count."""
        self.loop.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.core.num_updates

    def get_weights(self, version: int) -> tuple[int, Any, int] | None:
        """None when ``version`` is the newest published, else ``(version, ObjectRef, version)``.

        Publishes first if the online weights are ``weights_publish_interval`` updates newer than
        the published ones (:meth:`LearnerLoop.publish_if_due`, in this call's thread)."""
        self.loop.publish_if_due()
        published = self.transport.published
        if published is None or published[0] == version:
            return None
        return published[0], published[1], published[0]

    def set_progress(self, fraction: float) -> None:
        """Where the run is (env steps / budget): anneals the replay's IS exponent beta."""
        self.loop.beta_progress = min(1.0, max(0.0, float(fraction)))

    def stats(self) -> dict[str, Any]:
        """The loop's :meth:`LearnerLoop.stats`, with where the learner trains: ``device`` (the
        torch device of its networks) and ``gpu_ids`` (the GPUs Ray gave this actor)."""
        return {**self.loop.stats(), "device": str(self.core.device), "gpu_ids": list(self.gpu_ids)}

    def state_dict(self) -> dict[str, Any]:
        return self.loop.state_dict()

    def ping(self) -> bool:
        return True

    def placement(self) -> dict[str, Any]:
        """This process's pid and the CPUs it may run on (what pinning did)."""
        from apex_pong.apex.placement import process_placement

        return process_placement()


def apex_learner_class(
    num_cpus: float, node_id: str | None = None, max_concurrency: int = 8, num_gpus: float = 0.0
) -> Any:
    """The Ray actor class of :class:`ApexLearner` (threaded, pinned to ``node_id`` if given,
    with ``num_gpus`` of its node's GPUs: :func:`apex_pong.apex.session.learner_gpus`).

    No task events for its calls (the actors' ``get_weights``, the driver's ``stats`` and
    ``set_progress`` twice a second): see :func:`apex_pong.apex.actor.apex_actor_class`."""
    import ray

    options: dict[str, Any] = {
        "num_cpus": float(num_cpus),
        "num_gpus": float(num_gpus),
        "max_restarts": 0,
        "max_concurrency": max_concurrency,
        "enable_task_events": False,
    }
    if node_id is not None:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node_id=node_id, soft=False)
    return ray.remote(**options)(ApexLearner)
