"""Learner throughput side by side: the bare PyTorch step, bare double Q and the real learner path.

This module owns ``run_learner_benchmark`` (``apex-pong bench learner``; ``learner_bench.py`` is
the command). It measures, in one process and interleaved in rounds (so all see the same machine
noise):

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
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from apex_pong.agents import DQNLearnerCore, QNetwork
from apex_pong.agents.learner import PRECISIONS, resolve_device
from apex_pong.bench.learner_inputs import (
    NUM_ACTIONS,
    OBS_TYPES,
    PrefetchSampler,
    default_capacity,
    make_filled_replay,
    obs_shape,
    random_sampled_batch,
)
from apex_pong.bench.learner_steps import bare_step_fn, time_steps

__all__ = ["run_learner_benchmark"]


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
    shape = obs_shape(obs)
    capacity = replay_capacity or default_capacity(obs)
    rng = np.random.default_rng(seed)

    fixed = random_sampled_batch(obs, batch_size, rng)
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
    replay = make_filled_replay(obs, capacity, seed)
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

    prefetcher = PrefetchSampler(replay, batch_size) if prefetch else None

    def real_prefetch_step() -> None:
        assert prefetcher is not None
        batch = prefetcher.get()
        out = learner.update(batch)
        prefetcher.update_priorities(batch["indices"], out["priorities"])

    fns: dict[str, Callable[[], None]] = {
        "bare": bare_step_fn(nets["bare"], fixed, dev, precision, double_q=False),
        "bare_double_q": bare_step_fn(nets["bare_double_q"], fixed, dev, precision, double_q=True),
        "real": real_step,
    }
    if prefetcher is not None:
        fns["real_prefetch"] = real_prefetch_step
    warm = min(1.0, 0.2 * seconds)
    for fn in fns.values():
        time_steps(fn, warm / 3, dev)
    for k in parts:
        parts[k] = 0.0

    per_round: dict[str, list[float]] = {k: [] for k in fns}
    totals = {k: [0, 0.0] for k in fns}
    try:
        for _ in range(int(rounds)):
            for name, fn in fns.items():
                steps, elapsed = time_steps(fn, seconds / rounds, dev)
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
