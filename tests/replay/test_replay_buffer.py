"""Uniform and prioritized replay over state observations: distribution, weights, FIFO, staleness."""

from __future__ import annotations

import time

import numpy as np
import pytest

from apex_pong.replay import PrioritizedReplay, Replay, UniformReplay, make_replay

D = 3


def state_batch(ids: range | list[int], priority: list[float] | None = None) -> dict[str, np.ndarray]:
    """Transitions whose obs[:, 0] (and action) is their number, so a sample tells which it drew."""
    ids = np.asarray(list(ids))
    obs = np.zeros((ids.size, D), dtype=np.float32)
    obs[:, 0] = ids
    batch = {
        "obs": obs,
        "next_obs": obs + 1.0,
        "action": ids.astype(np.int64),
        "reward": ids.astype(np.float32) * 0.5,
        "discount": np.full(ids.size, 0.99, dtype=np.float32),
    }
    if priority is not None:
        batch["priority"] = np.asarray(priority, dtype=np.float32)
    return batch


def prioritized(capacity: int, **kwargs) -> PrioritizedReplay:
    kwargs.setdefault("seed", 0)
    replay = make_replay("state", capacity, (D,), prioritized=True, **kwargs)
    assert isinstance(replay, PrioritizedReplay)
    return replay


def counts(replay: Replay, draws: int, batch_size: int, capacity: int) -> np.ndarray:
    hits = np.zeros(capacity)
    for _ in range(draws // batch_size):
        s = replay.sample(batch_size)
        hits += np.bincount(s["action"], minlength=capacity)
    return hits


def chi_square(observed: np.ndarray, probs: np.ndarray) -> float:
    expected = probs * observed.sum()
    return float(((observed - expected) ** 2 / expected).sum())


# Critical values of the chi-square distribution at p = 0.001 (tables), so a correct sampler
# fails a fixed-seed run with probability < 0.1%. Stratified sampling only lowers the variance.
CHI2_CRIT_0001 = {3: 16.266, 4: 18.467, 7: 24.322}


@pytest.mark.parametrize(
    ("priorities", "alpha"),
    [
        ([1.0, 2.0, 3.0, 4.0], 1.0),
        ([1.0, 2.0, 3.0, 4.0], 0.5),
        ([0.1, 5.0, 1.0, 1.0, 2.5], 0.6),
        ([3.0] * 8, 0.6),  # equal priorities: uniform
    ],
)
def test_sampling_is_proportional_to_priority_alpha(priorities: list[float], alpha: float) -> None:
    cap = len(priorities)
    replay = prioritized(cap, alpha=alpha, eps=1e-6)
    replay.add(state_batch(range(cap), priority=priorities))
    hits = counts(replay, 40_000, 50, cap)
    p = (np.asarray(priorities) + 1e-6) ** alpha
    stat = chi_square(hits, p / p.sum())
    assert stat < CHI2_CRIT_0001[cap - 1], (hits, stat)


def test_small_priority_still_sampled_and_zero_priority_gets_eps() -> None:
    replay = prioritized(2, alpha=1.0, eps=0.01)
    replay.add(state_batch([0, 1], priority=[0.0, 0.99]))
    assert replay.tree.get([0, 1]).tolist() == pytest.approx([0.01, 1.0])
    hits = counts(replay, 20_000, 100, 2)
    assert hits[0] > 0 and hits[0] / hits.sum() == pytest.approx(0.01, abs=0.005)


def test_uniform_sampling_is_uniform_with_unit_weights() -> None:
    replay = make_replay("state", 8, (D,), prioritized=False, seed=1)
    assert isinstance(replay, UniformReplay)
    replay.add(state_batch(range(8)))
    hits = counts(replay, 40_000, 100, 8)
    assert chi_square(hits, np.full(8, 1 / 8)) < CHI2_CRIT_0001[7]
    s = replay.sample(16)
    assert s["weights"].dtype == np.float32 and np.all(s["weights"] == 1.0)
    assert replay.update_priorities(s["indices"], np.ones(16)) == 0


def test_importance_weights_hand_computed() -> None:
    # P = [0.1, 0.2, 0.3, 0.4], N = 4, beta = 0.5: w = (N P)^-beta = [1.581, 1.118, 0.913, 0.791];
    # a batch of 10 has one stratum per unit of the total 10, so slot 0 is always in it and the
    # batch max is w_0: normalised w = sqrt(0.1 / P) = [1, 0.7071, 0.5774, 0.5].
    replay = prioritized(4, alpha=1.0, beta0=0.5, eps=1e-9)
    replay.add(state_batch(range(4), priority=[1.0, 2.0, 3.0, 4.0]))
    s = replay.sample(10)
    expected = np.array([1.0, np.sqrt(0.5), np.sqrt(1 / 3), 0.5])
    assert s["action"].tolist() == [0, 1, 1, 2, 2, 2, 3, 3, 3, 3]  # stratified: exactly proportional
    np.testing.assert_allclose(s["weights"], expected[s["action"]], rtol=1e-6)
    # beta = 1: w = 1 / (N P), normalised: P_0 / P
    replay.set_beta_progress(1.0)
    s = replay.sample(10)
    np.testing.assert_allclose(s["weights"], (0.1 / np.array([0.1, 0.2, 0.3, 0.4]))[s["action"]], rtol=1e-6)


@pytest.mark.parametrize(
    ("beta0", "beta_steps", "calls", "expected"),
    [
        (0.4, 10, 0, 0.4),
        (0.4, 10, 5, 0.7),
        (0.4, 10, 10, 1.0),
        (0.4, 10, 25, 1.0),
        (0.5, 0, 100, 0.5),  # beta_steps 0: only set_beta_progress moves beta
        (1.0, 4, 2, 1.0),
    ],
)
def test_beta_annealing_over_sample_calls(beta0: float, beta_steps: int, calls: int, expected: float) -> None:
    replay = prioritized(4, beta0=beta0, beta_steps=beta_steps)
    replay.add(state_batch(range(4)))
    for _ in range(calls):
        replay.sample(2)
    assert replay.beta == pytest.approx(expected)
    assert replay.state()["beta"] == pytest.approx(expected)


def test_set_beta_progress_wins_and_clips() -> None:
    replay = prioritized(4, beta0=0.4, beta_steps=10)
    replay.add(state_batch(range(4)))
    replay.set_beta_progress(0.5)
    assert replay.beta == pytest.approx(0.7)
    for _ in range(20):
        replay.sample(2)
    assert replay.beta == pytest.approx(0.7)
    replay.set_beta_progress(3.0)
    assert replay.beta == 1.0
    with pytest.raises(ValueError, match="fraction"):
        replay.set_beta_progress(-0.1)


@pytest.mark.parametrize("is_prioritized", [True, False])
def test_fifo_eviction_at_capacity(is_prioritized: bool) -> None:
    replay = make_replay("state", 5, (D,), prioritized=is_prioritized, seed=0)
    assert replay.add(state_batch(range(3))) == 3
    assert replay.add(state_batch(range(3, 7))) == 4
    assert len(replay) == 5 and replay.inserts == 7
    drawn = set(replay.sample(200)["action"].tolist())
    assert drawn == {2, 3, 4, 5, 6}  # 0 and 1 were the oldest
    # a batch larger than the buffer keeps its newest rows
    assert replay.add(state_batch(range(10, 18))) == 5
    assert set(replay.sample(200)["action"].tolist()) == {13, 14, 15, 16, 17}
    assert replay.inserts == 15 and replay.samples == 400


def test_sample_returns_the_stored_transition() -> None:
    replay = prioritized(16)
    replay.add(state_batch(range(16)))
    s = replay.sample(32)
    assert set(s) == {"obs", "next_obs", "action", "reward", "discount", "weights", "indices"}
    assert s["obs"].dtype == np.float32 and s["obs"].shape == (32, D)
    assert s["indices"].dtype == np.int64 and s["action"].dtype == np.int64
    np.testing.assert_array_equal(s["obs"][:, 0], s["action"])
    np.testing.assert_array_equal(s["next_obs"], s["obs"] + 1.0)
    np.testing.assert_allclose(s["reward"], s["action"] * 0.5)
    np.testing.assert_array_equal(s["indices"], s["action"])  # insert ids = numbers here


def test_samples_do_not_alias_and_out_is_refilled_in_place() -> None:
    replay = prioritized(64)
    replay.add(state_batch(range(64)))
    first = replay.sample(16)
    kept = first["obs"].copy()
    replay.sample(16)
    np.testing.assert_array_equal(first["obs"], kept)  # a later sample leaves earlier ones alone
    # output arrays are reused only once nothing outside the buffer references them
    view = first["next_obs"][:, :1]
    kept_next = view.copy()
    del first
    queued = [replay.sample(16) for _ in range(10)]  # more than the pool keeps: fresh ones then
    np.testing.assert_array_equal(view, kept_next)
    assert len({id(b["obs"]) for b in queued}) == 10
    del queued
    seen = set()
    for _ in range(6):  # a loop that keeps one batch at a time cycles through two sets
        batch = replay.sample(16)
        seen.add(id(batch["obs"]))
    assert len(seen) == 2
    out = replay.sample_buffers(16)
    again = replay.sample(16, out=out)
    assert again is out
    np.testing.assert_array_equal(out["obs"][:, 0], out["action"])
    with pytest.raises(ValueError, match="batch_size=8"):
        replay.sample(8, out=out)


def test_new_transitions_get_the_max_priority() -> None:
    replay = prioritized(8, alpha=0.5, eps=0.0 + 1e-6)
    replay.add(state_batch(range(2)))
    assert replay.tree.get([0, 1]).tolist() == pytest.approx([1.0, 1.0])  # max starts at 1
    replay.update_priorities([0, 1], [8.999999, 0.5])
    replay.add(state_batch([2]))
    assert replay.tree.get([2]).tolist() == pytest.approx([3.0])  # (8.999999 + 1e-6) ** 0.5
    replay.add(state_batch([3], priority=[15.999999]))  # a given priority raises the max too
    replay.add(state_batch([4]))
    assert replay.tree.get([3, 4]).tolist() == pytest.approx([4.0, 4.0])


def test_update_priorities_applies_fresh_and_drops_stale() -> None:
    replay = prioritized(4, alpha=1.0, eps=1e-6)
    replay.add(state_batch(range(4)))
    s = replay.sample(8)
    old = s["indices"].copy()
    assert replay.update_priorities(old, np.full(8, 2.0)) == 8
    # slots 0 and 1 get newer transitions (insert ids 4, 5) before the next late update arrives
    replay.add(state_batch([4, 5]))
    before = replay.tree.get(np.arange(4)).copy()
    applied = replay.update_priorities(old, np.full(8, 100.0))
    fresh = old % 4 >= 2
    assert applied == int(fresh.sum())
    after = replay.tree.get(np.arange(4))
    assert after[0] == before[0] and after[1] == before[1]  # new transitions keep their priority
    for slot in (2, 3):
        if slot in old:
            assert after[slot] == pytest.approx(100.0)
    assert replay.state()["stale_priority_updates"] == 8 - applied


def test_sample_512_of_100k_is_fast() -> None:
    replay = prioritized(100_000)
    for start in range(0, 100_000, 10_000):
        replay.add(state_batch(range(start, start + 10_000)))
    replay.sample(512)
    t0 = time.perf_counter()
    for _ in range(20):
        s = replay.sample(512)
        replay.update_priorities(s["indices"], np.abs(s["reward"]))
    per_call = (time.perf_counter() - t0) / 20
    assert per_call < 0.05  # about 1 ms on one core; generous for a busy CI box


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"capacity": 0}, "capacity=0"),
        ({"capacity": -5}, "capacity=-5"),
        ({"alpha": -0.1}, "alpha=-0.1"),
        ({"beta0": 1.5}, "beta0=1.5"),
        ({"beta0": -0.1}, "beta0=-0.1"),
        ({"eps": 0.0}, "eps=0.0"),
        ({"beta_steps": -1}, "beta_steps=-1"),
        ({"obs_type": "rgb"}, "obs_type='rgb'"),
        ({"obs_shape": (3, 4)}, "obs_shape"),
        ({"obs_type": "pixels", "obs_shape": (3, 84, 84), "frame_stack": 4}, "frame_stack=4"),
    ],
)
def test_make_replay_validation(kwargs: dict, match: str) -> None:
    args = {"obs_type": "state", "capacity": 10, "obs_shape": (D,)} | kwargs
    with pytest.raises(ValueError, match=match) as err:
        make_replay(**args)
    assert "allowed" in str(err.value)


def test_sample_and_add_validation() -> None:
    replay = prioritized(4)
    with pytest.raises(ValueError, match="empty"):
        replay.sample(2)
    replay.add(state_batch(range(2)))
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="batch_size"):
            replay.sample(bad)  # type: ignore[arg-type]
    batch = state_batch(range(2))
    batch["obs"] = batch["obs"][:, :2]
    with pytest.raises(ValueError, match="obs"):
        replay.add(batch)
    batch = state_batch(range(2))
    del batch["discount"]
    with pytest.raises(ValueError, match="discount"):
        replay.add(batch)
    with pytest.raises(ValueError, match="priority"):
        replay.add(state_batch(range(2), priority=[1.0, np.nan]))
    with pytest.raises(ValueError, match="entries"):
        replay.update_priorities([0, 1], [1.0])
    assert len(replay) == 2 and replay.inserts == 2  # rejected batches left nothing behind


def test_both_buffers_satisfy_the_protocol() -> None:
    for flag in (True, False):
        replay = make_replay("state", 4, (D,), prioritized=flag)
        assert isinstance(replay, Replay)
        assert {"size", "capacity", "inserts", "samples"} <= set(replay.state())
