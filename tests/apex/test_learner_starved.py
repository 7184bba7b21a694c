"""A learner starved for a long time (actors slow to fill replay) keeps waiting, never fails.

Its pause between refused samples doubled with each refusal in a row as ``idle_s[0] * 2 ** n``;
after about 1,050 refusals the power of two no longer fit a float (``OverflowError: int too
large to convert to float``) and the learner thread died, ending the run.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time

from apex_pong.apex.learner_loop import LearnerLoop
from apex_pong.training.sequential import make_learner

REFUSALS = 2_500


class RefusingTransport:
    """Every sample request is refused (``None``, as an empty or throttled shard answers)."""

    def __init__(self, num_shards: int, stop: threading.Event, refusals: int) -> None:
        self.num_shards = num_shards
        self.stop = stop
        self.refusals = refusals
        self.requests = 0

    def sample(self, shard, batch_size, beta_progress, priorities=None, batches=None):
        self.requests += 1
        if self.requests >= self.refusals:
            self.stop.set()
        fut: concurrent.futures.Future = concurrent.futures.Future()
        fut.set_result(None)
        return fut

    def update_priorities(self, shard, indices, priorities):
        raise AssertionError("nothing was learned, so no priorities are due")

    def publish(self, version, weights):
        pass


def test_thousands_of_refusals_in_a_row_only_pause(small_cfg):
    core = make_learner(small_cfg, (6,), 3)
    for prefetch, batches in ((2, 1), (3, 8)):
        loop = LearnerLoop(
            core, None, 32, prefetch=prefetch, idle_s=(1e-7, 1e-6), batches_per_request=batches
        )
        loop.transport = RefusingTransport(2, loop.stop_event, REFUSALS)
        t0 = time.perf_counter()
        loop.run(timeout_s=60)
        assert loop.refused_samples >= REFUSALS - prefetch
        assert loop._refusals_in_a_row > 2_000
        assert core.num_updates == 0
        assert time.perf_counter() - t0 < 30  # paused at most idle_s[1] each time


def test_the_pause_grows_to_its_bound_and_stays_there(small_cfg):
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), None, 32, prefetch=2, idle_s=(0.001, 0.02))
    pauses = [loop._refusal_pause(n) for n in (0, 1, 2, 3, 5, 10, 1_100, 10**6, 10**12)]
    assert pauses[:4] == [0.0, 0.0, 0.001, 0.002]
    assert pauses[4:] == [0.008, 0.02, 0.02, 0.02, 0.02]
