"""``apex-pong bench replay``: throughput of the replay layer (numpy only, one process).

Figures (all per second of wall time, one thread):

- ``*_prioritized_sample_update_per_s``: ``sample(batch_size)`` + ``update_priorities`` of the
  sampled indices, from a full buffer of ``capacity`` transitions (what the learner does per update);
  ``*_reuse_out_per_s`` the same with ``sample(batch_size, out=...)`` refilling one array set;
- ``*_uniform_sample_per_s``: ``sample(batch_size)`` from the same kind of buffer, for comparison;
- ``*_add_transitions_per_s``: transitions inserted per second in batches of 50 into a full buffer
  (eviction included); pixel batches come from :class:`~apex_pong.replay.NStepAdder` (50 games,
  n = 3, each batch carries its transitions' 7 frames and the buffer keeps only the new one);
- ``*_adder_transitions_per_s``: the n-step adder itself, K = 64 games per vector step.

``state`` is a 6-float observation, ``pixels`` 4 stacked 84x84 uint8 frames.

``--snapshot`` (:func:`run_snapshot_benchmark`) measures replay snapshots instead: a full
prioritized state buffer (``--capacity``, default 100,000) and pixel buffer (``--pixel-capacity``,
default 50,000) written with :func:`~apex_pong.replay.snapshot.save_replay` and read back into a
fresh buffer with :func:`~apex_pong.replay.snapshot.load_replay`: ``*_snapshot_bytes`` (and per
transition) beside ``*_nbytes`` (the buffer in memory, the baseline), ``*_save_s``, ``*_load_s``,
and the growth of the process's peak memory during each (Linux; ``None`` elsewhere).
"""

from __future__ import annotations

import gc
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from apex_pong.bench.parsing import OneLineParser
from apex_pong.replay import NStepAdder, ReplayBuffer, make_replay
from apex_pong.replay.snapshot import load_replay, save_replay

STATE_DIM = 6
FRAME_STACK = 4
FRAME = (84, 84)
ADD_BATCH = 50
N_STEP = 3


def _rate(fn: Callable[[], int], seconds: float) -> float:
    """Calls ``fn`` (which returns how many items it handled) for ``seconds``; items per second."""
    fn()  # warm-up (first-touch page faults, caches)
    items, t0 = 0, time.perf_counter()
    deadline = t0 + seconds
    while True:
        items += fn()
        now = time.perf_counter()
        if now >= deadline:
            return items / (now - t0)


def _state_batches(rng: np.random.Generator, count: int) -> list[dict[str, np.ndarray]]:
    return [
        {
            "obs": rng.standard_normal((ADD_BATCH, STATE_DIM)).astype(np.float32),
            "next_obs": rng.standard_normal((ADD_BATCH, STATE_DIM)).astype(np.float32),
            "action": rng.integers(0, 3, ADD_BATCH),
            "reward": rng.standard_normal(ADD_BATCH).astype(np.float32),
            "discount": np.full(ADD_BATCH, 0.99**N_STEP, dtype=np.float32),
        }
        for _ in range(count)
    ]


class _PixelStream:
    """Adder batches of 50 games with random frames; a pool replayed with fresh frame ids."""

    def __init__(self, rng: np.random.Generator, pool: int = 48) -> None:
        k = ADD_BATCH
        adder = NStepAdder(k, N_STEP, 0.99, "pixels", FRAME_STACK)
        frames = rng.integers(0, 256, (k, FRAME_STACK, *FRAME), dtype=np.uint8)
        adder.reset(frames)
        self.batches: list[dict[str, np.ndarray]] = []
        zeros = np.zeros(k, dtype=bool)
        while len(self.batches) < pool:
            frames = np.concatenate(
                [frames[:, 1:], rng.integers(0, 256, (k, 1, *FRAME), dtype=np.uint8)], axis=1
            )
            batch = adder.add(rng.integers(0, 3, k), rng.standard_normal(k), zeros, zeros, frames)
            if batch is not None:
                self.batches.append(batch)
        self.id_span = int(max(b["frame_ids"].max() for b in self.batches)) + 1
        self.i = 0

    def next(self) -> dict[str, np.ndarray]:
        cycle, j = divmod(self.i, len(self.batches))
        self.i += 1
        batch = dict(self.batches[j])
        batch["frame_ids"] = batch["frame_ids"] + cycle * self.id_span  # new frames each cycle
        return batch


def _filled(obs: str, capacity: int, prioritized: bool, seed: int) -> tuple[ReplayBuffer, Callable[[], int]]:
    """A full buffer and a function that adds one batch of 50 to it."""
    rng = np.random.default_rng(seed)
    shape = (STATE_DIM,) if obs == "state" else (FRAME_STACK, *FRAME)
    replay = make_replay(obs, capacity, shape, prioritized=prioritized, seed=seed, frame_stack=FRAME_STACK)
    if obs == "state":
        pool = _state_batches(rng, 64)
        counter = iter(range(1 << 62))

        def add_one() -> int:
            return replay.add(pool[next(counter) % len(pool)])
    else:
        stream = _PixelStream(rng)

        def add_one() -> int:
            return replay.add(stream.next())

    while len(replay) < capacity:
        add_one()
    return replay, add_one


