"""A replay shard that Ray restarts comes back from its last snapshot (a real Ray runtime)."""

from __future__ import annotations

import time

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from apex_pong.apex.replay_actor import replay_shard_actor  # noqa: E402
from apex_pong.apex.session import start_ray  # noqa: E402
from apex_pong.config import TrainConfig  # noqa: E402

pytestmark = pytest.mark.integration


def _batch(n, rng):
    return {
        "obs": rng.standard_normal((n, 6)).astype(np.float32),
        "next_obs": rng.standard_normal((n, 6)).astype(np.float32),
        "action": rng.integers(0, 3, n),
        "reward": rng.standard_normal(n).astype(np.float32),
        "discount": np.full(n, 0.97, np.float32),
        "priority": rng.random(n).astype(np.float32),
    }


def test_a_killed_shard_restarts_from_its_snapshot(tmp_path):
    owner = False
    if not ray.is_initialized():
        owner = start_ray(num_cpus=1)
    try:
        cfg = TrainConfig(
            obs="state",
            replay_capacity=2000,
            learning_starts=100,
            batch_size=32,
            samples_per_insert=0.0,
            seed=1,
        )
        path = tmp_path / "replay-shard0.npz"
        shard = replay_shard_actor().remote(cfg.to_dict(), (6,), 0, None, snapshot=str(path))
        rng = np.random.default_rng(0)
        for _ in range(6):
            ray.get(shard.add.remote(_batch(50, rng)))
        info = ray.get(shard.save_snapshot.remote(str(path)))
        assert info["size"] == 300 and info["bytes"] == path.stat().st_size
        pid = ray.get(shard.ping.remote())
        ray.kill(shard, no_restart=False)
        deadline = time.time() + 60
        stats = None
        while time.time() < deadline:  # ray.kill returns at once: wait for the new process
            try:
                stats = ray.get(shard.stats.remote(), timeout=10)
                if stats["pid"] != pid:
                    break
            except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
                pass
            time.sleep(0.5)
        assert stats is not None and stats["pid"] != pid, "the shard did not come back"
        assert stats["size"] == 300 and stats["inserts"] == 300
        assert stats["snapshot_loaded"]["path"] == str(path) and stats["snapshot_error"] is None
        ray.kill(shard)
    finally:
        if owner:
            ray.shutdown()
