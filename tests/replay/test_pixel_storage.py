"""Pixel replay: frames kept once, exact stacks after sampling, eviction never shows a wrong frame."""

from __future__ import annotations

import numpy as np
import pytest
from replay_fakes import FakeVectorEnv

from apex_pong.replay import NStepAdder, PixelStorage, make_replay
from apex_pong.replay.batches import decode_pixels


def fill_from_adder(replay, k: int, n: int, s: int, steps: int, p_end: float, seed: int = 0, check=None):
    """Drive a fake frame-stacking vector env through the adder into ``replay``.

    Returns {insert id: (obs, next_obs)} of every transition, as the env produced them.
    ``check(replay, truth)`` runs after each add.
    """
    env = FakeVectorEnv(k, True, s, seed=seed, p_end=p_end)
    adder = NStepAdder(k, n, 0.99, "pixels", frame_stack=s)
    adder.reset(env.reset())
    truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    replay_env_frames[:] = [0]
    for step in range(steps):
        nxt, rew, term, trunc, final = env.step(np.zeros(k))
        batch = adder.add(np.zeros(k), rew, term, trunc, nxt, final if (term | trunc).any() else None)
        if batch is None:
            continue
        obs, next_obs = decode_pixels(batch)  # the wire batch is self-contained
        first = replay.inserts
        replay.add(batch)
        for i in range(len(obs)):
            truth[first + i] = (obs[i], next_obs[i])
        if check is not None:
            check(replay, truth)
        del step
    replay_env_frames[0] = env.frames_made
    return truth


replay_env_frames = [0]  # frames the last fill_from_adder's env produced


