"""The learner's update against what this CPU can do: its FLOPs per second over the fp32 peak.

This module owns ``run_peak_benchmark`` (``apex-pong bench learner --peak``). In one process, on
the same torch threads, interleaved in rounds, it times

- ``peak``: a large fp32 matmul (``n`` x ``n`` by ``n`` x ``n``, 2 n^3 FLOPs): the CPU's achievable
  fp32 rate on these threads (oneDNN/MKL at its best shape), not the data sheet's;
- the library's update (``DQNLearnerCore.update`` on a fixed sampled batch: n-step double Q, IS
  weights, clipping, fused Adam) in each variant asked for: ``default`` (what the trainers run:
  on a CPU the CNN channels-last, NHWC), ``nchw`` (the CNN in PyTorch's default layout) and
  ``compiled`` (the default with ``torch.compile`` of the networks' forwards);
- ``bare``: the plain PyTorch DQN step of ``learner_steps.bare_step_fn`` with double Q.

The FLOPs of one update are counted by ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and
convolutions, forward and backward: what bounds a CNN step; element-wise work and Adam are not
counted), so the fraction of the peak is ``flops / seconds per update / peak FLOPs per second``,
per round, its median reported. Machines are shared: the pairing within a round is what holds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from apex_pong.agents import DQNLearnerCore, QNetwork
from apex_pong.bench.learner_inputs import NUM_ACTIONS, OBS_TYPES, obs_shape, random_sampled_batch
from apex_pong.bench.learner_steps import bare_step_fn, time_steps

__all__ = ["PEAK_VARIANTS", "count_flops", "matmul_peak_step", "run_peak_benchmark", "variant_learner"]

PEAK_VARIANTS = ("default", "nchw", "compiled")


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of ``fn`` (matmuls and convolutions, forward and backward)."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


def matmul_peak_step(n: int) -> tuple[Callable[[], None], int]:
    """A step of one ``n`` x ``n`` fp32 matmul into a preallocated output, and its FLOPs (2 n^3)."""
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=gen), torch.randn(n, n, generator=gen)
    out = torch.empty(n, n)

    def step() -> None:
        torch.mm(a, b, out=out)

    return step, 2 * n**3


def variant_learner(obs: str, variant: str, dueling: bool, seed: int) -> DQNLearnerCore:
    """The library's fp32 learner in one of :data:`PEAK_VARIANTS` (layout, compilation)."""
    learner = DQNLearnerCore(
        obs_shape(obs), NUM_ACTIONS, dueling=dueling, compile=variant == "compiled", device="cpu", seed=seed
    )
    if variant == "nchw":
        learner.online.to_channels_first()
        learner.target.to_channels_first()
    return learner


def run_peak_benchmark(
    obs: str = "pixels",
    batch_sizes: Sequence[int] = (32, 64),
    threads: Sequence[int] = (1, 2),
    *,
    variants: Sequence[str] = ("default", "nchw"),
    seconds: float = 3.0,
    rounds: int = 5,
    matmul_n: int = 1024,
    dueling: bool = True,
    seed: int = 0,
) -> dict[str, Any]:
    """Time the peak matmul, the update's variants and the bare step at every batch size and thread
    count; returns a JSON-able dict with each one's ms, GFLOP/s and fraction of the peak.

    ``seconds`` is the measuring time of each contestant at one (threads, batch size), spread over
    ``rounds`` interleaved rounds (warm-up, and ``compiled``'s compilation, not counted).
    """
    if obs not in OBS_TYPES:
        raise ValueError(f"obs={obs!r} is invalid; allowed: {', '.join(OBS_TYPES)}")
    for name, values in (("batch_sizes", batch_sizes), ("threads", threads)):
        if not values or any(int(v) != v or v < 1 for v in values):
            raise ValueError(f"{name}={list(values)} is invalid; allowed: integers >= 1")
    bad = [v for v in variants if v not in PEAK_VARIANTS]
    if bad or not variants:
        raise ValueError(f"variants={list(variants)} is invalid; allowed: {', '.join(PEAK_VARIANTS)}")
    if not seconds > 0:
        raise ValueError(f"seconds={seconds} is invalid; allowed: > 0")
    if int(rounds) != rounds or rounds < 1:
        raise ValueError(f"rounds={rounds} is invalid; allowed: an integer >= 1")
    if int(matmul_n) != matmul_n or matmul_n < 64:
        raise ValueError(f"matmul_n={matmul_n} is invalid; allowed: an integer >= 64")
    cpu = torch.device("cpu")
    threads_before = torch.get_num_threads()
    runs = []
    try:
        for t in threads:
            torch.set_num_threads(int(t))
            peak_step, peak_flops = matmul_peak_step(int(matmul_n))
            for b in batch_sizes:
                batch = random_sampled_batch(obs, int(b), np.random.default_rng(seed))
                steps: dict[str, Callable[[], None]] = {"peak": peak_step}
                for v in variants:
                    learner = variant_learner(obs, v, dueling, seed)
                    steps[v] = lambda lr=learner, bt=batch: lr.update(bt)
                torch.manual_seed(seed)
                net = QNetwork(obs_shape(obs), NUM_ACTIONS, dueling=dueling)
                steps["bare"] = bare_step_fn(net, batch, cpu, "fp32", double_q=True)
                for fn in steps.values():  # warm-up: first calls, oneDNN's primitives, compilation
                    fn()
                    time_steps(fn, min(0.5, 0.1 * seconds), cpu)
                flops = {k: peak_flops if k == "peak" else count_flops(fn) for k, fn in steps.items()}
                times: dict[str, list[float]] = {k: [] for k in steps}
                for _ in range(int(rounds)):
                    for k, fn in steps.items():
                        n, elapsed = time_steps(fn, seconds / rounds, cpu)
                        times[k].append(elapsed / n)
                runs.append(_summary(int(t), int(b), flops, times))
    finally:
        torch.set_num_threads(threads_before)
    return {
        "benchmark": "learner_peak",
        "obs": obs,
        "dueling": dueling,
        "precision": "fp32",
        "matmul_n": int(matmul_n),
        "rounds": int(rounds),
        "seconds_each": float(seconds),
        "torch_version": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "runs": runs,
    }


def _summary(threads: int, batch_size: int, flops: dict[str, int], times: dict[str, list[float]]) -> dict:
    peak = np.array([flops["peak"] / s for s in times["peak"]])
    out: dict[str, Any] = {
        "threads": threads,
        "batch_size": batch_size,
        "peak_gflops": round(float(np.median(peak)) / 1e9, 2),
    }
    for k, per_round in times.items():
        if k == "peak":
            continue
        rate = np.array([flops[k] / s for s in per_round])
        out[k] = {
            "gflop_per_update": round(flops[k] / 1e9, 4),
            "ms": round(1000.0 * float(np.median(per_round)), 3),
            "gflops": round(float(np.median(rate)) / 1e9, 2),
            "fraction_of_peak": round(float(np.median(rate / peak)), 3),
        }
    return out
