"""LearnerLoop driven in process: prefetch across shards, priority updates, publication, refusals."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import itertools
import sys
import threading
import time
import types

import numpy as np
import pytest

from apex_pong.agents.build import make_learner
from apex_pong.apex.learner_loop import LearnerLoop
from apex_pong.apex.replay_actor import ReplayShard
from tests.apex.conftest import LocalLearnerTransport, WeightServer


def _fill(shard, n, seed=0):
    rng = np.random.default_rng(seed)
    shard.add(
        {
            "obs": rng.standard_normal((n, 6)).astype(np.float32),
            "next_obs": rng.standard_normal((n, 6)).astype(np.float32),
            "action": rng.integers(0, 3, n),
            "reward": rng.standard_normal(n).astype(np.float32),
            "discount": np.full(n, 0.97, np.float32),
            "priority": np.ones(n, np.float32),
        }
    )
    return shard


def _filled_shard(cfg, n, shard_id=0, seed=0):
    return _fill(ReplayShard(cfg, (6,), shard_id), n, seed)


def test_updates_send_priorities_and_publish(small_cfg):
    shards = [_filled_shard(small_cfg, 500, s, seed=s) for s in range(2)]
    server = WeightServer({}, version=-1)
    transport = LocalLearnerTransport(shards, server)
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), transport, 32, prefetch=2, publish_interval=5)
    loop.publish()
    loop.run(max_updates=40)
    assert loop.core.num_updates == 40
    assert transport.priority_updates == 40
    assert set(transport.requests) == {0, 1}  # round robin over both shards
    assert transport.published == [0, 5, 10, 15, 20, 25, 30, 35, 40]
    assert server.version == 40 and set(server.weights) == set(loop.core.get_weights())
    # Priorities really changed on the shards (all started at 1.0).
    for shard in shards:
        assert shard.replay.samples > 0
        assert shard.replay.tree.total != pytest.approx(500 * (1.0 + small_cfg.priority_eps) ** 0.6)
    stats = loop.stats()
    assert stats["num_updates"] == 40 and stats["updates_total"] == 40 and stats["weights_version"] == 40
    assert stats["step_seconds_total"] > 0 and stats["error"] is None
    assert loop.stats()["updates_total"] == 40  # cumulative: consumers compute deltas


def test_prioritized_sampling_concentrates_on_high_td(small_cfg):
    """After updates, the items with large |TD| are sampled far more often than uniform."""
    cfg = dataclasses.replace(small_cfg, priority_alpha=1.0)
    shard = _filled_shard(cfg, 1000)
    # 10 "surprising" transitions with a huge priority among 990 with a small one.
    ids = np.arange(1000)
    prios = np.full(1000, 0.01)
    prios[:10] = 10.0
    shard.update_priorities(ids, prios)
    hits = np.concatenate([shard.sample(64)["indices"] for _ in range(50)])
    share = np.mean(hits < 10)
    assert share > 0.8  # uniform would give 0.01


def test_refusing_shard_is_retried_without_spinning(small_cfg):
    empty = ReplayShard(small_cfg, (6,))
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([empty]), 32, prefetch=2)
    loop.run(timeout_s=0.3)
    assert loop.core.num_updates == 0
    # Paused between refusals (1 ms growing to 20 ms): tens of requests, not thousands.
    assert 2 <= loop.refused_samples < 200


def test_beta_progress_reaches_the_shard(small_cfg):
    shard = _filled_shard(small_cfg, 300)
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([shard]), 32)
    loop.beta_progress = 0.5
    loop.run(max_updates=2)
    assert shard.replay.beta == pytest.approx(small_cfg.priority_beta0 + 0.5 * (1 - small_cfg.priority_beta0))


def test_error_in_thread_is_reported(small_cfg):
    class Broken(LocalLearnerTransport):
        def sample(self, shard, batch_size, beta_progress, priorities=None):
            if priorities is not None:
                raise RuntimeError("shard went away")
            return super().sample(shard, batch_size, beta_progress)

    shard = _filled_shard(small_cfg, 300)
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), Broken([shard]), 32)
    thread = threading.Thread(target=loop.run_safely, daemon=True)
    thread.start()
    thread.join(10)
    assert not thread.is_alive()
    stats = loop.stats()
    assert stats["error"] == "RuntimeError: shard went away" and not stats["running"]


def test_priorities_ride_with_the_next_request_and_are_flushed_at_stop(small_cfg):
    shard = _filled_shard(small_cfg, 300)
    transport = LocalLearnerTransport([shard])
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), transport, 32, prefetch=2)
    loop.run(max_updates=10)
    # One sample call per update (plus the prefetched ones), each carrying the previous priorities.
    assert len(transport.requests) <= 10 + 2
    assert transport.priority_updates == 10  # nine rode along, the last one was flushed at the end
    assert not loop._due


def test_state_dict_is_consistent_while_running(small_cfg):
    shard = _filled_shard(small_cfg, 500)
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([shard]), 32)
    thread = threading.Thread(target=loop.run_safely, daemon=True)
    thread.start()
    try:
        for _ in range(5):
            state = loop.state_dict()
            assert state["num_updates"] >= 0 and "online" in state
    finally:
        loop.stop_event.set()
        thread.join(10)


@pytest.mark.parametrize(
    ("name", "kwargs"), [("prefetch", {"prefetch": 0}), ("batch_size", {"batch_size": 0})]
)
def test_bad_settings(small_cfg, name, kwargs):
    args = {"batch_size": 32, **kwargs}
    with pytest.raises(ValueError, match=f"{name}=0"):
        LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([]), **args)


def test_stats_counters_are_cumulative_and_never_count_twice(small_cfg):
    """stats() read from another thread while the loop learns: the per-call deltas of the
    cumulative counters add up to exactly the updates done (apex_learner_updates_total)."""
    shard = _filled_shard(small_cfg, 500)
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([shard]), 16)
    thread = threading.Thread(target=loop.run_safely, kwargs={}, daemon=True)
    seen_by: list[list[int]] = [[], [], []]  # each reader's own views, in order
    stop = threading.Event()

    def reader(seen: list[int]) -> None:
        while not stop.is_set():
            seen.append(loop.stats()["updates_total"])

    readers = [threading.Thread(target=reader, args=(seen,), daemon=True) for seen in seen_by]
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # threads switch often: a read between two writes would be seen
    thread.start()
    for r in readers:
        r.start()
    try:
        deadline = time.monotonic() + 60
        while loop.stats()["updates_total"] < 150 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        loop.stop_event.set()
        thread.join(10)
        stop.set()
        for r in readers:
            r.join(10)
        sys.setswitchinterval(switch)
    final = loop.stats()
    assert final["updates_total"] == loop.core.num_updates >= 150
    # Cumulative: what each reader saw never goes down, and a second read adds nothing.
    assert loop.stats()["updates_total"] == final["updates_total"]
    assert all(seen == sorted(seen) and seen for seen in seen_by)
    assert final["step_seconds_total"] > 0 and final["sample_waits_total"] == final["updates_total"]


def test_metrics_count_each_update_once_from_cumulative_stats(small_cfg):
    """Two consumers (as Ray's concurrent calls would be) feed one exporter from the cumulative
    totals: apex_learner_updates_total equals the updates done, never more."""
    from apex_pong.telemetry.metrics import Metrics

    shard = _filled_shard(small_cfg, 500)
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([shard]), 16)
    metrics = Metrics(run="r", algo="dqn", port=0)
    lock = threading.Lock()

    def consume() -> None:
        for _ in range(200):
            with lock:  # the runner reads stats one call at a time
                metrics.learner_updates_total(loop.stats()["updates_total"])

    worker = threading.Thread(target=loop.run, kwargs={"max_updates": 120}, daemon=True)
    consumers = [threading.Thread(target=consume, daemon=True) for _ in range(2)]
    worker.start()
    for c in consumers:
        c.start()
    worker.join(60)
    for c in consumers:
        c.join(60)
    metrics.learner_updates_total(loop.stats()["updates_total"])
    value = metrics.registry.get_sample_value("apex_learner_updates_total", {"run": "r", "algo": "dqn"})
    assert value == loop.core.num_updates == 120


def test_a_shard_that_refused_once_is_asked_again(small_cfg):
    """Shards are asked in strict turns: after shard 1 refused (it was empty), a learner that
    preferred shards with due priorities sent both requests in flight to shard 0 for ever, and
    shard 1's actor, throttled until the learner sampled its shard, waited with it."""
    import dataclasses

    cfg = dataclasses.replace(small_cfg, samples_per_insert=0.0)
    full, late = _filled_shard(cfg, 500, 0), ReplayShard(cfg, (6,), 1)
    refill = _filled_shard(cfg, 500, 1, seed=1)

    class FillsLater(LocalLearnerTransport):
        def sample(self, shard, batch_size, beta_progress, priorities=None):
            if len(self.requests) == 10:  # shard 1 has refused by now; then its actor adds
                late.replay, late.limiter = refill.replay, refill.limiter
            return super().sample(shard, batch_size, beta_progress, priorities)

    transport = FillsLater([full, late])
    loop = LearnerLoop(make_learner(cfg, (6,), 3), transport, 32, prefetch=2)
    loop.run(max_updates=60)
    assert late.refused_samples >= 1
    asked = transport.requests[10:]
    assert asked.count(1) >= 10 and late.replay.samples > 0, asked


def test_several_batches_per_request_share_one_call_and_send_every_priority(small_cfg):
    """batches_per_request=4: a quarter of the requests for the same updates, no priority update
    of its own (they ride with the next request, concatenated), and none lost at the end."""
    shards = [_filled_shard(small_cfg, 500)]
    transport = LocalLearnerTransport(shards)
    loop = LearnerLoop(
        make_learner(small_cfg, (6,), 3),
        transport,
        32,
        prefetch=2,
        publish_interval=1000,
        batches_per_request=4,
    )
    loop.run(max_updates=40)
    assert loop.core.num_updates == 40
    assert len(transport.requests) <= 40 // 4 + 2  # + the requests still in flight at the end
    assert transport.priorities_sent == 40 * 32  # every learned batch's priorities went back
    assert transport.separate_priority_updates <= 1  # only the final flush
    assert shards[0].replay.tree.total != pytest.approx(500 * (1.0 + small_cfg.priority_eps) ** 0.6)
    assert loop.stats()["updates_total"] == 40


def test_batches_per_request_is_validated(small_cfg):
    with pytest.raises(ValueError, match="batches_per_request=0 is out of range"):
        LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([]), 32, batches_per_request=0)


