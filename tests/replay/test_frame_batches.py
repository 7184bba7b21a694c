"""Pixels through Ape-X: each new frame sent once, each distinct frame once in learner batches.

Real frames (the vector env's 84x84 Pong frames through the NStepAdder); the learner batch is
measured in the format a shard returns, and the update on it is compared with the update on
full stacks.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apex_pong.agents import DQNLearnerCore
from apex_pong.config import TrainConfig
from apex_pong.envs.vector import RefractivePongVectorEnv
from apex_pong.replay import NStepAdder, concat_batches, make_replay, pack_batch
from apex_pong.replay.batches import FrameSender, decode_frames, decode_pixels

K, N, S = 4, 3, 4


def _pong_batches(steps: int, seed: int = 0, per_send: int = 12) -> list[dict[str, np.ndarray]]:
    """Real pixel wire batches as an actor sends them (``per_send`` transitions merged per send)."""
    cfg = TrainConfig(obs="pixels", points_to_win=2, max_episode_steps=300)
    venv = RefractivePongVectorEnv(K, **cfg.env_kwargs())
    rng = np.random.default_rng(seed)
    adder = NStepAdder(K, N, 0.99, "pixels", S)
    obs, _ = venv.reset(seed=seed)
    adder.reset(obs)
    sends, pending, n = [], [], 0
    for _ in range(steps):
        actions = rng.integers(0, 3, K)
        obs, reward, term, trunc, info = venv.step(actions)
        done = term | trunc
        final = info.get("final_obs") if done.any() else None
        batch = adder.add(actions, reward, term, trunc, obs, final)
        if batch is not None:
            pending.append(batch)
            n += len(batch["action"])
            if n >= per_send:
                sends.append(concat_batches(pending))
                pending, n = [], 0
    venv.close()
    return sends


@pytest.fixture(scope="module")
def sends() -> list[dict[str, np.ndarray]]:
    return _pong_batches(400)


def _filled(sends, strip: bool, seed: int = 3):
    replay = make_replay("pixels", 4000, (S, 84, 84), prioritized=True, seed=seed, frame_stack=S)
    sender = FrameSender()
    for b in sends:
        replay.add(sender.strip(dict(b)) if strip else b)
    return replay, sender


def test_learner_batch_bytes_per_sample_are_at_most_five_eighths_of_two_stacks(sends) -> None:
    replay, _ = _filled(sends, strip=True)
    b = 64
    batch = replay.sample_frames(b)
    two_stacks = 2 * S * 84 * 84
    packed = len(pack_batch(batch)) / b  # the real bytes of the format, headers included
    raw = sum(a.nbytes for a in batch.values()) / b
    assert raw <= packed + 64
    assert packed <= 5 / 8 * two_stacks, (packed, two_stacks)
    # Each distinct frame once: never more frames than the 2 * S - 1 per sample that n < S allows.
    frames = batch["row_mask"].shape[0]
    assert frames <= b * (2 * S - max(0, S - N))


def test_frames_format_decodes_to_the_stacks_sample_gives(sends) -> None:
    a, _ = _filled(sends, strip=False, seed=5)
    c, _ = _filled(sends, strip=False, seed=5)
    full = {k: v.copy() for k, v in a.sample(48).items()}
    compact = c.sample_frames(48)
    obs, next_obs = decode_pixels(compact)
    np.testing.assert_array_equal(obs, full["obs"])
    np.testing.assert_array_equal(next_obs, full["next_obs"])
    for key in ("action", "reward", "discount", "weights", "indices"):
        np.testing.assert_array_equal(compact[key], full[key])
    # Observation and next observation share frames: the newest of obs is the oldest of next_obs
    # when n < S (n = 3, S = 4: 7 distinct frames per sample, not 8).
    assert np.array_equal(compact["obs_idx"][:, N], compact["next_obs_idx"][:, 0])


def test_frames_sent_once_store_the_same_transitions(sends) -> None:
    full, _ = _filled(sends, strip=False, seed=7)
    stripped, sender = _filled(sends, strip=True, seed=7)
    assert stripped.inserts == full.inserts and len(stripped) == len(full)
    assert stripped.storage.transitions_dropped == 0
    slots = np.arange(len(full))
    for r in (full, stripped):
        assert np.array_equal(r._ids[slots], slots)
    outs = []
    for r in (full, stripped):
        out = r.storage.out_arrays(slots.size)
        r.storage.gather(slots, out)
        outs.append(out)
    for key in ("obs", "next_obs", "action", "reward", "discount"):
        np.testing.assert_array_equal(outs[0][key], outs[1][key])
    # About one frame per transition goes out (plus episode starts), against ~2 self-contained.
    carried_full = sum(len(b["frames"]) for b in sends)
    assert sender.frames_carried < 0.7 * carried_full
    assert sender.frames_carried == stripped.storage.frames_written


def test_references_to_frames_a_storage_lacks_drop_those_transitions(sends) -> None:
    sender = FrameSender()
    stripped = [sender.strip(dict(b)) for b in sends]
    # A fresh replay never saw the stream: references cannot be resolved, so those rows go.
    replay = make_replay("pixels", 4000, (S, 84, 84), frame_stack=S)
    later = stripped[5]
    assert len(later["frame_ids"]) > len(later["frames"])
    stored = replay.add(later)
    assert replay.storage.transitions_dropped == len(later["action"]) - stored > 0
    # What was stored is right: every stored stack equals the self-contained batch's stack.
    obs_full, next_full = decode_pixels(sends[5])
    refs = np.asarray(later["frame_ids"])
    carried = len(later["frames"])
    keep = ~((later["obs_idx"] >= carried).any(1) | (later["next_obs_idx"] >= carried).any(1))
    assert keep.sum() == stored and refs.size > carried
    out = replay.storage.out_arrays(stored)
    replay.storage.gather(np.arange(stored), out)
    np.testing.assert_array_equal(out["obs"], obs_full[keep])
    np.testing.assert_array_equal(out["next_obs"], next_full[keep])
    with pytest.raises(ValueError, match="earlier batches"):
        decode_frames(later)


@pytest.mark.parametrize("noisy", [False, True])
def test_update_on_the_frames_batch_equals_the_update_on_full_stacks(sends, noisy: bool) -> None:
    replay, _ = _filled(sends, strip=True, seed=11)
    compact = replay.sample_frames(16)
    obs, next_obs = decode_pixels(compact)
    frame_keys = ("frame_rows", "row_mask", "obs_idx", "next_obs_idx")
    full = {k: v for k, v in compact.items() if k not in frame_keys}
    full.update(obs=obs, next_obs=next_obs)
    cores = [
        DQNLearnerCore((S, 84, 84), 3, noisy=noisy, dueling=True, device="cpu", seed=2) for _ in range(2)
    ]
    r_full = cores[0].update(full)
    r_compact = cores[1].update(compact)
    np.testing.assert_array_equal(r_full["priorities"], r_compact["priorities"])
    assert r_full["loss"] == r_compact["loss"]
    for p, q in zip(cores[0].online.parameters(), cores[1].online.parameters()):
        assert torch.equal(p, q)


def test_sample_frames_needs_pixels() -> None:
    replay = make_replay("state", 10, (6,))
    with pytest.raises(ValueError, match="pixel replay"):
        replay.sample_frames(4)
