"""The memory estimate of a run against real allocations, and the check against what the
machine (or its cgroup) has, with psutil's figure stood in for and the reader of the cgroup files
pointed at files made here."""

from __future__ import annotations

import math
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from apex_pong.config import TrainConfig
from apex_pong.replay import NStepAdder, make_replay
from apex_pong.run import resources
from apex_pong.run.resources import check_memory, estimate_memory

GiB = 1 << 30


def _real_replay(cfg: TrainConfig, capacity: int, producers: int = 1):
    """The replay a run of ``cfg`` allocates (one shard of ``capacity``), fed by ``producers``
    n-step adders so that a pixel replay holds their frame tables too."""
    shape = (6,) if cfg.obs == "state" else (cfg.frame_stack, 84, 84)
    replay = make_replay(
        cfg.obs, capacity, shape, prioritized=cfg.prioritized, frame_stack=cfg.frame_stack, seed=0
    )
    rng = np.random.default_rng(0)
    for stream in range(producers):
        adder = NStepAdder(2, cfg.n_step, cfg.gamma, cfg.obs, cfg.frame_stack, stream_id=stream)
        obs = (
            rng.standard_normal((2, 6)).astype(np.float32)
            if cfg.obs == "state"
            else rng.integers(0, 255, (2, *shape), dtype=np.uint8)
        )
        adder.reset(obs)
        for _ in range(cfg.n_step + 1):
            batch = adder.add(np.zeros(2, np.int64), np.ones(2), np.zeros(2, bool), np.zeros(2, bool), obs)
            if batch is not None:
                replay.add(batch)
    return replay


@pytest.mark.parametrize("obs", ["state", "pixels"])
@pytest.mark.parametrize("prioritized", [True, False])
@pytest.mark.parametrize("capacity", [3_000, 20_000])
def test_the_replay_estimate_matches_what_make_replay_allocates(obs, prioritized, capacity):
    cfg = TrainConfig(obs=obs, prioritized=prioritized, replay_capacity=capacity)
    real = _real_replay(cfg, capacity).nbytes
    estimate = estimate_memory(cfg)["replay"]
    assert abs(estimate - real) <= 0.1 * real, (estimate, real)


@pytest.mark.parametrize("frame_stack", [1, 4])
def test_the_estimate_of_positions_counts_the_stacked_vector(frame_stack):
    """state-positions: float32 vectors of 4 positions per stacked frame (not pixel frames)."""
    cfg = TrainConfig(obs="state-positions", frame_stack=frame_stack, replay_capacity=20_000)
    dim = 4 * frame_stack
    real = make_replay("state", 20_000, (dim,), prioritized=True, seed=0).nbytes
    estimate = estimate_memory(cfg)
    assert abs(estimate["replay"] - real) <= 0.1 * real, (estimate["replay"], real)
    assert estimate["total"] < estimate_memory(TrainConfig(obs="pixels", frame_stack=frame_stack))["total"]


def test_each_shard_holds_its_share_and_the_frame_tables_of_every_actor():
    cfg = TrainConfig(obs="pixels", num_actors=3, replay_shards=2, replay_capacity=9_001, envs=2)
    shard = _real_replay(cfg, math.ceil(9_001 / 2), producers=3).nbytes
    estimate = estimate_memory(cfg)["replay"]
    assert abs(estimate - 2 * shard) <= 0.1 * 2 * shard, (estimate, 2 * shard)


