"""SumTree: hand-drawn trees, boundaries, non power-of-two capacities, validation."""

from __future__ import annotations

import numpy as np
import pytest

from apex_pong.replay import SumTree

# capacity 5 is padded to 8 leaves; leaves 5..7 stay 0 and can never be found.
#
#                      15
#             /                 \
#           10                    5
#        /      \              /     \
#       3        7            5       0
#      / \      / \          / \     / \
#     1   2    3   4        5   0   0   0
#    [0] [1]  [2] [3]      [4] pad pad pad
#
# prefix sums:  [0,1) -> 0   [1,3) -> 1   [3,6) -> 2   [6,10) -> 3   [10,15] -> 4
FIVE = [1.0, 2.0, 3.0, 4.0, 5.0]


@pytest.mark.parametrize(
    ("prefix", "leaf"),
    [
        (0.0, 0),
        (0.999, 0),
        (1.0, 1),
        (2.999, 1),
        (3.0, 2),
        (5.999, 2),
        (6.0, 3),
        (9.999, 3),
        (10.0, 4),
        (14.999, 4),
        (15.0, 4),  # the total itself: the last positive leaf, never a padding leaf
        (-3.0, 0),  # clipped to 0
        (1e9, 4),  # clipped to the total
    ],
)
def test_find_five_leaves(prefix: float, leaf: int) -> None:
    tree = SumTree(5)
    tree.update(np.arange(5), FIVE)
    assert tree.total == 15.0
    assert tree.find([prefix]).tolist() == [leaf]


def test_find_is_batched() -> None:
    tree = SumTree(5)
    tree.update(np.arange(5), FIVE)
    queries = [0.0, 1.0, 3.0, 6.0, 10.0, 14.5]
    assert tree.find(queries).tolist() == [0, 1, 2, 3, 4, 4]
    assert tree.find(queries).dtype == np.int64


# Zero leaves are skipped, also at the boundaries between them:
#
#            5
#        /       \
#       2         3
#      / \       / \
#     0   2     0   3
@pytest.mark.parametrize(("prefix", "leaf"), [(0.0, 1), (1.999, 1), (2.0, 3), (4.999, 3), (5.0, 3)])
def test_find_skips_zero_leaves(prefix: float, leaf: int) -> None:
    tree = SumTree(4)
    tree.update([0, 1, 2, 3], [0.0, 2.0, 0.0, 3.0])
    assert tree.find([prefix]).tolist() == [leaf]


@pytest.mark.parametrize("capacity", [1, 2, 3, 5, 7, 8, 9, 1000, 1023, 1025])
def test_any_capacity_matches_cumsum(capacity: int) -> None:
    rng = np.random.default_rng(capacity)
    values = rng.random(capacity) * (rng.random(capacity) < 0.7)  # some zeros
    values[rng.integers(capacity)] = 0.5  # at least one positive
    tree = SumTree(capacity)
    tree.update(np.arange(capacity), values)
    assert tree.total == pytest.approx(values.sum(), rel=1e-12)
    queries = rng.random(2000) * values.sum()
    expected = np.searchsorted(np.cumsum(values), queries, side="right")
    found = tree.find(queries)
    assert np.array_equal(found, expected)
    assert np.all(values[found] > 0)


def test_single_leaf() -> None:
    # capacity 1: the root is the leaf
    tree = SumTree(1)
    tree.update([0], [2.5])
    assert tree.total == 2.5
    assert tree.find([0.0, 2.5, 9.0]).tolist() == [0, 0, 0]


def test_update_recomputes_parents_and_last_duplicate_wins() -> None:
    tree = SumTree(4)
    tree.update([0, 1, 2, 3], [1.0, 1.0, 1.0, 1.0])
    tree.update([2, 2, 0], [5.0, 7.0, 0.0])  # leaf 2 gets 7 (the later value)
    assert tree.get([0, 1, 2, 3]).tolist() == [0.0, 1.0, 7.0, 1.0]
    assert tree.total == 9.0
    tree.update([1, 3], 0.0)  # a scalar value broadcasts
    assert tree.total == 7.0
    assert tree.find([0.0, 6.9]).tolist() == [2, 2]


def test_no_drift_after_many_updates() -> None:
    rng = np.random.default_rng(0)
    tree = SumTree(1000)
    for _ in range(300):
        idx = rng.integers(0, 1000, 512)
        tree.update(idx, rng.random(512) * 100)
    leaves = tree.leaves()
    assert tree.total == pytest.approx(float(leaves.sum()), rel=1e-12)


@pytest.mark.parametrize("capacity", [0, -1, 1.5, True, "8"])
def test_bad_capacity(capacity: object) -> None:
    with pytest.raises(ValueError, match="capacity"):
        SumTree(capacity)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("indices", "values", "match"),
    [
        ([4], [1.0], "index 4"),
        ([-1], [1.0], "index -1"),
        ([0], [-1.0], "value -1.0"),
        ([0], [np.nan], "value nan"),
        ([0, 1], [1.0, 2.0, 3.0], "entries"),
    ],
)
def test_bad_update(indices: list, values: list, match: str) -> None:
    tree = SumTree(4)
    with pytest.raises(ValueError, match=match):
        tree.update(indices, values)


def test_find_on_empty_tree() -> None:
    with pytest.raises(ValueError, match="total"):
        SumTree(4).find([0.0])
