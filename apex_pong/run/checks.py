"""What the machine must have for a run: its device, its CPUs for the actors, its memory.

Each check raises ValueError naming the value and what this machine allows (or warns on stderr
where the run can go on, slower). They read the machine only: nothing is written or started.
"""

from __future__ import annotations

import os
import sys

from apex_pong.config import TrainConfig

__all__ = ["GPU_DEVICE_NODES", "MAX_ACTORS_PER_CPU", "check_actors", "check_device", "check_memory",
           "check_precision", "may_use_gpu"]  # fmt: skip

# Local Ray: beyond this many actors per CPU they starve one another and the learner (each actor
# is a process of its own with torch imported; seen here: 50 actors on 2 cores, 40 never stepped).
MAX_ACTORS_PER_CPU = 2
# Device nodes of a GPU driver: with ``device=auto`` a learner may find a GPU where one exists.
GPU_DEVICE_NODES = ("/dev/nvidiactl", "/dev/nvidia0", "/dev/kfd")


def check_device(cfg: TrainConfig) -> None:
    """``device=cuda`` without CUDA is a ValueError (``auto`` falls back to the CPU).

    Only a CUDA device needs torch to be checked: ``auto`` and ``cpu`` cannot fail here (their
    names were checked with the other settings), and importing torch before a distributed run
    starts Ray would put its 1-2 s of CPU in front of ``ray.init`` instead of beside it."""
    if not str(cfg.device).startswith("cuda"):
        return
    from apex_pong.agents.learner import resolve_device

    resolve_device(cfg.device)


def may_use_gpu(device: str) -> bool:
    """Whether a learner with ``device`` may run on a GPU here (``auto``: if torch, when already
    imported, sees CUDA, else if a GPU driver's device node exists; no torch import for this)."""
    if str(device).startswith("cuda"):
        return True
    if device != "auto":
        return False
    torch = sys.modules.get("torch")
    if torch is not None:
        return bool(torch.cuda.is_available())
    return any(os.path.exists(node) for node in GPU_DEVICE_NODES)


def check_precision(cfg: TrainConfig) -> None:
    """``precision=bf16`` for a CPU learner on a CPU without bf16 kernels is a warning: it runs,
    several times slower than fp32 (``apex_pong.run.cpu_features``). The learner runs on the driver's
    node, sequential or Ape-X, so this machine's CPU is the one that matters."""
    if cfg.precision != "bf16" or may_use_gpu(cfg.device):
        return
    from apex_pong.run.cpu_features import native_bf16

    if native_bf16() is False:
        print(
            "apex-pong: warning: precision=bf16 on a CPU without bf16 kernels (they need AVX-512 or "
            "AMX on x86, the bf16 extension on ARM): torch converts to fp32 around every operation and "
            "the learner runs several times slower than with --precision fp32 (0.12x for the pixel "
            "network measured on an AVX2 CPU)",
            file=sys.stderr,
        )


def check_actors(cfg: TrainConfig) -> None:
    """More actors than a local Ray can run is refused; more than its CPUs is a warning."""
    if cfg.num_actors < 1 or cfg.ray_address:
        return  # a joined cluster: its CPUs are known only once joined
    cpus = os.cpu_count() or 1
    limit = MAX_ACTORS_PER_CPU * cpus
    if cfg.num_actors > limit:
        raise ValueError(
            f"num_actors={cfg.num_actors} is out of range on this machine; allowed: 1..{limit} on a "
            f"local Ray with {cpus} CPUs (each actor is a process: more starve one another and the "
            "learner); join a larger cluster with --ray-address for more"
        )
    if cfg.num_actors > cpus:
        print(
            f"apex-pong: warning: num_actors={cfg.num_actors} is more than the {cpus} CPUs here: "
            "actors will share cores and each steps slower",
            file=sys.stderr,
        )


def check_memory(cfg: TrainConfig) -> None:
    """The memory the run's replay, adders and envs need against what the machine has
    (:mod:`apex_pong.run.resources`)."""
    from apex_pong.run.resources import check_memory as check

    check(cfg)