def _sample_update(
    replay: ReplayBuffer, batch_size: int, rng: np.random.Generator, reuse: bool = False
) -> Callable[[], int]:
    out = replay.sample_buffers(batch_size) if reuse else None

    def step() -> int:
        s = replay.sample(batch_size, out=out)
        replay.update_priorities(s["indices"], rng.random(batch_size))
        return 1

    return step


def _adder_rate(obs: str, seconds: float, k: int = 64) -> float:
    rng = np.random.default_rng(1)
    adder = NStepAdder(k, N_STEP, 0.99, obs, FRAME_STACK)
    if obs == "state":
        pool = [rng.standard_normal((k, STATE_DIM)).astype(np.float32) for _ in range(8)]
    else:
        pool = [rng.integers(0, 256, (k, FRAME_STACK, *FRAME), dtype=np.uint8) for _ in range(8)]
    adder.reset(pool[0])
    actions = rng.integers(0, 3, k)
    rewards = rng.standard_normal(k)
    final = pool[1]
    state = {"t": 0}

    def step() -> int:
        t = state["t"] = state["t"] + 1
        ended = np.zeros(k, dtype=bool)
        ended[t % k] = t % 5 == 0  # an episode ends now and then: tails are part of the cost
        batch = adder.add(actions, rewards, ended, np.zeros(k, dtype=bool), pool[t % 8], final)
        return 0 if batch is None else int(batch["action"].size)

    return _rate(step, seconds)


def run_replay_benchmark(
    capacity: int = 100_000, batch_size: int = 512, seconds: float = 3.0
) -> dict[str, Any]:
    """Measure the figures listed in the module docstring; returns them as a flat dict."""
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < ADD_BATCH:
        raise ValueError(f"capacity={capacity!r} is invalid; allowed: an integer >= {ADD_BATCH}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r} is invalid; allowed: an integer >= 1")
    if not seconds > 0:
        raise ValueError(f"seconds={seconds!r} is invalid; allowed: > 0")
    rng = np.random.default_rng(0)
    result: dict[str, Any] = {"capacity": capacity, "batch_size": batch_size, "seconds": seconds}
    for obs in ("state", "pixels"):
        t0 = time.perf_counter()
        replay, add_one = _filled(obs, capacity, prioritized=True, seed=0)
        result[f"{obs}_fill_s"] = round(time.perf_counter() - t0, 2)
        result[f"{obs}_nbytes"] = replay.nbytes
        rate = _rate(_sample_update(replay, batch_size, rng), seconds)
        result[f"{obs}_prioritized_sample_update_per_s"] = round(rate, 1)
        result[f"{obs}_prioritized_transitions_per_s"] = round(rate * batch_size)
        rate = _rate(_sample_update(replay, batch_size, rng, reuse=True), seconds)
        result[f"{obs}_prioritized_sample_update_reuse_out_per_s"] = round(rate, 1)
        result[f"{obs}_add_transitions_per_s"] = round(_rate(add_one, seconds))
        if obs == "pixels":
            st = replay.state()
            result["pixels_frames_per_transition"] = round(st["frames_written"] / st["inserts"], 3)
        del replay, add_one
        gc.collect()
        uniform, _ = _filled(obs, capacity, prioritized=False, seed=1)
        rate = _rate(lambda u=uniform: (u.sample(batch_size), 1)[1], seconds)
        result[f"{obs}_uniform_sample_per_s"] = round(rate, 1)
        del uniform
        gc.collect()
        result[f"{obs}_adder_transitions_per_s"] = round(_adder_rate(obs, seconds))
    return result


def _peak_rss_reset() -> bool:
    """Reset the process's peak resident memory (Linux ``clear_refs`` 5); False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss() -> int | None:
    """The process's peak resident memory in bytes since the last reset (``VmHWM``), or None."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _rss() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return None


def _timed_peak(fn: Callable[[], Any]) -> tuple[Any, float, int | None]:
    """``fn()``'s result, its seconds, and how far the peak resident memory rose above the
    resident memory before it (None where that is not measurable)."""
    gc.collect()
    reset = _peak_rss_reset()
    before = _rss()
    t0 = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - t0
    peak = _peak_rss() if reset else None
    return out, seconds, None if peak is None or before is None else max(0, peak - before)


