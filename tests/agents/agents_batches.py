"""Test helpers for tests/agents: small sampled batches in the format of docs/internals.md."""

from __future__ import annotations

import numpy as np


def make_batch(obs_shape: tuple[int, ...], batch_size: int, seed: int = 0, num_actions: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    if len(obs_shape) == 3:
        obs = rng.integers(0, 256, (batch_size, *obs_shape), dtype=np.uint8)
        next_obs = rng.integers(0, 256, (batch_size, *obs_shape), dtype=np.uint8)
    else:
        obs = rng.standard_normal((batch_size, *obs_shape)).astype(np.float32)
        next_obs = rng.standard_normal((batch_size, *obs_shape)).astype(np.float32)
    discount = np.full(batch_size, 0.99**3, dtype=np.float32)
    discount[::4] = 0.0
    return {
        "obs": obs,
        "next_obs": next_obs,
        "action": rng.integers(0, num_actions, batch_size).astype(np.int64),
        "reward": rng.standard_normal(batch_size).astype(np.float32),
        "discount": discount,
        "weights": rng.uniform(0.2, 1.0, batch_size).astype(np.float32),
        "indices": np.arange(batch_size, dtype=np.int64),
    }
