"""Learner benchmark: the bare PyTorch DQN step against the library's real learner path.

This module owns ``run_learner_benchmark`` and ``main`` (``apex-pong bench learner``). It measures,
in one process and interleaved in rounds (so both see the same machine noise):

- ``bare``: the plain PyTorch training step on the same network, as docs/reference.md defines it: target
  forward under no_grad, max, TD target, online forward + gather, Huber, zero_grad, backward, Adam
  step (default Adam, default memory layout for fp32; bf16 autocast + channels-last for bf16), on
  one fixed random batch already in tensors.
- ``bare_double_q``: the same with the double-Q target (one more online forward under no_grad): the
  cost of the algorithm itself, without the library around it.
- ``real``: what the trainer does per batch: ``replay.sample`` (prioritized replay from
  ``apex_pong.replay.make_replay``, filled with random transitions), ``DQNLearnerCore.update`` (n-step
  double Q, IS weights, gradient clipping, fused Adam) and ``replay.update_priorities``. With
  ``--no-double-q`` its update uses the max target: the algorithm of ``bare``, like for like.

Figures are samples (transitions) per second; ``ratio_real_over_bare`` is the median of the
per-round ratios. Machines are shared and noisy: compare ratios from one run.

``--sweep`` (``run_precision_sweep``) runs, per batch size (32, 64, 256 by default), the bare
step and the real learner update in fp32 and in bf16 (channels-last CNN, AMX on CPUs that have
it), all four interleaved in rounds, and reports bf16 over fp32 for both; with ``--compile`` a
fifth contestant, the bf16 update with ``torch.compile`` (``compile_learner``). The real update
there learns from the shards' batch format (each distinct frame once, rebuilt by the learner).
"""

from __future__ import annotations

import argparse
import copy
import json
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from apex_pong.agents import DQNLearnerCore, QNetwork
from apex_pong.agents.learner import PRECISIONS, resolve_device
from apex_pong.argparsing import OneLineParser
from apex_pong.cpu_features import native_bf16

__all__ = ["main", "run_learner_benchmark", "run_precision_sweep"]

OBS_TYPES = ("pixels", "state")
NUM_ACTIONS = 3  # Pong: no-op, up, down
FRAME_STACK = 4  # paper section 4: a stack of 4 frames
STATE_DIM = 6  # a stand-in state size; the MLP's cost hardly depends on it
GAMMA_N = 0.99**3  # Ape-X 3-step returns with gamma 0.99


def _obs_shape(obs: str) -> tuple[int, ...]:
    return (FRAME_STACK, 84, 84) if obs == "pixels" else (STATE_DIM,)


def _default_capacity(obs: str) -> int:
    # Large enough that sampling touches a realistic sum tree; small enough to fill in about a second.
    return 5_000 if obs == "pixels" else 50_000


