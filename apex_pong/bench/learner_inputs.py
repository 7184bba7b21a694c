"""What the learner benchmark feeds its contestants: random batches, a filled replay, a prefetch thread."""

from __future__ import annotations

import queue
import threading
from typing import Any

import numpy as np

__all__ = [
    "FRAME_STACK",
    "GAMMA_N",
    "NUM_ACTIONS",
    "OBS_TYPES",
    "STATE_DIM",
    "PrefetchSampler",
    "default_capacity",
    "make_filled_replay",
    "obs_shape",
    "random_sampled_batch",
    "wire_batch",
]

OBS_TYPES = ("pixels", "state")
NUM_ACTIONS = 3  # Pong: no-op, up, down
FRAME_STACK = 4  # paper section 4: a stack of 4 frames
STATE_DIM = 6  # a stand-in state size; the MLP's cost hardly depends on it
GAMMA_N = 0.99**3  # Ape-X 3-step returns with gamma 0.99


def obs_shape(obs: str) -> tuple[int, ...]:
    """The network's input shape for ``obs`` (a Pong frame stack, or a state vector)."""
    return (FRAME_STACK, 84, 84) if obs == "pixels" else (STATE_DIM,)


def default_capacity(obs: str) -> int:
    """The replay capacity the benchmark fills when none is given."""
    # Large enough that sampling touches a realistic sum tree; small enough to fill in about a second.
    return 5_000 if obs == "pixels" else 50_000


def random_sampled_batch(obs: str, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``batch_size`` random transitions in the sampled format, stacks in full (the bare step's batch)."""
    shape = obs_shape(obs)
    if obs == "pixels":
        o = rng.integers(0, 256, (batch_size, *shape), dtype=np.uint8)
        no = rng.integers(0, 256, (batch_size, *shape), dtype=np.uint8)
    else:
        o = rng.standard_normal((batch_size, *shape)).astype(np.float32)
        no = rng.standard_normal((batch_size, *shape)).astype(np.float32)
    return {
        "obs": o,
        "next_obs": no,
        "action": rng.integers(0, NUM_ACTIONS, batch_size).astype(np.int64),
        "reward": rng.standard_normal(batch_size).astype(np.float32),
        "discount": np.where(rng.random(batch_size) < 0.05, 0.0, GAMMA_N).astype(np.float32),
        "weights": rng.uniform(0.3, 1.0, batch_size).astype(np.float32),
    }


def wire_batch(obs: str, size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``size`` random transitions in the replay wire format (docs/internals.md), as actors send them."""
    n = 3
    batch: dict[str, np.ndarray] = {
        "action": rng.integers(0, NUM_ACTIONS, size).astype(np.int64),
        "reward": rng.standard_normal(size).astype(np.float32),
        "discount": np.where(rng.random(size) < 0.05, 0.0, GAMMA_N).astype(np.float32),
        "priority": rng.uniform(0.01, 2.0, size).astype(np.float32),
    }
    if obs == "pixels":
        # One game's consecutive frames: transition i stacks frames i..i+3, its next_obs is n steps on.
        frames = rng.integers(0, 256, (size + FRAME_STACK + n, 84, 84), dtype=np.uint8)
        obs_idx = np.arange(size, dtype=np.int32)[:, None] + np.arange(FRAME_STACK, dtype=np.int32)[None, :]
        batch.update(frames=frames, obs_idx=obs_idx, next_obs_idx=obs_idx + n)
    else:
        batch.update(
            obs=rng.standard_normal((size, STATE_DIM)).astype(np.float32),
            next_obs=rng.standard_normal((size, STATE_DIM)).astype(np.float32),
        )
    return batch


def make_filled_replay(obs: str, capacity: int, seed: int) -> Any:
    """A prioritized replay with Ape-X's settings, filled to ``capacity`` with random transitions."""
    from apex_pong.replay import make_replay  # the colleague's module (docs/internals.md)

    replay = make_replay(
        obs_type=obs,
        capacity=capacity,
        obs_shape=obs_shape(obs),
        prioritized=True,
        alpha=0.6,  # Ape-X
        beta0=0.4,  # Ape-X
        beta_steps=1_000_000,
        eps=1e-6,
        seed=seed,
        frame_stack=FRAME_STACK,
    )
    rng = np.random.default_rng(seed)
    chunk = 500
    while len(replay) < capacity:
        replay.add(wire_batch(obs, min(chunk, capacity - len(replay)), rng))
    return replay


class PrefetchSampler:
    """Samples on a background thread, one batch ahead, as the Ape-X learner keeps replay requests in
    flight (the Ape-X design). Priority updates go back through a queue and are applied by the same
    thread before its next sample, so the replay is only ever touched by one thread."""

    def __init__(self, replay: Any, batch_size: int, depth: int = 2) -> None:
        self._replay = replay
        self._batch_size = batch_size
        self._batches: queue.Queue = queue.Queue(maxsize=depth)
        self._priorities: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            while True:
                try:
                    idx, prio = self._priorities.get_nowait()
                except queue.Empty:
                    break
                self._replay.update_priorities(idx, prio)
            batch = self._replay.sample(self._batch_size)
            while not self._stop.is_set():
                try:
                    self._batches.put(batch, timeout=0.05)
                    break
                except queue.Full:
                    continue

    def get(self) -> dict[str, np.ndarray]:
        return self._batches.get()

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        self._priorities.put((indices, priorities))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