def test_the_estimate_counts_a_full_buffer_not_the_pages_touched_so_far():
    """numpy's zeros are committed by the OS page by page as they are written: a new replay's
    resident memory is far below its arrays' size, which a full one uses."""
    cfg = TrainConfig(obs="pixels", replay_capacity=100_000)
    est = estimate_memory(cfg)
    frames = (100_000 + 100_000 // 4 + 1024) * 84 * 84
    assert est["replay"] >= frames  # every frame of the ring, written or not
    assert 0.85e9 < est["replay"] < 1.0e9  # pixel_storage.py: "about 0.9 GB" for 100,000 with 4 frames


def test_adders_envs_and_processes_scale_with_the_actors():
    one = estimate_memory(TrainConfig(obs="pixels", num_actors=1, envs=8))
    four = estimate_memory(TrainConfig(obs="pixels", num_actors=4, envs=8))
    seq = estimate_memory(TrainConfig(obs="pixels", num_actors=0, envs=8))
    assert four["adders"] == 4 * one["adders"] and four["envs"] == 4 * one["envs"]
    assert one["adders"] == seq["adders"] and one["adders"] >= 8 * (4 + 3) * 84 * 84
    # the learner, one replay shard, the actors
    assert (seq["processes"], one["processes"], four["processes"]) == (1, 3, 6)
    assert four["total"] == sum(four[k] for k in resources.PARTS)
    assert four["total"] > one["total"] > 0


def test_available_memory_is_memavailable_or_the_cgroup_limit_left_whichever_is_lower(tmp_path, monkeypatch):
    monkeypatch.setattr(resources.psutil, "virtual_memory", lambda: SimpleNamespace(available=8 * GiB))
    monkeypatch.setattr(resources, "CGROUP_ROOT", tmp_path / "cgroup")
    monkeypatch.setattr(resources, "PROC_SELF_CGROUP", tmp_path / "self_cgroup")
    machine = (
        "MemAvailable in /proc/meminfo" if sys.platform.startswith("linux") else "psutil.virtual_memory()"
    )
    assert resources.available_memory() == (8 * GiB, machine)
    v2 = tmp_path / "cgroup"
    v2.mkdir()
    (v2 / "memory.max").write_text("max\n")
    assert resources.available_memory()[0] == 8 * GiB  # no limit set
    (v2 / "memory.max").write_text(f"{3 * GiB}\n")
    (v2 / "memory.current").write_text(f"{1 * GiB}\n")
    (v2 / "memory.stat").write_text(f"anon 1\ninactive_file {GiB // 2}\n")
    avail, source = resources.available_memory()
    assert avail == 3 * GiB - GiB + GiB // 2 and "memory.max" in source
    # cgroup v1, under the process's own cgroup path
    (tmp_path / "self_cgroup").write_text("12:memory:/job/7\n0::/\n")
    v1 = tmp_path / "cgroup" / "memory" / "job" / "7"
    v1.mkdir(parents=True)
    (v1 / "memory.limit_in_bytes").write_text(f"{2 * GiB}\n")
    (v1 / "memory.usage_in_bytes").write_text(f"{GiB}\n")
    (v1 / "memory.stat").write_text("total_inactive_file 0\n")
    assert resources.available_memory() == (GiB, f"memory.limit_in_bytes of cgroup {str(v1)!r}")


def test_check_memory_names_what_the_run_needs_and_what_the_machine_has(monkeypatch):
    cfg = TrainConfig(obs="pixels", replay_capacity=100_000)
    need = estimate_memory(cfg)["total"]
    monkeypatch.setattr(resources, "available_memory", lambda: (need + 1, "test"))
    check_memory(cfg)  # fits
    monkeypatch.setattr(resources, "available_memory", lambda: (need // 2, "test"))
    with pytest.raises(ValueError) as info:
        check_memory(cfg)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith("replay_capacity=100000 is out of range on this machine")
    assert f"{need / GiB:.1f} GiB" in text and f"{need / 2 / GiB:.1f} GiB available (test)" in text
    allowed = int(text.split("allowed: replay_capacity <= ")[1].split()[0].replace(",", ""))
    fits = TrainConfig(obs="pixels", replay_capacity=allowed)
    assert (
        estimate_memory(fits)["total"]
        <= need // 2
        < estimate_memory(TrainConfig(obs="pixels", replay_capacity=int(allowed * 1.05)))["total"]
    )
    # Two at once (an experiment's parallel runs) need twice as much.
    monkeypatch.setattr(resources, "available_memory", lambda: (need + need // 2, "test"))
    check_memory(cfg)
    with pytest.raises(ValueError, match="2 runs at once"):
        check_memory(cfg, runs=2)


def test_nothing_is_refused_where_the_memory_is_unknown_or_on_a_joined_cluster(monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: (None, "unknown"))
    check_memory(TrainConfig(obs="pixels", replay_capacity=10**9))
    monkeypatch.setattr(resources, "available_memory", lambda: (1, "test"))
    check_memory(TrainConfig(obs="pixels", num_actors=2, ray_address="10.0.0.1:6379"))


def test_estimate_reads_only_the_settings(monkeypatch):
    """A run's checks call it before anything starts: no replay is built, no file is read."""
    monkeypatch.setattr(resources, "available_memory", lambda: pytest.fail("estimate read the machine"))
    est = estimate_memory(TrainConfig(obs="pixels", replay_capacity=10**8))
    assert est["replay"] > 10**8 * 84 * 84