def _random_sampled_batch(obs: str, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    shape = _obs_shape(obs)
    if obs == "pixels":
        o = rng.integers(0, 256, (batch_size, *shape), dtype=np.uint8)
        no = rng.integers(0, 256, (batch_size, *shape), dtype=np.uint8)
    else:
        o = rng.standard_normal((batch_size, *shape)).astype(np.float32)
        no = rng.standard_normal((batch_size, *shape)).astype(np.float32)
    return {
        "obs": o,
        "next_obs": no,
        "action": rng.integers(0, NUM_ACTIONS, batch_size).astype(np.int64),
        "reward": rng.standard_normal(batch_size).astype(np.float32),
        "discount": np.where(rng.random(batch_size) < 0.05, 0.0, GAMMA_N).astype(np.float32),
        "weights": rng.uniform(0.3, 1.0, batch_size).astype(np.float32),
    }


def _wire_batch(obs: str, size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``size`` random transitions in the replay wire format (docs/internals.md), as actors send them."""
    n = 3
    batch: dict[str, np.ndarray] = {
        "action": rng.integers(0, NUM_ACTIONS, size).astype(np.int64),
        "reward": rng.standard_normal(size).astype(np.float32),
        "discount": np.where(rng.random(size) < 0.05, 0.0, GAMMA_N).astype(np.float32),
        "priority": rng.uniform(0.01, 2.0, size).astype(np.float32),
    }
    if obs == "pixels":
        # One game's consecutive frames: transition i stacks frames i..i+3, its next_obs is n steps on.
        frames = rng.integers(0, 256, (size + FRAME_STACK + n, 84, 84), dtype=np.uint8)
        obs_idx = np.arange(size, dtype=np.int32)[:, None] + np.arange(FRAME_STACK, dtype=np.int32)[None, :]
        batch.update(frames=frames, obs_idx=obs_idx, next_obs_idx=obs_idx + n)
    else:
        batch.update(
            obs=rng.standard_normal((size, STATE_DIM)).astype(np.float32),
            next_obs=rng.standard_normal((size, STATE_DIM)).astype(np.float32),
        )
    return batch


def _make_filled_replay(obs: str, capacity: int, seed: int) -> Any:
    from apex_pong.replay import make_replay  # the colleague's module (docs/internals.md)

    replay = make_replay(
        obs_type=obs,
        capacity=capacity,
        obs_shape=_obs_shape(obs),
        prioritized=True,
        alpha=0.6,  # Ape-X
        beta0=0.4,  # Ape-X
        beta_steps=1_000_000,
        eps=1e-6,
        seed=seed,
        frame_stack=FRAME_STACK,
    )
    rng = np.random.default_rng(seed)
    chunk = 500
    while len(replay) < capacity:
        replay.add(_wire_batch(obs, min(chunk, capacity - len(replay)), rng))
    return replay


class _PrefetchSampler:
    """Samples on a background thread, one batch ahead, as the Ape-X learner keeps replay requests in
    flight (the Ape-X design). Priority updates go back through a queue and are applied by the same
    thread before its next sample, so the replay is only ever touched by one thread."""

    def __init__(self, replay: Any, batch_size: int, depth: int = 2) -> None:
        self._replay = replay
        self._batch_size = batch_size
        self._batches: queue.Queue = queue.Queue(maxsize=depth)
        self._priorities: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            while True:
                try:
                    idx, prio = self._priorities.get_nowait()
                except queue.Empty:
                    break
                self._replay.update_priorities(idx, prio)
            batch = self._replay.sample(self._batch_size)
            while not self._stop.is_set():
                try:
                    self._batches.put(batch, timeout=0.05)
                    break
                except queue.Full:
                    continue

    def get(self) -> dict[str, np.ndarray]:
        return self._batches.get()

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        self._priorities.put((indices, priorities))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _bare_step_fn(
    net: QNetwork, batch: dict[str, np.ndarray], device: torch.device, precision: str, double_q: bool
) -> Callable[[], None]:
    """The plain PyTorch DQN step (docs/reference.md) on a fixed batch: what the learner is held to."""
    target = copy.deepcopy(net).requires_grad_(False)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, eps=1.5e-4)
    o = torch.from_numpy(batch["obs"]).to(device)
    no = torch.from_numpy(batch["next_obs"]).to(device)
    a = torch.from_numpy(batch["action"]).to(device).view(-1, 1)
    r = torch.from_numpy(batch["reward"]).to(device)
    d = torch.from_numpy(batch["discount"]).to(device)
    bf16 = precision == "bf16"

    def step() -> None:
        if net.noisy:
            net.reset_noise()
            target.reset_noise()
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
            with torch.no_grad():
                q_next = target(no).float()
                if double_q:
                    q_next = q_next.gather(1, net(no).argmax(1, keepdim=True)).squeeze(1)
                else:
                    q_next = q_next.max(1).values
                y = r + d * q_next
            q = net(o).float().gather(1, a).squeeze(1)
            loss = F.smooth_l1_loss(q, y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time_steps(fn: Callable[[], Any], seconds: float, device: torch.device) -> tuple[int, float]:
    """Run ``fn`` for about ``seconds``; returns (steps, elapsed seconds)."""
    _sync(device)
    start = time.perf_counter()
    steps = 0
    while True:
        fn()
        steps += 1
        if steps % 4 == 0 or device.type != "cuda":
            _sync(device)
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return steps, elapsed


def run_learner_benchmark(
    obs: str = "pixels",
    batch_size: int = 32,
    seconds: float = 5.0,
    precision: str = "fp32",
    device: str = "cpu",
    *,
    dueling: bool = False,
    noisy: bool = False,
    double_q: bool = True,
    rounds: int = 10,
    prefetch: bool = False,
    replay_capacity: int | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Measure bare, bare double-Q and real learner throughput side by side; returns a JSON-able dict.

    ``seconds`` is the measuring time of each of the three, spread over ``rounds`` interleaved rounds
    (warm-up not counted). Torch threads are whatever the process has (``torch.get_num_threads()``).
    """
    if obs not in OBS_TYPES:
        raise ValueError(f"obs={obs!r} is invalid; allowed: {', '.join(OBS_TYPES)}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is invalid; allowed: {', '.join(PRECISIONS)}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size={batch_size} is invalid; allowed: an integer >= 1")
    if not seconds > 0:
        raise ValueError(f"seconds={seconds} is invalid; allowed: > 0")
    if int(rounds) != rounds or rounds < 1:
        raise ValueError(f"rounds={rounds} is invalid; allowed: an integer >= 1")
    dev = resolve_device(device)
    shape = _obs_shape(obs)
    capacity = replay_capacity or _default_capacity(obs)
    rng = np.random.default_rng(seed)

    fixed = _random_sampled_batch(obs, batch_size, rng)
    torch.manual_seed(seed)
    nets = {}
    for name in ("bare", "bare_double_q"):
        net = QNetwork(shape, NUM_ACTIONS, noisy=noisy, dueling=dueling).to(dev)
        if precision == "bf16" and dev.type == "cpu":
            net.to_channels_last()
        nets[name] = net
    learner = DQNLearnerCore(
        shape,
        NUM_ACTIONS,
        noisy=noisy,
        dueling=dueling,
        double_q=double_q,
        device=str(dev),
        precision=precision,
        seed=seed,
    )
    t_fill = time.perf_counter()
    replay = _make_filled_replay(obs, capacity, seed)
    fill_s = time.perf_counter() - t_fill

    parts = {"sample": 0.0, "update": 0.0, "priorities": 0.0}

    def real_step() -> None:
        t0 = time.perf_counter()
        batch = replay.sample(batch_size)
        t1 = time.perf_counter()
        out = learner.update(batch)
        t2 = time.perf_counter()
        replay.update_priorities(batch["indices"], out["priorities"])
        t3 = time.perf_counter()
        parts["sample"] += t1 - t0
        parts["update"] += t2 - t1
        parts["priorities"] += t3 - t2

    prefetcher = _PrefetchSampler(replay, batch_size) if prefetch else None

    def real_prefetch_step() -> None:
        assert prefetcher is not None
        batch = prefetcher.get()
        out = learner.update(batch)
        prefetcher.update_priorities(batch["indices"], out["priorities"])

    fns: dict[str, Callable[[], None]] = {
        "bare": _bare_step_fn(nets["bare"], fixed, dev, precision, double_q=False),
        "bare_double_q": _bare_step_fn(nets["bare_double_q"], fixed, dev, precision, double_q=True),
        "real": real_step,
    }
    if prefetcher is not None:
        fns["real_prefetch"] = real_prefetch_step
    warm = min(1.0, 0.2 * seconds)
    for fn in fns.values():
        _time_steps(fn, warm / 3, dev)
    for k in parts:
        parts[k] = 0.0

    per_round: dict[str, list[float]] = {k: [] for k in fns}
    totals = {k: [0, 0.0] for k in fns}
    try:
        for _ in range(int(rounds)):
            for name, fn in fns.items():
                steps, elapsed = _time_steps(fn, seconds / rounds, dev)
                per_round[name].append(steps * batch_size / elapsed)
                totals[name][0] += steps
                totals[name][1] += elapsed
    finally:
        if prefetcher is not None:
            prefetcher.close()

    def summary(name: str) -> dict[str, float]:
        steps, elapsed = totals[name]
        return {
            "samples_per_s": round(float(np.median(per_round[name])), 1),
            "ms_per_step": round(1000.0 * elapsed / steps, 3),
            "steps": int(steps),
        }

    real_steps = totals["real"][0]
    result: dict[str, Any] = {
        "benchmark": "learner",
        "obs": obs,
        "batch_size": int(batch_size),
        "precision": precision,
        "device": str(dev),
        "dueling": dueling,
        "double_q": double_q,
        "noisy": noisy,
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "rounds": int(rounds),
        "seconds_each": float(seconds),
        "replay": {"type": "prioritized", "capacity": capacity, "fill_s": round(fill_s, 2)},
        "bare": summary("bare"),
        "bare_double_q": summary("bare_double_q"),
        "real": summary("real") | {f"{k}_ms": round(1000.0 * v / real_steps, 3) for k, v in parts.items()},
        "ratio_real_over_bare": round(
            float(np.median(np.array(per_round["real"]) / np.array(per_round["bare"]))), 3
        ),
        "ratio_real_over_bare_double_q": round(
            float(np.median(np.array(per_round["real"]) / np.array(per_round["bare_double_q"]))), 3
        ),
        # The learner core alone (update() on a sampled batch) against the bare step: the library's own cost.
        "ratio_update_only_over_bare": round(
            (totals["bare"][1] / totals["bare"][0]) / (parts["update"] / real_steps), 3
        ),
        "per_round_samples_per_s": {k: [round(x, 1) for x in v] for k, v in per_round.items()},
    }
    if prefetcher is not None:
        result["real_prefetch"] = summary("real_prefetch")
        result["ratio_real_prefetch_over_bare"] = round(
            float(np.median(np.array(per_round["real_prefetch"]) / np.array(per_round["bare"]))), 3
        )
    return result


def _median_ratio(a: list[float], b: list[float]) -> float:
    return round(float(np.median(np.array(a) / np.array(b))), 3)


def run_precision_sweep(
    obs: str = "pixels",
    batch_sizes: Sequence[int] = (32, 64, 256),
    seconds: float = 4.0,
    device: str = "cpu",
    *,
    dueling: bool = True,
    noisy: bool = False,
    rounds: int = 4,
    compile: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """fp32 against bf16, bare step and real update, interleaved per batch size (see module doc).

    ``seconds`` is each contestant's measuring time per batch size, spread over ``rounds``.
    """
    if obs not in OBS_TYPES:
        raise ValueError(f"obs={obs!r} is invalid; allowed: {', '.join(OBS_TYPES)}")
    if not batch_sizes or any(int(b) != b or b < 1 for b in batch_sizes):
        raise ValueError(f"batch_sizes={list(batch_sizes)!r} is invalid; allowed: integers >= 1")
    if not seconds > 0 or int(rounds) != rounds or rounds < 1:
        raise ValueError(f"seconds={seconds}, rounds={rounds} are invalid; allowed: > 0 and an integer >= 1")
    dev = resolve_device(device)
    shape = _obs_shape(obs)
    replay = _make_filled_replay(obs, _default_capacity(obs), seed)
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {
        "benchmark": "learner_sweep",
        "obs": obs,
        "device": str(dev),
        # bf16 kernels on this CPU (apex_pong.cpu_features; None: unknown): without them a CPU's
        # bf16 runs converted to fp32 around each op, and bf16/fp32 falls far below 1.
        "cpu_native_bf16": native_bf16() if dev.type == "cpu" else None,
        "dueling": dueling,
        "noisy": noisy,
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "rounds": int(rounds),
        "seconds_each": float(seconds),
        "batches": {},
    }
    for b in batch_sizes:
        b = int(b)
        fixed = _random_sampled_batch(obs, b, rng)
        fns: dict[str, Callable[[], None]] = {}
        for precision in ("fp32", "bf16"):
            torch.manual_seed(seed)
            net = QNetwork(shape, NUM_ACTIONS, noisy=noisy, dueling=dueling).to(dev)
            if precision == "bf16" and dev.type == "cpu":
                net.to_channels_last()
            fns[f"bare_{precision}"] = _bare_step_fn(net, fixed, dev, precision, double_q=False)
            variants = [(f"real_{precision}", False)]
            if compile and precision == "bf16":
                variants.append(("real_bf16_compiled", True))
            for name, compiled in variants:
                core = DQNLearnerCore(
                    shape, NUM_ACTIONS, noisy=noisy, dueling=dueling, device=str(dev),
                    precision=precision, compile=compiled, seed=seed,
                )

                def real(core: DQNLearnerCore = core, b: int = b) -> None:
                    batch = replay.sample_frames(b) if obs == "pixels" else replay.sample(b)
                    res = core.update(batch)
                    replay.update_priorities(batch["indices"], res["priorities"])

                fns[name] = real
        warm_t0 = time.perf_counter()
        for fn in fns.values():  # warm-up (and compilation) not counted
            for _ in range(3):
                fn()
        warm_s = time.perf_counter() - warm_t0
        per_round: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(int(rounds)):
            for name, fn in fns.items():
                steps, elapsed = _time_steps(fn, seconds / rounds, dev)
                per_round[name].append(steps * b / elapsed)
        entry: dict[str, Any] = {
            name: round(float(np.median(v)), 1) for name, v in per_round.items()
        }
        entry["warmup_s"] = round(warm_s, 1)
        entry["bf16_over_fp32_real"] = _median_ratio(per_round["real_bf16"], per_round["real_fp32"])
        entry["bf16_over_fp32_bare"] = _median_ratio(per_round["bare_bf16"], per_round["bare_fp32"])
        entry["real_over_bare_fp32"] = _median_ratio(per_round["real_fp32"], per_round["bare_fp32"])
        entry["real_over_bare_bf16"] = _median_ratio(per_round["real_bf16"], per_round["bare_bf16"])
        if "real_bf16_compiled" in per_round:
            entry["compiled_over_eager_bf16"] = _median_ratio(
                per_round["real_bf16_compiled"], per_round["real_bf16"]
            )
        entry["per_round_samples_per_s"] = {k: [round(x, 1) for x in v] for k, v in per_round.items()}
        out["batches"][str(b)] = entry
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``apex-pong bench learner``: print the figures (JSON with --json, else a short table)."""
    parser = OneLineParser(prog="apex-pong bench learner", description=__doc__.splitlines()[0])
    parser.add_argument("--obs", choices=OBS_TYPES, default="pixels", help="observation type (network)")
    parser.add_argument("--batch-size", type=int, default=32, help="transitions per update")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32", help="fp32 or bf16 autocast")
    parser.add_argument("--seconds", type=float, default=5.0, help="measuring time of each contestant")
    parser.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    parser.add_argument("--device", default="cpu", help="auto, cpu or cuda")
    parser.add_argument("--dueling", action="store_true", help="dueling head")
    parser.add_argument("--noisy", action="store_true", help="noisy-net layers")
    parser.add_argument(
        "--no-double-q",
        action="store_true",
        help="real path with the max target (the algorithm of `bare`) instead of double Q",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument(
        "--prefetch", action="store_true", help="also time the real path with replay sampling on a thread"
    )
    parser.add_argument(
        "--sweep", action="store_true", help="fp32 vs bf16 (bare and real) at --batch-sizes, interleaved"
    )
    parser.add_argument("--batch-sizes", default="32,64,256", help="batch sizes of --sweep (comma list)")
    parser.add_argument("--compile", action="store_true", help="--sweep: also the compiled bf16 update")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.sweep:
        return _main_sweep(args)
    try:
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"threads={args.threads} is invalid; allowed: >= 1")
            torch.set_num_threads(args.threads)
        from apex_pong.agents import flush_denormals

        flush_denormals()  # as the trainers do, for the real and the bare step alike
        result = run_learner_benchmark(
            obs=args.obs,
            batch_size=args.batch_size,
            seconds=args.seconds,
            precision=args.precision,
            device=args.device,
            dueling=args.dueling,
            noisy=args.noisy,
            double_q=not args.no_double_q,
            rounds=args.rounds,
            prefetch=args.prefetch,
        )
    except ValueError as err:
        print(f"apex-pong bench learner: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"learner {result['obs']} batch {result['batch_size']} {result['precision']} "
            f"on {result['device']}, {result['torch_threads']} torch threads"
        )
        for name in ("bare", "bare_double_q", "real", "real_prefetch"):
            if name not in result:
                continue
            r = result[name]
            print(f"  {name:14s} {r['samples_per_s']:>10.1f} samples/s  {r['ms_per_step']:.2f} ms/step")
        real = result["real"]
        print(
            f"  real = sample {real['sample_ms']:.2f} + update {real['update_ms']:.2f} "
            f"+ priorities {real['priorities_ms']:.2f} ms"
        )
        print(
            f"  ratio real/bare {result['ratio_real_over_bare']:.3f}, "
            f"real/bare_double_q {result['ratio_real_over_bare_double_q']:.3f}, "
            f"update-only/bare {result['ratio_update_only_over_bare']:.3f}"
            + (
                f", real_prefetch/bare {result['ratio_real_prefetch_over_bare']:.3f}"
                if "real_prefetch" in result
                else ""
            )
        )
    return 0


def _main_sweep(args: argparse.Namespace) -> int:
    try:
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"threads={args.threads} is invalid; allowed: >= 1")
            torch.set_num_threads(args.threads)
        try:
            sizes = [int(x) for x in str(args.batch_sizes).split(",") if x.strip()]
        except ValueError:
            raise ValueError(
                f"batch_sizes={args.batch_sizes!r} is invalid; allowed: e.g. 32,64,256"
            ) from None
        from apex_pong.agents import flush_denormals

        flush_denormals()
        result = run_precision_sweep(
            obs=args.obs, batch_sizes=sizes, seconds=args.seconds, device=args.device,
            dueling=args.dueling, noisy=args.noisy, rounds=args.rounds, compile=args.compile,
        )
    except ValueError as err:
        print(f"apex-pong bench learner: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"learner sweep {result['obs']} on {result['device']}, {result['torch_threads']} torch threads")
    if result.get("cpu_native_bf16") is False:
        print("  (this CPU has no bf16 kernels: bf16 runs converted to fp32, expect bf16/fp32 well below 1)")
    for b, e in result["batches"].items():
        line = (
            f"  batch {b:>4}: bare fp32 {e['bare_fp32']:8.1f} bf16 {e['bare_bf16']:8.1f} | "
            f"real fp32 {e['real_fp32']:8.1f} bf16 {e['real_bf16']:8.1f} samples/s | "
            f"bf16/fp32 real {e['bf16_over_fp32_real']:.2f} bare {e['bf16_over_fp32_bare']:.2f}"
        )
        if "compiled_over_eager_bf16" in e:
            line += f" | compiled/eager {e['compiled_over_eager_bf16']:.2f}"
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
