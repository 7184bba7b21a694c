"""Ape-X on Ray: actors, replay shards, the learner and the runner that wires them.

The Ray actors here are thin shells around plain classes that tests drive in one process:
:class:`~apex_pong.apex.actor_core.ActorCore` (vector env, policy copy, n-step adder, initial
priorities), :class:`~apex_pong.apex.replay_actor.ReplayShard` (the replay module's prioritized
buffer behind a :class:`~apex_pong.apex.rate_limiter.SampleToInsertRatio`) and
:class:`~apex_pong.apex.learner_loop.LearnerLoop` (``DQNLearnerCore`` with prefetched samples).
:func:`~apex_pong.apex.runner.train_distributed` is ``apex-pong train --num-actors N``.

Nothing is imported eagerly: ``import apex_pong.apex`` neither imports Ray nor torch.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "ActorCore",
    "LearnerLoop",
    "ReplayShard",
    "SampleToInsertRatio",
    "check_ray_address",
    "train_distributed",
]

_WHERE = {
    "ActorCore": "apex_pong.apex.actor_core",
    "LearnerLoop": "apex_pong.apex.learner_loop",
    "ReplayShard": "apex_pong.apex.replay_actor",
    "SampleToInsertRatio": "apex_pong.apex.rate_limiter",
    "check_ray_address": "apex_pong.apex.runner",
    "train_distributed": "apex_pong.apex.runner",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'apex_pong.apex' has no attribute {name!r}")
