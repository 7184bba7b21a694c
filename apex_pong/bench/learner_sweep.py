"""The learner's precision sweep: fp32 against bf16, bare step and real update, per batch size.

This module owns ``run_precision_sweep`` (``apex-pong bench learner --sweep``). Per batch size
(32, 64, 256 by default) it runs the bare step and the real learner update in fp32 and in bf16
(channels-last CNN, AMX on CPUs that have it), all four interleaved in rounds, and reports bf16 over
fp32 for both; with ``--compile`` a fifth contestant, the bf16 update with ``torch.compile``
(``compile_learner``). The real update here learns from the shards' batch format (each distinct
frame once, rebuilt by the learner).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from apex_pong.agents import DQNLearnerCore, QNetwork
from apex_pong.agents.learner import resolve_device
from apex_pong.bench.learner_inputs import (
    NUM_ACTIONS,
    OBS_TYPES,
    default_capacity,
    make_filled_replay,
    obs_shape,
    random_sampled_batch,
)
from apex_pong.bench.learner_steps import bare_step_fn, time_steps
from apex_pong.run.cpu_features import native_bf16

__all__ = ["run_precision_sweep"]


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
    shape = obs_shape(obs)
    replay = make_filled_replay(obs, default_capacity(obs), seed)
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {
        "benchmark": "learner_sweep",
        "obs": obs,
        "device": str(dev),
        # bf16 kernels on this CPU (apex_pong.run.cpu_features; None: unknown): without them a CPU's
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
        fixed = random_sampled_batch(obs, b, rng)
        fns: dict[str, Callable[[], None]] = {}
        for precision in ("fp32", "bf16"):
            torch.manual_seed(seed)
            net = QNetwork(shape, NUM_ACTIONS, noisy=noisy, dueling=dueling).to(dev)
            if precision == "bf16" and dev.type == "cpu":
                net.to_channels_last()
            fns[f"bare_{precision}"] = bare_step_fn(net, fixed, dev, precision, double_q=False)
            variants = [(f"real_{precision}", False)]
            if compile and precision == "bf16":
                variants.append(("real_bf16_compiled", True))
            for name, compiled in variants:
                core = DQNLearnerCore(
                    shape,
                    NUM_ACTIONS,
                    noisy=noisy,
                    dueling=dueling,
                    device=str(dev),
                    precision=precision,
                    compile=compiled,
                    seed=seed,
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
                steps, elapsed = time_steps(fn, seconds / rounds, dev)
                per_round[name].append(steps * b / elapsed)
        entry: dict[str, Any] = {name: round(float(np.median(v)), 1) for name, v in per_round.items()}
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
