"""How much memory a run needs, and whether this machine (or its cgroup) has it.

:func:`estimate_memory` counts, from the settings alone (nothing is built or read), what a run
holds once its replay is full:

- the replay: the arrays :func:`apex_pong.replay.make_replay` allocates (the storages' layout:
  vector observations (state, state-positions) as float32 ``obs`` and ``next_obs``; pixels as
  each 84x84 uint8 frame once in a frame ring of ``capacity + capacity // 4 + 1024`` frames, the
  transitions' frame numbers, one frame table per producer), the insert ids and, when
  prioritized, the sum tree; Ape-X splits ``replay_capacity`` over ``replay_shards`` shards, each
  fed by every actor. numpy's zeros are committed by the OS page by page as they are first
  written, so a new run's resident memory is far below this; a full buffer has written every
  page, and that is what is counted;
- the replay's sample buffers (up to ``ReplayBuffer._POOL_SETS`` output sets of one batch);
- the n-step adders (one per actor, or one for the sequential trainer: ``envs`` games, each with
  its last ``n_step`` observations or ``n_step + frame_stack`` frames) and the games themselves;
- a fixed allowance per process that imports torch (the learner or sequential trainer, each
  replay shard, each actor) and, for a local Ray, for Ray's own processes.

:func:`check_memory` raises ValueError when that exceeds what is available: psutil's available
memory (``psutil.virtual_memory()``: on Linux ``MemAvailable`` of ``/proc/meminfo``), or less
where the process's cgroup sets a memory limit (v2 ``memory.max``, v1 ``memory.limit_in_bytes``):
that limit less what the cgroup uses, its inactive page cache counted as free. psutil does the
machine's figure; the cgroup's is read here, from ``/proc/self/cgroup`` and ``/sys/fs/cgroup``,
as psutil has no cgroup reading. Runs on a joined cluster (``ray_address``) are not checked:
their shards and actors may live on other nodes, whose memory is known only once joined.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import psutil

from apex_pong.config import TrainConfig, is_vector_obs, lstm_size_of

__all__ = ["PARTS", "available_memory", "check_memory", "estimate_memory"]

MiB, GiB = 1 << 20, 1 << 30
#: A process with torch, numpy and the env imported, its network and optimiser (the pixel CNN's
#: weights, targets, gradients and Adam moments are about 30 MiB): RSS 226 MiB measured for the
#: imports alone (Python 3.11, torch 2.x, CPU), 275-280 MiB for a Ray actor that imported torch.
PROCESS_BYTES = 300 * MiB
#: A local Ray's own processes (GCS, raylet, log monitor, agents; no dashboard).
RAY_BYTES = 600 * MiB
#: The parts of :func:`estimate_memory` that add up to its ``total``.
PARTS = ("replay", "replay_samples", "adders", "envs", "process_allowance")

STATE_DIM = 6  # apex_pong.envs.pong.STATE_DIM (float32 entries of a state observation)
POSITIONS_DIM = 4  # apex_pong.envs.pong.POSITIONS_DIM (entries of one state-positions frame)
FRAME = (84, 84)  # apex_pong.envs.render.OBS_SIZE: one pixel frame, uint8
STREAM_WINDOW, MAX_STREAMS = 16384, 64  # PixelStorage's defaults: frame tables of the producers
POOL_SETS = 8  # ReplayBuffer._POOL_SETS: sample output sets kept per batch size
NORMAL_BLOCK = 256  # apex_pong.envs.params.NORMAL_BLOCK: float64 normals buffered per game

#: cgroup version -> (its limit, its usage, the inactive page cache's key in memory.stat).
CGROUP_FILES = {
    "v2": ("memory.max", "memory.current", "inactive_file"),
    "v1": ("memory.limit_in_bytes", "memory.usage_in_bytes", "total_inactive_file"),
}
PROC_SELF_CGROUP = Path("/proc/self/cgroup")
CGROUP_ROOT = Path("/sys/fs/cgroup")


def _vector_dim(cfg: TrainConfig) -> int:
    """Float32 entries of one vector observation: 6 for state, 4 per frame for state-positions."""
    return POSITIONS_DIM * cfg.frame_stack if cfg.obs == "state-positions" else STATE_DIM


def _obs_bytes(cfg: TrainConfig) -> int:
    """Bytes of one observation as the env returns it."""
    return _vector_dim(cfg) * 4 if is_vector_obs(cfg.obs) else cfg.frame_stack * FRAME[0] * FRAME[1]


def _sequence_bytes(cfg: TrainConfig) -> int:
    """One r2d2 sequence in SequenceStorage: its observations (pixels: ``L + S`` frames, each
    once), five per-step columns, the two LSTM states and its start."""
    length = cfg.burn_in + cfg.unroll
    lstm = lstm_size_of(cfg.lstm_size, cfg.obs)
    if is_vector_obs(cfg.obs):
        obs = (length + 1) * _vector_dim(cfg) * 4
    else:
        obs = (length + cfg.frame_stack) * FRAME[0] * FRAME[1]
    return obs + length * (8 + 4 + 1 + 1 + 1) + 2 * lstm * 4 + 8


def _replay_bytes(cfg: TrainConfig, capacity: int, producers: int) -> int:
    """The nbytes of one :func:`make_replay` buffer of ``capacity`` fed by ``producers`` adders
    (for r2d2: one of ``capacity`` steps, ``capacity / period`` sequences)."""
    if cfg.algo == "r2d2":
        c = max(1, math.ceil(int(capacity) / cfg.period))
        total = c * (_sequence_bytes(cfg) + 8)  # the sequences and their insert ids
        if cfg.prioritized:
            total += 2 * (1 << max(0, c - 1).bit_length()) * 8
        return total
    c = int(capacity)
    total = c * (8 + 4 + 4)  # action int64, reward and discount float32 (TransitionStorage)
    if is_vector_obs(cfg.obs):
        total += 2 * c * _vector_dim(cfg) * 4  # obs, next_obs
    else:
        h, w = FRAME
        frames = c + c // 4 + 1024  # PixelStorage's default frame_capacity
        total += frames * h * w + frames * h  # the frame ring and its non-zero-row mask
        total += 2 * c * cfg.frame_stack * 8 + c * 8  # obs_seq, next_seq, min_seq (int64)
        total += min(producers, MAX_STREAMS) * 2 * STREAM_WINDOW * 8  # a frame table per producer
    total += c * 8  # the buffer's insert id per slot
    if cfg.prioritized:
        total += 2 * (1 << max(0, c - 1).bit_length()) * 8  # SumTree: 2P float64 nodes
    return total


def _sample_bytes(cfg: TrainConfig) -> int:
    """One sample's output arrays (ReplayBuffer.sample): obs and next_obs, five columns (r2d2:
    ``sequence_batch`` sequences)."""
    if cfg.algo == "r2d2":
        return cfg.sequence_batch * (_sequence_bytes(cfg) + 12)
    per_obs = _obs_bytes(cfg)
    return cfg.batch_size * (2 * per_obs + 8 + 4 + 4 + 4 + 8)


def _adder_bytes(cfg: TrainConfig) -> int:
    """One NStepAdder over ``envs`` games."""
    k, n = cfg.envs, cfg.n_step
    total = k * n * (8 + 8)  # actions int64, rewards float64
    if is_vector_obs(cfg.obs):
        total += k * n * _vector_dim(cfg) * 4  # the last n observations
    else:
        window = cfg.frame_stack + n
        total += k * window * (FRAME[0] * FRAME[1] + 8)  # frames and their ids
    return total


def _env_bytes(cfg: TrainConfig) -> int:
    """One actor's (or the sequential trainer's) ``envs`` games: buffered normals and the
    observations in flight (this step's, the last one's, the final one of ended games)."""
    per_obs = _obs_bytes(cfg)
    return cfg.envs * (NORMAL_BLOCK * 8 + 3 * per_obs)


def estimate_memory(cfg: TrainConfig) -> dict[str, Any]:
    """Bytes a run of ``cfg`` holds with its replay full, by part (:data:`PARTS`, plus ``total``
    and the number of ``processes``); from the settings alone, nothing is allocated or read."""
    distributed = cfg.num_actors >= 1
    shards = cfg.replay_shards if distributed else 1
    capacity = math.ceil(cfg.replay_capacity / shards) if distributed else cfg.replay_capacity
    producers = cfg.num_actors if distributed else 1
    holders = cfg.num_actors if distributed else 1  # processes with an adder and games
    processes = 1 + (shards + cfg.num_actors if distributed else 0)
    local_ray = distributed and not cfg.ray_address
    out: dict[str, Any] = {
        "replay": shards * _replay_bytes(cfg, capacity, producers),
        "replay_samples": shards * POOL_SETS * _sample_bytes(cfg),
        "adders": holders * _adder_bytes(cfg),
        "envs": holders * _env_bytes(cfg),
        "process_allowance": processes * PROCESS_BYTES + (RAY_BYTES if local_ray else 0),
        "processes": processes,
    }
    out["total"] = sum(out[k] for k in PARTS)
    return out


# ------------------------------------------------------------------------- the machine
def _read(path: Path) -> str | None:
    try:
        with open(path, encoding="ascii", errors="replace") as fh:
            return fh.read(1 << 16)
    except OSError:
        return None


def _number(path: Path) -> int | None:
    text = _read(path)
    if text is None:
        return None
    try:
        return int(text.split()[0])
    except (ValueError, IndexError):  # "max": no limit
        return None


def _stat_value(path: Path, key: str) -> int:
    for line in (_read(path) or "").splitlines():
        name, _, value = line.partition(" ")
        if name == key and value.strip().isdigit():
            return int(value)
    return 0


def _cgroup_dirs() -> list[tuple[str, Path]]:
    """(version, folder) of the cgroups that may limit this process: its own, then the root."""
    out: list[tuple[str, Path]] = []
    for line in (_read(PROC_SELF_CGROUP) or "").splitlines():
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, rel = parts
        rel = rel.strip().lstrip("/")
        if controllers == "":
            out.append(("v2", CGROUP_ROOT / rel))
        elif "memory" in controllers.split(","):
            out.append(("v1", CGROUP_ROOT / "memory" / rel))
    out += [("v2", CGROUP_ROOT), ("v1", CGROUP_ROOT / "memory")]
    return out


def _cgroup_available() -> tuple[int, str] | None:
    """What a set memory limit leaves: the limit less the usage, inactive page cache counted
    free; None where no limit is set."""
    best: tuple[int, str] | None = None
    for version, folder in _cgroup_dirs():
        limit_file, usage, inactive = CGROUP_FILES[version]
        limit = _number(folder / limit_file)
        if limit is None or limit >= 1 << 60:  # unset (v1 reports about 2**63 for none)
            continue
        used = _number(folder / usage) or 0
        free = max(0, limit - max(0, used - _stat_value(folder / "memory.stat", inactive)))
        where = f"{limit_file} of cgroup {str(folder)!r}"
        if best is None or free < best[0]:
            best = (free, where)
    return best


def available_memory() -> tuple[int | None, str]:
    """Bytes this process may still allocate, and where the figure comes from; None if unknown."""
    avail: int | None
    try:
        avail = int(psutil.virtual_memory().available)
    except Exception:  # no figure on this system
        avail, source = None, "unknown"
    else:  # on Linux psutil reads MemAvailable, and the message says so
        linux = sys.platform.startswith("linux")
        source = f"MemAvailable in {psutil.PROCFS_PATH}/meminfo" if linux else "psutil.virtual_memory()"
    limited = _cgroup_available()
    if limited is not None and (avail is None or limited[0] < avail):
        avail, source = limited
    return avail, source


def _gib(n: float) -> str:
    return f"{n / GiB:.1f} GiB"


def check_memory(cfg: TrainConfig, runs: int = 1) -> None:
    """ValueError when ``runs`` runs of ``cfg`` at once (an experiment's parallel ones) need more
    memory than is available here; the message names what they need, what there is, and the
    ``replay_capacity`` that would fit. Not checked where the memory is unknown, or on a joined
    cluster (``ray_address``)."""
    if cfg.num_actors >= 1 and cfg.ray_address:
        return
    need = estimate_memory(cfg)
    avail, source = available_memory()
    if avail is None or runs * need["total"] <= avail:
        return
    # The capacity that fits: the replay grows about linearly with it, the rest does not.
    fixed = need["total"] - need["replay"]
    per_transition = need["replay"] / max(1, cfg.replay_capacity)
    fits = int((avail / runs - fixed) / per_transition) if avail / runs > fixed else 0
    while fits > 0 and runs * estimate_memory(_with_capacity(cfg, fits))["total"] > avail:
        fits = int(fits * 0.99)
    allowed = (
        f"allowed: replay_capacity <= {fits:,} here" if fits >= 1 else "allowed: a machine with more memory"
    )
    what = f"{runs} runs at once need" if runs > 1 else "the run needs"
    replay, allowance = _gib(runs * need["replay"]), _gib(runs * need["process_allowance"])
    parts = f"replay {replay}, {runs * need['processes']} processes {allowance}"
    raise ValueError(
        f"replay_capacity={cfg.replay_capacity} is out of range on this machine: {what} about "
        f"{_gib(runs * need['total'])} of memory ({cfg.obs} observations; {parts}) and "
        f"{_gib(avail)} available ({source}); {allowed}"
    )


def _with_capacity(cfg: TrainConfig, capacity: int) -> TrainConfig:
    import dataclasses

    return dataclasses.replace(cfg, replay_capacity=max(1, int(capacity)))