def all_live(replay) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Gather every live slot straight from storage (no sampling randomness)."""
    slots = np.flatnonzero(replay._ids >= 0)
    out = {
        "obs": np.empty((slots.size, *replay.storage.obs_shape), np.uint8),
        "next_obs": np.empty((slots.size, *replay.storage.obs_shape), np.uint8),
        "action": np.empty(slots.size, np.int64),
        "reward": np.empty(slots.size, np.float32),
        "discount": np.empty(slots.size, np.float32),
    }
    replay.storage.gather(slots, out)
    return replay._ids[slots], out


def assert_live_match(replay, truth) -> None:
    ids, out = all_live(replay)
    for j, tid in enumerate(ids):
        np.testing.assert_array_equal(out["obs"][j], truth[tid][0])
        np.testing.assert_array_equal(out["next_obs"][j], truth[tid][1])


@pytest.mark.parametrize("prioritized", [True, False])
def test_stacks_reconstruct_exactly_and_frames_are_stored_once(prioritized: bool) -> None:
    k, n, s = 4, 3, 4
    replay = make_replay("pixels", 2000, (s, 5, 6), prioritized=prioritized, seed=0, frame_stack=s)
    truth = fill_from_adder(replay, k, n, s, steps=150, p_end=0.02)
    assert_live_match(replay, truth)
    sample = replay.sample(64)
    assert sample["obs"].shape == (64, s, 5, 6) and sample["obs"].dtype == np.uint8
    for j, tid in enumerate(sample["indices"]):
        np.testing.assert_array_equal(sample["obs"][j], truth[tid][0])
        np.testing.assert_array_equal(sample["next_obs"][j], truth[tid][1])
    # each distinct frame once: S per episode start plus one per step and env (adder batches
    # carry up to n + S frames per transition; the storage recognised the repeats)
    st = replay.state()
    made = replay_env_frames[0]
    # every frame the env made is stored exactly once, except the newest ones of running
    # episodes that no emitted transition needed yet (at most n + S per env)
    assert made - k * (n + s) <= st["frames_written"] <= made
    assert st["frames_reused"] > 3 * st["frames_written"]


def test_batches_without_frame_ids_still_work() -> None:
    k, n, s = 2, 2, 3
    replay = make_replay("pixels", 500, (s, 5, 6), prioritized=False, seed=0, frame_stack=s)
    env = FakeVectorEnv(k, True, s, seed=1, p_end=0.1)
    adder = NStepAdder(k, n, 0.9, "pixels", frame_stack=s)
    adder.reset(env.reset())
    truth = {}
    for _ in range(60):
        nxt, rew, term, trunc, final = env.step(np.zeros(k))
        batch = adder.add(np.zeros(k), rew, term, trunc, nxt, final)
        if batch is None:
            continue
        batch = {key: v for key, v in batch.items() if key not in ("frame_ids", "stream")}
        obs, next_obs = decode_pixels(batch)
        first = replay.inserts
        replay.add(batch)
        truth.update({first + i: (obs[i], next_obs[i]) for i in range(len(obs))})
    assert_live_match(replay, truth)
    assert replay.state()["frames_reused"] == 0


@pytest.mark.parametrize(
    ("capacity", "frame_capacity", "p_end"),
    [
        (50, 40, 0.05),  # frame ring smaller than the transition ring: frames run out first
        (50, 60, 0.5),  # short episodes: S + 1 frames per step for envs that end
        # long episodes: the frame ring needs capacity + (n + S) x K frames (the oldest
        # transitions' earlier frames, the newest ones' later frames) + S x K (the episode starts)
        # never to invalidate
        (64, 64 + 7 * 3 + 4 * 3 + 2, 0.0),
    ],
)
def test_evicted_frames_invalidate_their_transitions(capacity: int, frame_capacity: int, p_end: float):
    k, n, s = 3, 3, 4
    replay = make_replay(
        "pixels", capacity, (s, 5, 6), prioritized=True, seed=0, frame_stack=s, frame_capacity=frame_capacity
    )

    def check(rep, truth):
        assert_live_match(rep, truth)  # no live transition shows an overwritten frame
        assert len(rep) <= capacity
        assert rep.tree.total == pytest.approx(float(rep.tree.get(np.flatnonzero(rep._ids >= 0)).sum()))

    truth = fill_from_adder(replay, k, n, s, steps=200, p_end=p_end, seed=capacity, check=check)
    st = replay.state()
    if frame_capacity < capacity:
        assert st["invalidated"] > 0 and len(replay) < capacity
    if p_end == 0.0:
        assert st["invalidated"] == 0 and len(replay) == capacity
    # sampling only ever returns live transitions, with their own frames
    for _ in range(20):
        sample = replay.sample(32)
        for j, tid in enumerate(sample["indices"]):
            np.testing.assert_array_equal(sample["obs"][j], truth[tid][0])
    # a late priority update for an invalidated transition is dropped
    dead = [tid for tid in truth if replay._ids[tid % capacity] != tid]
    assert replay.update_priorities(dead[-5:], np.ones(len(dead[-5:]))) == 0


def test_uniform_sampling_skips_invalidated() -> None:
    k, n, s = 3, 2, 4
    replay = make_replay("pixels", 60, (s, 5, 6), prioritized=False, seed=0, frame_stack=s, frame_capacity=30)
    truth = fill_from_adder(replay, k, n, s, steps=100, p_end=0.3, seed=5)
    assert replay.state()["invalidated"] > 0
    for _ in range(20):
        sample = replay.sample(16)
        assert np.all(replay._ids[sample["indices"] % 60] == sample["indices"])
        for j, tid in enumerate(sample["indices"]):
            np.testing.assert_array_equal(sample["next_obs"][j], truth[tid][1])


def test_memory_of_100k_pixel_transitions_is_under_1_gb() -> None:
    # np.zeros does not touch the pages, so this allocates address space only
    replay = make_replay("pixels", 100_000, (4, 84, 84), prioritized=True, frame_stack=4)
    storage = replay.storage
    assert isinstance(storage, PixelStorage)
    assert storage.frame_capacity >= 125_000  # 25% margin over one frame per transition
    total = replay.nbytes  # every array of the buffer: frame ring, indices, columns, sum tree
    assert total <= 1_000_000_000, total
    # ... and still under with a sample of 512 stacks (the output arrays) beside it
    out = replay.sample_buffers(512)
    assert total + sum(a.nbytes for a in out.values()) <= 1_000_000_000


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda b: b.update(frames=b["frames"].astype(np.float32)), "frames"),
        (lambda b: b.update(obs_idx=b["obs_idx"] + 1000), "obs_idx"),
        (lambda b: b.update(next_obs_idx=b["next_obs_idx"][:, :2]), "next_obs_idx"),
        (lambda b: b.pop("frames"), "frames"),
        (lambda b: b.update(frame_ids=b["frame_ids"][:1]), "frame_ids"),
        (lambda b: b.update(frame_ids=b["frame_ids"] - 100), "frame_ids"),
    ],
)
def test_pixel_batch_validation(mutate, match: str) -> None:
    k, s = 2, 4
    replay = make_replay("pixels", 100, (s, 5, 6), frame_stack=s)
    env = FakeVectorEnv(k, True, s, seed=0, p_end=0.0)
    adder = NStepAdder(k, 1, 0.9, "pixels", frame_stack=s)
    adder.reset(env.reset())
    nxt, rew, term, trunc, _ = env.step(np.zeros(k))
    batch = adder.add(np.zeros(k), rew, term, trunc, nxt)
    mutate(batch)
    with pytest.raises(ValueError, match=match):
        replay.add(batch)
    assert replay.inserts == 0 and replay.state()["frames_written"] == 0


def test_second_reset_never_maps_new_frames_onto_old_ones() -> None:
    """One adder, reset twice (as an actor does on a restart or a resume): the frames of the new
    episodes must not reuse the frame ids of the old ones in the same replay."""
    k, n, s = 2, 2, 3
    replay = make_replay("pixels", 1000, (s, 5, 6), prioritized=False, seed=0, frame_stack=s)
    adder = NStepAdder(k, n, 0.9, "pixels", frame_stack=s)
    truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for round_ in range(3):
        env = FakeVectorEnv(k, True, s, seed=10 + round_, p_end=0.05)
        adder.reset(env.reset())
        for _ in range(40):
            nxt, rew, term, trunc, final = env.step(np.zeros(k))
            batch = adder.add(np.zeros(k), rew, term, trunc, nxt, final if (term | trunc).any() else None)
            if batch is None:
                continue
            obs, next_obs = decode_pixels(batch)
            first = replay.inserts
            replay.add(batch)
            truth.update({first + i: (obs[i], next_obs[i]) for i in range(len(obs))})
    assert_live_match(replay, truth)
