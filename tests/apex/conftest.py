"""In-process stand-ins for the Ray wire, so tests/apex drives the actor and learner bodies without Ray.

`LocalShardTransport` is an actor's transport that calls a `ReplayShard` directly; `LocalLearnerTransport`
is the learner's, with futures that are already resolved. Both count what went through them.
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Mapping

import numpy as np
import pytest

from apex_pong.apex.replay_actor import ReplayShard
from apex_pong.config import TrainConfig


def _done(value: object) -> concurrent.futures.Future:
    fut: concurrent.futures.Future = concurrent.futures.Future()
    fut.set_result(value)
    return fut


class WeightServer:
    """Stands in for the learner's `get_weights(version)`: None when unchanged."""

    def __init__(self, weights: Mapping[str, np.ndarray], version: int = 0) -> None:
        self.weights = dict(weights)
        self.version = version
        self.requests = 0

    def publish(self, version: int, weights: Mapping[str, np.ndarray]) -> None:
        self.version, self.weights = version, dict(weights)

    def get(self, version: int):
        self.requests += 1
        if version == self.version:
            return None
        return self.weights, self.version, self.version


class LocalShardTransport:
    """An actor transport over a ReplayShard in this process (parked adds: it samples until stored)."""

    def __init__(self, shard: ReplayShard, server: WeightServer) -> None:
        self.shard = shard
        self.server = server
        self.sent: list[dict[str, np.ndarray]] = []
        self.refused = 0
        self.weight_pulls = 0
        self.ready_answer = True  # what ready() says: False mimics adds still in flight
        self._pending: int | None = None

    def send(self, batch, progress=None):
        self.sent.append(batch)
        if self.shard.add(batch, progress) > 0:  # parked: the actor pauses until it is stored
            self.refused += 1
            while self.shard.parked() > 0:
                # What the Ray transport's pause waits for: the learner sampling.
                self.shard.sample(32)

    def ready(self):
        return self.ready_answer

    def request_weights(self, version):
        if self._pending is None:
            self._pending = version

    def poll_weights(self):
        if self._pending is None:
            return None
        version, self._pending = self._pending, None
        return self.fetch_weights(version)

    def fetch_weights(self, version):
        reply = self.server.get(version)
        if reply is not None:
            self.weight_pulls += 1
        return reply

    def flush(self):
        pass

    def counters(self):
        return {
            "ray_seconds": 0.0,
            "throttled_seconds": 0.0,
            "refused": self.refused,
            "weight_pulls": self.weight_pulls,
        }

    def drain_pull_seconds(self):
        return []


class LocalLearnerTransport:
    """A learner transport over ReplayShards in this process; sample futures are already resolved."""

    def __init__(self, shards: list[ReplayShard], server: WeightServer | None = None) -> None:
        self.shards = shards
        self.num_shards = len(shards)
        self.server = server
        self.requests: list[int] = []
        self.priority_updates = 0
        self.separate_priority_updates = 0
        self.priorities_sent = 0
        self.published: list[int] = []

    def sample(self, shard, batch_size, beta_progress, priorities=None, batches=None):
        self.requests.append(shard)
        if priorities is not None:
            self.priority_updates += 1
            self.priorities_sent += len(priorities[0])
        batch = self.shards[shard].sample(batch_size, beta_progress, *(priorities or (None, None)), batches)
        if isinstance(batch, list):
            return _done(batch)
        # Copy: the buffer reuses its output arrays, and Ray would have serialised them by now.
        return _done(None if batch is None else {k: np.array(v) for k, v in batch.items()})

    def update_priorities(self, shard, indices, priorities):
        self.priority_updates += 1
        self.separate_priority_updates += 1
        self.priorities_sent += len(indices)
        self.shards[shard].update_priorities(indices, priorities)

    def publish(self, version, weights):
        self.published.append(version)
        if self.server is not None:
            self.server.publish(version, weights)


@pytest.fixture
def small_cfg() -> TrainConfig:
    """State observations, tiny network and replay: fast enough for unit tests."""
    return TrainConfig(
        obs="state",
        envs=4,
        hidden=[32, 32],
        batch_size=32,
        learning_starts=200,
        replay_capacity=5000,
        actor_batch=50,
        weight_sync_interval=100,
        num_actors=2,
        samples_per_insert=0.0,
        target_update_interval=50,
        weights_publish_interval=5,
        points_to_win=3,
        max_episode_steps=2000,
        seed=3,
    ).validate()
