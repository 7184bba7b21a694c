"""Every actor's CPU share fits a node: the share comes from the nodes, not the cluster's total."""

from __future__ import annotations

import math

import pytest

from apex_pong.apex.placement import MIN_ACTOR_CPUS, actor_share


def placed(free: list[float], share: float) -> int:
    return sum(math.floor(c / share + 1e-9) for c in free)


@pytest.mark.parametrize(
    ("free", "n"),
    [
        ([1.0, 2.0], 4),  # the two-node cluster seen: 3 free / 4 = 0.75 fitted only 3 actors
        ([1.0], 2),
        ([1.0, 1.0, 1.0], 2),
        ([0.5, 3.0], 5),
        ([7.0], 1),
        ([1.0, 2.0], 40),
        ([0.3, 0.3, 0.3], 7),
    ],
)
def test_every_actor_fits_a_node_at_the_largest_such_share(free, n):
    share = actor_share(free, n)
    assert placed(free, share) >= n
    assert MIN_ACTOR_CPUS <= share <= 1.0
    # No larger share (by a visible step) places them all.
    bigger = min(1.0, share * 1.01 + 1e-4)
    assert bigger == 1.0 or placed(free, bigger) < n


def test_the_total_share_would_have_left_an_actor_out():
    free = [1.0, 2.0]
    total_share = math.floor(sum(free) / 4 * 1e4) / 1e4  # what the runner did
    assert placed(free, total_share) == 3
    assert placed(free, actor_share(free, 4)) == 4


def test_a_plan_with_an_actor_that_cannot_be_placed_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"num_actors=500 cannot be placed.*allowed: at most 200"):
        actor_share([1.0, 1.0], 500)
    with pytest.raises(ValueError, match=r"actor_cpus=0.75 places only 3 of num_actors=4"):
        actor_share([1.0, 2.0], 4, fixed=0.75)
    assert actor_share([1.0, 2.0], 3, fixed=0.75) == 0.75
