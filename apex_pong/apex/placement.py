"""Placement: which CPUs and GPUs each part of a run gets, on a local Ray or a cluster.

The learner's node, GPU and torch threads (:func:`learner_node`, :func:`learner_gpus`,
:func:`learner_threads`), each actor's CPU share such that every actor fits a node
(:func:`actor_share`), and CPU pinning on a local Ray: actors and shards stay off the cores kept
for the learner.

This module owns :func:`cpu_plan` (which CPUs the learner keeps, which the rest of the run may
use), :func:`pin_this_process` (apply a CPU set to every thread of the calling process, Linux)
and :func:`lower_this_thread_priority` (nice one thread, Linux). The CPUs a process may use and
its threads are psutil's figures (``Process().cpu_affinity()``, ``Process().threads()``).

Why: Ray's CPU resources are bookkeeping, not isolation. On a small machine (2 cores here) an
unthrottled actor, its replay shard and the learner are three busy processes on two cores, and
the kernel shares them out evenly: the learner, the part every other part waits for, ran at 0.60x
of its solo speed beside one actor. With ``pin_cpus = "auto"`` (the default) a local run keeps
the last ``learner_threads`` CPUs for the learner: actors and replay shards are pinned to the
others. The learner itself is not pinned: it may still use an idle moment on the other cores
(pinning it too was tried: the same updates/s beside an actor, 10% fewer alone, because its Ray
threads then share its one core). The rate limiter keeps the actors at the learner's pace in
training anyway. Nothing is pinned when joining a cluster (``ray_address``: the nodes are not
ours to partition), with fewer than two usable CPUs, off Linux, or with ``pin_cpus = "off"``.
"""

from __future__ import annotations

import math
import os
import sys
import threading
from collections.abc import Iterable
from typing import Any

from apex_pong.config import PIN_MODES

__all__ = [
    "MIN_ACTOR_CPUS",
    "PIN_MODES",
    "actor_share",
    "cpu_plan",
    "learner_gpus",
    "learner_node",
    "learner_threads",
    "lower_this_thread_priority",
    "pin_this_process",
    "process_placement",
    "usable_cpus",
]


def usable_cpus() -> list[int]:
    """The CPUs this process may run on (all of them where the OS cannot say, as on macOS)."""
    import psutil

    try:
        return sorted(psutil.Process().cpu_affinity())
    except (AttributeError, psutil.Error):  # no affinity on this platform
        return list(range(os.cpu_count() or 1))


def cpu_plan(
    mode: str,
    learner_threads: int = 1,
    local: bool = True,
    cpus: Iterable[int] | None = None,
) -> dict[str, list[int]] | None:
    """``{"learner_reserved": [...], "others": [...]}`` (CPU numbers), or None: leave it to the OS.

    The last ``learner_threads`` usable CPUs (at most all but one) are kept for the learner;
    actors, replay shards and anything else of the run are pinned to the rest.
    """
    if mode not in PIN_MODES:
        raise ValueError(f"pin_cpus={mode!r} is invalid; allowed: {', '.join(PIN_MODES)}")
    if isinstance(learner_threads, bool) or not isinstance(learner_threads, int) or learner_threads < 1:
        raise ValueError(f"learner_threads={learner_threads!r} is out of range; allowed: an integer >= 1")
    available = sorted(set(usable_cpus() if cpus is None else cpus))
    if mode == "off" or not local or len(available) < 2 or not hasattr(os, "sched_setaffinity"):
        return None
    take = min(learner_threads, len(available) - 1)
    return {"learner_reserved": available[-take:], "others": available[:-take]}


def pin_this_process(cpus: Iterable[int] | None) -> bool:
    """Restrict every thread of this process (and the threads it starts later) to ``cpus``.

    ``os.sched_setaffinity(0, ...)`` moves only the calling thread; a Ray worker already runs
    several (gRPC, the core worker's io loop), so each of the process's threads (psutil's
    ``Process().threads()``) is moved.
    Returns False (and changes nothing) for None, an empty set, or a platform without affinity.
    """
    if cpus is None or not hasattr(os, "sched_setaffinity"):
        return False
    wanted = {int(c) for c in cpus}
    if not wanted:
        return False
    import psutil

    try:
        tids = [thread.id for thread in psutil.Process().threads()]
    except psutil.Error:
        tids = [0]
    moved = False
    for tid in tids:
        try:
            os.sched_setaffinity(tid, wanted)
            moved = True
        except (ProcessLookupError, PermissionError):  # a thread that just ended, or not ours
            continue
        except OSError:  # CPUs this machine does not have: leave the process as it is
            return False
    return moved


def lower_this_thread_priority(nice: int) -> None:
    """Raise the calling thread's niceness by ``nice`` (at most 19). Linux only, where niceness
    is per thread; a no-op elsewhere, where it would lower the whole process."""
    if not sys.platform.startswith("linux") or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:
        pass


def process_placement() -> dict[str, object]:
    """This process's pid and the CPUs it may run on (what a ``placement()`` actor call returns)."""
    return {"pid": os.getpid(), "cpus": usable_cpus()}


# The smallest CPU share an actor is given (below it, Ray's bookkeeping places ~100 per core).
MIN_ACTOR_CPUS = 0.01