def run_snapshot_benchmark(
    state_capacity: int = 100_000, pixel_capacity: int = 50_000, folder: str | os.PathLike[str] | None = None
) -> dict[str, Any]:
    """Snapshot size and write/read seconds of a full prioritized state and pixel buffer, beside
    the buffer's size in memory (see the module docstring). ``folder``: where the files go (a
    temporary folder by default; they are removed). The read comes from the page cache the write
    just filled: a cold read from disk is slower."""
    for name, value in (("state_capacity", state_capacity), ("pixel_capacity", pixel_capacity)):
        if isinstance(value, bool) or not isinstance(value, int) or value < ADD_BATCH:
            raise ValueError(f"{name}={value!r} is invalid; allowed: an integer >= {ADD_BATCH}")
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="replay-snapshot-", dir=folder) as tmp:
        for obs, capacity in (("state", state_capacity), ("pixels", pixel_capacity)):
            t0 = time.perf_counter()
            replay, _ = _filled(obs, capacity, prioritized=True, seed=0)
            result[f"{obs}_fill_s"] = round(time.perf_counter() - t0, 2)
            path = Path(tmp) / f"{obs}.npz"
            info, save_s, save_peak = _timed_peak(lambda r=replay, p=path: save_replay(p, r))
            shape = (STATE_DIM,) if obs == "state" else (FRAME_STACK, *FRAME)
            fresh = make_replay(obs, capacity, shape, prioritized=True, seed=1, frame_stack=FRAME_STACK)
            _, load_s, load_peak = _timed_peak(lambda f=fresh, p=path: load_replay(p, f))
            a, b = replay.sample(256), fresh.sample(256)
            size = len(replay)
            result.update(
                {
                    f"{obs}_capacity": capacity,
                    f"{obs}_size": size,
                    f"{obs}_nbytes": replay.nbytes,
                    f"{obs}_snapshot_bytes": info["bytes"],
                    f"{obs}_snapshot_bytes_per_transition": round(info["bytes"] / size, 1),
                    f"{obs}_snapshot_share_of_memory": round(info["bytes"] / replay.nbytes, 3),
                    f"{obs}_save_s": round(save_s, 3),
                    f"{obs}_load_s": round(load_s, 3),
                    f"{obs}_save_MB_per_s": round(info["bytes"] / save_s / 1e6, 1),
                    f"{obs}_load_MB_per_s": round(info["bytes"] / load_s / 1e6, 1),
                    f"{obs}_save_peak_rss_growth_bytes": save_peak,
                    f"{obs}_load_peak_rss_growth_bytes": load_peak,
                    f"{obs}_restored_samples_equal": all(np.array_equal(a[k], b[k]) for k in a),
                }
            )
            if obs == "pixels":
                result["pixels_frames_stored"] = min(
                    replay.storage.frames_written, replay.storage.frame_capacity
                )
            path.unlink()
            del replay, fresh, a, b
            gc.collect()
    return result


def _print_snapshot(result: dict[str, Any]) -> None:
    print("replay snapshots (save_replay / load_replay, full prioritized buffers):")
    for obs in ("state", "pixels"):
        print(
            f"  {obs:6s} {result[f'{obs}_size']:>7,d} transitions"
            f"  memory {result[f'{obs}_nbytes'] / 1e6:>7.1f} MB"
            f"  snapshot {result[f'{obs}_snapshot_bytes'] / 1e6:>7.1f} MB"
            f" ({result[f'{obs}_snapshot_bytes_per_transition']:,.0f} B/transition)"
            f"  write {result[f'{obs}_save_s']:.2f} s  read {result[f'{obs}_load_s']:.2f} s"
        )


def main(argv: Sequence[str] | None = None) -> int:
    """``apex-pong bench replay``: print the figures (JSON with --json, else a short table)."""
    parser = OneLineParser(prog="apex-pong bench replay", description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=100_000, help="transitions in the full buffer")
    parser.add_argument("--batch-size", type=int, default=512, help="transitions per sample")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time of each figure")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--snapshot",
        action="store_true",
        help="measure replay snapshots instead (--capacity: the state buffer's, default 100,000)",
    )
    parser.add_argument(
        "--pixel-capacity", type=int, default=50_000, help="with --snapshot: the pixel buffer's capacity"
    )
    parser.add_argument(
        "--snapshot-dir",
        default=None,
        help="with --snapshot: folder for the files (default: a temporary one)",
    )
    args = parser.parse_args(list(argv) if argv is not None else None)
    try:
        if args.snapshot:
            result = run_snapshot_benchmark(args.capacity, args.pixel_capacity, args.snapshot_dir)
        else:
            result = run_replay_benchmark(args.capacity, args.batch_size, args.seconds)
    except ValueError as exc:
        print(f"apex-pong bench replay: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    if args.snapshot:
        _print_snapshot(result)
        return 0
    print(f"replay: capacity {args.capacity}, batch {args.batch_size}, {args.seconds:g} s per figure")
    for obs in ("state", "pixels"):
        print(
            f"  {obs:6s} prioritized sample+update {result[f'{obs}_prioritized_sample_update_per_s']:>8.1f}/s"
            f"  uniform sample {result[f'{obs}_uniform_sample_per_s']:>8.1f}/s"
            f"  add {result[f'{obs}_add_transitions_per_s']:>9,d} tr/s"
            f"  adder K=64 {result[f'{obs}_adder_transitions_per_s']:>9,d} tr/s"
            f"  {result[f'{obs}_nbytes'] / 1e6:.0f} MB"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
