"""The shared medium's walk keeps a bounded window of speeds, with the same values as before.

It held one float per medium step for the whole run (a list that grew without bound); now it
keeps only the steps its reader can still ask for: an actor's view goes only forward, the
runner's clock a little behind its newest row.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from apex_pong.apex.shared_medium import _BLOCK, _SEED_TAG, MediumClock, MediumWalk, SharedMediumView
from apex_pong.envs.medium import random_walk_step
from apex_pong.envs.params import RANDOM_WALK_HIGH, RANDOM_WALK_LOW

SPEED, SIGMA = 1.0, 0.05


def unbounded(seed: int, steps: int, speed: float = SPEED, sigma: float = SIGMA) -> list[float]:
    """The walk as it was computed before: every step kept, from one generator in blocks."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SEED_TAG]))
    low, high = RANDOM_WALK_LOW * speed, RANDOM_WALK_HIGH * speed
    speeds = [float(speed)]
    while len(speeds) < steps:
        s = speeds[-1]
        for z in rng.standard_normal(_BLOCK).tolist():
            s = random_walk_step(s, z, sigma, low, high)
            speeds.append(s)
    return speeds[:steps]


def bits(values) -> list[bytes]:
    return [struct.pack("<d", v) for v in values]


@pytest.mark.parametrize("seed", [0, 7])
def test_an_actors_view_plays_the_same_speeds_bit_for_bit(seed):
    steps = 6 * _BLOCK + 123
    reference = unbounded(seed, steps + 1)
    view = SharedMediumView(MediumWalk("random_walk", SPEED, SIGMA, seed))
    played = {}
    rng = np.random.default_rng(1)
    while view.t < steps - 200:
        if rng.random() < 0.3:  # a new chunk, sometimes after the run's clock moved on
            view.seek(view.t + 1 + int(rng.integers(0, 300)))
            assert view.speed == reference[max(0, view.t)]
        for _ in range(int(rng.integers(1, 200))):
            m = view.t + 1
            played[m] = view.step()
    assert bits(played.values()) == bits(reference[m] for m in played)
    assert len(view.walk._speeds) <= 2 * _BLOCK + 1  # the list the walk keeps


def test_the_clock_writes_the_same_medium_csv(tmp_path):
    """Two actors of 2 games, chunks of a few hundred steps: medium.csv and the published
    steps hold exactly the unbounded walk's values (to the 9 digits of the file)."""

    class Store:
        def __init__(self):
            self.sent = []

        def set_medium(self, step, speed):
            self.sent.append((step, speed))

    reference = unbounded(3, 12 * _BLOCK)
    store = Store()
    walk = MediumWalk("random_walk", SPEED, SIGMA, 3)
    clock = MediumClock(walk, games=4, num_actors=2, path=tmp_path / "medium.csv", store=store)
    env_steps, rng = 0, np.random.default_rng(0)
    while env_steps < 4 * 10 * _BLOCK:
        actor = int(rng.integers(0, 2))
        first = clock.chunk_start(actor, env_steps)
        played = int(rng.integers(1, 400))
        env_steps += 2 * played
        clock.chunk_done(actor, [first, first + played - 1], env_steps)
        assert len(walk._speeds) <= 3 * _BLOCK
    clock.close()
    rows = (tmp_path / "medium.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(len(rows)))
    assert [r.split(",")[1] for r in rows] == [f"{reference[m]:.9g}" for m in range(len(rows))]
    assert bits(speed for _, speed in store.sent) == bits(reference[m] for m, _ in store.sent)


def test_memory_stays_bounded_over_ten_million_steps():
    """Ten million medium steps (a long run's actors, stepping and jumping forward): the walk
    holds at most a few blocks of speeds at any time."""
    walk = MediumWalk("random_walk", SPEED, SIGMA, 0)
    view = SharedMediumView(walk)
    longest = 0
    while view.t < 10_000_000:
        view.seek(view.t + 1 + 20_000)  # the run's clock moved on while this actor was away
        for _ in range(50):
            view.step()
        longest = max(longest, len(walk._speeds))
    assert view.t >= 10_000_000
    assert longest <= 20_000 + 2 * _BLOCK + 1


def test_a_dropped_step_is_a_value_error():
    walk = MediumWalk("random_walk", SPEED, SIGMA, 0)
    view = SharedMediumView(walk)
    view.seek(3 * _BLOCK)
    view.step()
    with pytest.raises(ValueError, match=rf"medium step 5 was dropped; allowed: an integer >= {3 * _BLOCK}"):
        walk.speed(5)
    assert walk.speed(3 * _BLOCK) == unbounded(0, 3 * _BLOCK + 1)[-1]  # the window's oldest


def test_a_schedule_keeps_nothing_per_step():
    walk = MediumWalk(((0, 1.0), (100, 1.5)), SPEED, SIGMA, 0)
    walk.forget_before(10**9)
    assert walk.speed(5) == 1.0 and walk.speed(10**8) == 1.5 and walk.kept == 0