def test_the_wait_for_the_replay_to_fill_is_reported_apart(small_cfg):
    """busy_fraction counts from the loop's start; the time before the first batch (the replay
    filling up to learning_starts) is reported as fill_seconds, and busy_fraction_after_fill
    counts only the time after it."""
    shard = ReplayShard(small_cfg, (6,))
    loop = LearnerLoop(make_learner(small_cfg, (6,), 3), LocalLearnerTransport([shard]), 32, prefetch=2)
    loop.run(timeout_s=0.4)  # nothing to sample yet
    before = loop.stats()
    assert before["fill_seconds"] >= 0.4 and before["busy_fraction_after_fill"] == 0.0
    _fill(shard, 500)
    loop.run(max_updates=30)
    after = loop.stats()
    assert loop.core.num_updates == 30
    assert 0.4 <= after["fill_seconds"] < before["fill_seconds"] + 5
    assert after["busy_fraction_after_fill"] > after["busy_fraction"] > 0
    assert loop.stats()["fill_seconds"] == after["fill_seconds"]  # fixed once the first batch came


class _RecordingMethod:
    def __init__(self, calls):
        self.calls = calls

    def remote(self, *args):
        self.calls.append(args)
        fut = concurrent.futures.Future()
        fut.set_result(None)
        return types.SimpleNamespace(future=lambda: fut)


