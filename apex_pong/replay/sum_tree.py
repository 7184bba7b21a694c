"""A vectorized sum tree: the sampling distribution of prioritized replay (Schaul et al. 2016).

This module owns the tree only; it knows nothing about transitions. Leaves hold non-negative
values (the buffer stores ``(|p| + eps) ** alpha`` there); every inner node holds the sum of its
two children, so the root is the total and a prefix sum finds its leaf in ``log2`` steps.

Layout: an implicit binary heap in one float64 array. Node 1 is the root, node ``i`` has children
``2i`` and ``2i + 1``, and leaf ``j`` lives at node ``P + j`` where ``P`` is ``capacity`` rounded up
to a power of two. The ``P - capacity`` padding leaves stay 0 and can never be found.

Differences from the usual per-item implementations (Dopamine's ``SumTree``, OpenAI baselines'
``SegmentTree``): ``update`` and ``find`` take whole batches and walk the tree one level at a time
for all of them together, so a batch of 512 costs ``log2(P)`` numpy operations, not 512 Python
loops. Inner nodes are recomputed from their children (not adjusted by deltas), so rounding
errors do not accumulate over millions of updates.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["SumTree"]


class SumTree:
    """Sums of ``capacity`` non-negative leaves with batched update and prefix-sum search.

    >>> tree = SumTree(4)
    >>> tree.update([0, 1, 2, 3], [1.0, 2.0, 3.0, 4.0])
    >>> tree.total
    10.0
    >>> tree.find([0.0, 0.99, 1.0, 9.99]).tolist()
    [0, 0, 1, 3]
    """

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"capacity={capacity!r} is invalid; allowed: an integer >= 1")
        self.capacity = int(capacity)
        # Depth 0 for a single leaf: the root is then the leaf itself.
        self.depth = int(self.capacity - 1).bit_length()
        self._first_leaf = 1 << self.depth
        self._nodes = np.zeros(2 * self._first_leaf, dtype=np.float64)

    # ----------------------------------------------------------------------------------------
    @property
    def total(self) -> float:
        """The sum of all leaves."""
        return float(self._nodes[1])

    @property
    def nbytes(self) -> int:
        return int(self._nodes.nbytes)

    def leaves(self) -> np.ndarray:
        """A read-only view of the ``capacity`` leaf values."""
        view = self._nodes[self._first_leaf : self._first_leaf + self.capacity]
        view.flags.writeable = False
        return view

    def get(self, indices: npt.ArrayLike) -> np.ndarray:
        """Leaf values at ``indices`` (float64)."""
        idx = self._check_indices(indices)
        return self._nodes[self._first_leaf + idx]

    def update(self, indices: npt.ArrayLike, values: npt.ArrayLike) -> None:
        """Set leaves ``indices`` to ``values``; where an index repeats, its last value wins."""
        idx = self._check_indices(indices)
        vals = np.asarray(values, dtype=np.float64).reshape(-1)
        if vals.shape[0] == 1 and idx.shape[0] != 1:
            vals = np.broadcast_to(vals, idx.shape)
        if vals.shape != idx.shape:
            raise ValueError(f"values has {vals.shape[0]} entries for {idx.shape[0]} indices; allowed: equal")
        if idx.size == 0:
            return
        if not np.all(np.isfinite(vals)) or np.any(vals < 0.0):
            bad = float(vals[~np.isfinite(vals) | (vals < 0.0)][0])
            raise ValueError(f"value {bad!r} is invalid; allowed: finite and >= 0")
        if idx.size > 1:
            # numpy gives no order guarantee for repeated fancy-index writes: keep the last one.
            rev_unique, rev_first = np.unique(idx[::-1], return_index=True)
            if rev_unique.size != idx.size:
                keep = idx.size - 1 - rev_first
                idx, vals = idx[keep], vals[keep]
        nodes = self._nodes
        node = idx + self._first_leaf
        nodes[node] = vals
        for _ in range(self.depth):
            node >>= 1
            # Repeated parents get the same value twice: harmless.
            nodes[node] = nodes[2 * node] + nodes[2 * node + 1]

    def set_leaves(self, values: npt.ArrayLike) -> None:
        """Replace every leaf: the first ``len(values)`` get ``values``, the others 0 (a snapshot's
        restore). Inner nodes are rebuilt level by level from their children, exactly as
        :meth:`update` computes them, so the tree equals the one the leaves were read from."""
        vals = np.asarray(values, dtype=np.float64).reshape(-1)
        if vals.size > self.capacity:
            raise ValueError(f"values has {vals.size} entries; allowed: at most {self.capacity}")
        if not np.all(np.isfinite(vals)) or np.any(vals < 0.0):
            raise ValueError("values hold a negative or non-finite value; allowed: finite and >= 0")
        nodes = self._nodes
        first = self._first_leaf
        nodes[first : first + vals.size] = vals
        nodes[first + vals.size :] = 0.0
        for level in range(self.depth - 1, -1, -1):
            lo, hi = 1 << level, 2 << level
            np.add(nodes[2 * lo : 2 * hi : 2], nodes[2 * lo + 1 : 2 * hi : 2], out=nodes[lo:hi])

    def find(self, prefix_sums: npt.ArrayLike) -> np.ndarray:
        """For each prefix sum ``s``, the leaf ``j`` with ``sum(leaves[:j]) <= s < sum(leaves[:j + 1])``.

        ``s`` is clipped into ``[0, total]``; the search never ends on a zero leaf while the total
        is positive (at a node whose right subtree is empty it goes left even if rounding made
        ``s`` reach the left sum), so ``s == total`` gives the last positive leaf.
        Returns int64 leaf indices. Raises ``ValueError`` when the tree is empty (total 0).
        """
        s = np.array(prefix_sums, dtype=np.float64).reshape(-1)
        nodes = self._nodes
        if nodes[1] <= 0.0:
            raise ValueError("cannot search a sum tree whose total is 0; allowed: total > 0")
        if not np.all(np.isfinite(s)):
            raise ValueError("prefix_sums hold a non-finite value; allowed: finite numbers")
        np.clip(s, 0.0, nodes[1], out=s)
        node = np.ones(s.shape, dtype=np.int64)
        for _ in range(self.depth):
            node <<= 1
            left = nodes[node]
            go_right = (s >= left) & (nodes[node + 1] > 0.0)
            s -= np.where(go_right, left, 0.0)
            node += go_right
        return node - self._first_leaf

    # ----------------------------------------------------------------------------------------
    def _check_indices(self, indices: npt.ArrayLike) -> np.ndarray:
        idx = np.array(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            bad = idx[(idx < 0) | (idx >= self.capacity)][0]
            raise ValueError(f"index {int(bad)} is invalid; allowed: 0 <= index < {self.capacity}")
        return idx

    def __len__(self) -> int:
        return self.capacity

    def __repr__(self) -> str:
        return f"SumTree(capacity={self.capacity}, total={self.total:.6g})"
