"""Replay memory stays within its capacity: filling a full buffer three times over again
allocates nothing more (numpy's allocations are traced by tracemalloc), for state and pixels."""

from __future__ import annotations

import tracemalloc

import pytest

from apex_pong.bench.replay_bench import _filled

CAPACITY = 2000


@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_full_replay_allocates_nothing_more(obs):
    tracemalloc.start()
    try:
        replay, add_one = _filled(obs, CAPACITY, True, 0)
        replay.sample(32)  # the first sample allocates the batch arrays every sample reuses
        full = tracemalloc.get_traced_memory()[0]
        for _ in range(3 * CAPACITY // 50):  # three capacities more, in adds of 50
            add_one()
            if replay.inserts % 500 == 0:
                replay.sample(32)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert len(replay) == CAPACITY and replay.inserts >= 4 * CAPACITY
    assert after <= full * 1.01 + 256 * 1024, (obs, full, after)