def test_ray_transport_sends_riding_priorities_as_one_bytes_object():
    """Ray pickles each array argument with out-of-band buffers (about 0.2 ms more a call than
    bytes, measured here): the priorities riding on a sample request travel packed."""
    from apex_pong.apex.learner_transport import RayLearnerTransport
    from apex_pong.replay.wire import unpack_priorities

    calls: list[tuple] = []
    handle = types.SimpleNamespace(sample=_RecordingMethod(calls))
    transport = RayLearnerTransport([handle])
    ids = np.array([5, 9, 11], dtype=np.int64)
    prios = np.array([0.5, 2.0, 0.25], dtype=np.float32)
    transport.sample(0, 64, 0.3, (ids, prios), batches=8)
    transport.sample(0, 64, 0.3, None, batches=8)
    (b, beta, packed, rest, k), first_without = calls[0], calls[1]
    assert (b, beta, rest, k) == (64, 0.3, None, 8)
    assert isinstance(packed, bytes)
    got_ids, got_prios = unpack_priorities(packed)
    np.testing.assert_array_equal(got_ids, ids)
    np.testing.assert_array_equal(got_prios, prios)
    assert first_without == (64, 0.3, None, None, 8)


def test_weights_are_published_when_asked_for_not_in_the_loop(small_cfg):
    """``publish_in_loop=False`` (the Ape-X learner): the learner thread never publishes; whoever
    asks for weights (an actor's pull, in its own thread) publishes them if the published ones are
    ``publish_interval`` or more updates old. A weights snapshot and its ``ray.put`` (about 1-2 ms
    for the noisy state MLP here) leave the learner thread, and nothing is published that nobody
    pulls."""
    transport = LocalLearnerTransport([_filled_shard(small_cfg, 500)])
    loop = LearnerLoop(
        make_learner(small_cfg, (6,), 3), transport, 32, prefetch=2, publish_interval=5, publish_in_loop=False
    )
    loop.publish()
    loop.run(max_updates=23)
    assert transport.published == [0]
    assert loop.publish_if_due() == 23 and transport.published == [0, 23]
    assert loop.publish_if_due() == 23 and transport.published == [0, 23]
    loop.run(max_updates=4)  # 27: fewer than 5 newer than the published 23
    assert loop.publish_if_due() == 23 and transport.published == [0, 23]
    loop.run(max_updates=1)
    assert loop.publish_if_due() == 28 and loop.stats()["weights_version"] == 28


