"""Ape-X's evaluator: the run's greedy games on a snapshot of the learner's weights, in a Ray
actor of its own, while the actors and the learner go on.

The runner hands it the learner's published weights (an object reference: the driver never
copies them) with the env steps and learner updates at which they were taken, and polls the
answer without waiting; the evaluation's row in ``evals.csv`` carries those counts, not the ones
of the moment it finished. One evaluation at a time: one still playing when the next is due
makes that one skip (said in the run's output).

Its games play on one torch thread (beside busy cores a forward on several threads waited for
busy siblings: five greedy games of the state MLP took 24.8 s that way, 0.75 s on one thread),
at a lower priority than the actors and the replay shard (at the same priority they held the
shard's answers back and the learner waited), and on a pinned local run on the actors' CPUs,
off the learner's. It reserves no CPU in Ray's books (``num_cpus=0``, like a replay shard): on
a small machine its games still take CPU from the rest, which ``benchmarks/README.md`` measures.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Mapping
from typing import Any

from apex_pong.config import TrainConfig, config_from_dict

__all__ = ["EVAL_NICE", "EvaluatorCore", "evaluator_actor"]

# Niceness added to the evaluator's process (Linux).
EVAL_NICE = 10


class EvaluatorCore:
    """Greedy games of the run's network with weights it is given (no Ray: testable as is).

    Args:
        cfg: the run's settings (its network, env and ``eval_episodes``).
        obs_shape, num_actions: the network's input and output.
        seed: the evaluation games' seed (the same for every evaluation of a run).
        cpus: CPUs to pin this process to (None: anywhere).
    """

    def __init__(
        self,
        cfg: TrainConfig | Mapping[str, Any],
        obs_shape: tuple[int, ...],
        num_actions: int,
        seed: int,
        cpus: list[int] | None = None,
    ) -> None:
        import torch

        from apex_pong.agents.build import make_policy
        from apex_pong.apex.placement import pin_this_process

        self.cfg = cfg if isinstance(cfg, TrainConfig) else config_from_dict(dict(cfg))
        pin_this_process(cpus)
        if hasattr(os, "nice"):
            with contextlib.suppress(OSError):
                os.nice(EVAL_NICE)
        torch.set_num_threads(1)
        self.policy = make_policy(self.cfg, tuple(obs_shape), int(num_actions))
        self.seed = int(seed)

    def evaluate(
        self, weights: Mapping[str, Any], version: int, env_steps: int, learner_updates: int
    ) -> dict[str, Any]:
        """Play the run's greedy games with ``weights``; the result names the snapshot."""
        from apex_pong.run.evaluate import evaluate

        t0 = time.perf_counter()
        self.policy.set_weights(weights, int(version))
        result = evaluate(self.policy.net, self.cfg.env_kwargs(), self.cfg.eval_episodes, seed=self.seed)
        result.update(
            env_steps=int(env_steps),
            learner_updates=int(learner_updates),
            weights_version=int(version),
            seconds=time.perf_counter() - t0,
        )
        return result

    def placement(self) -> dict[str, Any]:
        """This process's pid and the CPUs it may run on, its torch threads and niceness."""
        import torch

        from apex_pong.apex.placement import process_placement

        return {**process_placement(), "torch_threads": torch.get_num_threads(), "nice": os.nice(0)}

    def ping(self) -> bool:
        return True


def evaluator_actor(node_id: str | None = None) -> Any:
    """The Ray actor class of the evaluator: no CPU reserved, on ``node_id`` (the driver's node)
    when it can be, restarted by Ray if it dies (the next evaluation then plays)."""
    import ray

    options: dict[str, Any] = {"num_cpus": 0, "max_restarts": -1, "max_task_retries": 0}
    if node_id is not None:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node_id=node_id, soft=True)
    return ray.remote(**options)(EvaluatorCore)