def actor_share(free_cpus: list[float], num_actors: int, fixed: float | None = None) -> float:
    """The CPU share of each actor such that every actor fits on one node.

    ``free_cpus``: the CPUs each alive node can give actors (the learner's already taken off its
    node). A share computed from the cluster's total (3 free CPUs / 4 actors = 0.75) may fit no
    node for the last actor (two nodes of 1.5 free hold two each at 0.75, but one of 2 and one
    of 1 hold only three); here it is the largest share s <= 1 with
    ``sum(floor(free_i / s)) >= num_actors``. ``fixed`` (``actor_cpus``) is checked instead.
    ValueError when no share can place every actor."""
    if num_actors < 1:
        raise ValueError(f"num_actors={num_actors!r} is out of range; allowed: an integer >= 1")
    free = [max(0.0, float(c)) for c in free_cpus]

    def fits(share: float) -> int:
        return sum(math.floor(c / share + 1e-9) for c in free)

    if fixed:
        if fits(fixed) < num_actors:
            raise ValueError(
                f"actor_cpus={fixed:g} places only {fits(fixed)} of num_actors={num_actors} actors on the "
                f"cluster's nodes (free CPUs per node: {', '.join(f'{c:g}' for c in free)}); allowed: a "
                "share every actor fits in, fewer actors, or more nodes"
            )
        return float(fixed)
    # The best share is free_i / k for some node i and count k: try those, largest first.
    shares = {min(1.0, c / k) for c in free if c > 0 for k in range(1, num_actors + 1)}
    candidates = sorted(shares, reverse=True)
    for share in candidates:
        share = math.floor(share * 1e4) / 1e4
        if share >= MIN_ACTOR_CPUS and fits(share) >= num_actors:
            return share
    raise ValueError(
        f"num_actors={num_actors} cannot be placed: the cluster's nodes have "
        f"{', '.join(f'{c:g}' for c in free) or 'no'} free CPUs (after the learner's); allowed: at most "
        f"{fits(MIN_ACTOR_CPUS)} actors at the smallest share of {MIN_ACTOR_CPUS} CPU, or more nodes"
    )


# ---------------------------------------------------------------------- the learner's node
def learner_node(node_id: str) -> dict[str, Any]:
    """The Ray node ``node_id`` as ``{"id", "address", "cpus", "gpus"}`` (its logical CPUs and
    the GPUs Ray counts on it)."""
    import ray

    for node in ray.nodes():
        if node["NodeID"] == node_id:
            resources = node.get("Resources", {})
            return {
                "id": node_id,
                "address": node["NodeManagerAddress"],
                "cpus": float(resources.get("CPU", 0.0)),
                "gpus": float(resources.get("GPU", 0.0)),
            }
    return {"id": node_id, "address": None, "cpus": 0.0, "gpus": 0.0}


def learner_gpus(device: str, node_gpus: float, free_gpus: float | None = None) -> float:
    """The GPUs the learner actor asks Ray for: one when ``device`` may use CUDA (``auto``,
    ``cuda``, ``cuda:N``) and its node has one, else none; never more than ``free_gpus`` (what
    Ray has not given to others, ``ray.available_resources()``), so that a second run on a
    cluster whose GPU another learner holds still starts (its learner then asks for none).

    Ray gives a GPU only to an actor that asks for it: then it sets that process's
    ``CUDA_VISIBLE_DEVICES`` to the GPU it chose and counts it as taken. An actor that asks for
    none sees, uncounted, whatever the node's environment shows (Ray 2.61), or no GPU at all
    (earlier releases that this project's range admits set its ``CUDA_VISIBLE_DEVICES`` empty),
    so ``--device auto`` could train on the CPU beside an idle GPU. A node with a fraction of a
    GPU (a declared resource) gives the learner that fraction.

    Raises ValueError for ``cuda`` when Ray counts no GPU on the learner's node.
    """
    device = str(device)
    if device == "cpu":
        return 0.0
    gpus = min(1.0, max(0.0, float(node_gpus)))
    if device.startswith("cuda") and gpus <= 0:
        raise ValueError(
            f"device={device!r} is invalid for this run: Ray counts no GPU on the learner's node "
            "(the driver's); allowed: auto, cpu, or cuda on a node whose Ray has a GPU"
        )
    if free_gpus is not None:
        gpus = min(gpus, max(0.0, float(free_gpus)))
    return gpus


def learner_threads(
    torch_threads: int, node_cpus: float, num_actors: int, actor_cpus: float, obs: str = "state"
) -> int:
    """Torch threads of the learner: ``torch_threads`` when set; else, for state observations,
    its node's CPUs less those the actors can take on that node (at least 1), and for pixels all
    of its node's CPUs.

    State: the actors' share is at most ``num_actors * actor_cpus`` and at most what is left on
    the node after the learner's one CPU; on a one-node Ray with one CPU per core this is the
    machine's cores minus the actors, on a cluster whose actors run elsewhere it is the node.
    The small MLP's update gains little from a second thread, and a thread that has to share its
    core with a busy actor slows every step of the others.

    Pixels: the CNN update is the run's bottleneck and the actors wait for it most of the time
    (throttled 72% of a two-actor run on 2 cores), so the learner's threads share the actors'
    cores too. Measured on a 2-core VM (``benchmarks/README.md``): 103-104 env steps/s with two
    threads against 79-89 with one, 44 ms an update against 53-59 ms.
    """
    if torch_threads:
        return int(torch_threads)
    cpus = int(node_cpus)
    if obs == "pixels":
        return max(1, cpus)
    actors_here = min(max(0.0, node_cpus - 1.0), num_actors * actor_cpus)
    return max(1, int(cpus - actors_here))