def test_weights_asked_for_from_many_threads_while_learning_are_published_in_order(small_cfg):
    transport = LocalLearnerTransport([_filled_shard(small_cfg, 500)])
    loop = LearnerLoop(
        make_learner(small_cfg, (6,), 3), transport, 32, prefetch=2, publish_interval=3, publish_in_loop=False
    )
    loop.publish()
    learner = threading.Thread(target=loop.run, kwargs={"max_updates": 150})
    learner.start()
    seen: list[int] = []

    def pull() -> None:
        while learner.is_alive():
            seen.append(loop.publish_if_due())
            time.sleep(0.001)

    pullers = [threading.Thread(target=pull) for _ in range(4)]
    for t in pullers:
        t.start()
    learner.join()
    for t in pullers:
        t.join()
    versions = transport.published
    assert len(versions) > 3 and versions[0] == 0
    assert all(b - a >= 3 for a, b in itertools.pairwise(versions))  # increasing, never too often
    assert set(seen) <= set(versions)


def test_the_apex_learner_publishes_on_a_pull(small_cfg, monkeypatch):
    """ApexLearner.get_weights: an actor's pull publishes due weights (Ray's put replaced here)."""
    import torch

    from apex_pong.apex.learner import ApexLearner
    from apex_pong.apex.learner_transport import RayLearnerTransport

    def put(self, version, weights):
        self.published = (int(version), dict(weights))

    monkeypatch.setattr(RayLearnerTransport, "publish", put)
    threads = torch.get_num_threads()
    try:
        learner = ApexLearner(dataclasses.asdict(small_cfg), (6,), 3, shards=[object()])
    finally:
        torch.set_num_threads(threads)  # the actor sets its own process's threads
    assert learner.loop.publish_in_loop is False
    assert learner.get_weights(-1)[0] == 0 and learner.get_weights(0) is None
    shard = _filled_shard(small_cfg, 500)
    n = small_cfg.weights_publish_interval
    for _ in range(n - 1):
        learner.core.update(shard.sample(32))
    assert learner.get_weights(0) is None  # not due yet: nothing newer than version 0
    learner.core.update(shard.sample(32))
    version, weights, newest = learner.get_weights(0)
    assert version == newest == n
    assert set(weights) == set(learner.core.get_weights())
    assert learner.stats()["weights_version"] == n
