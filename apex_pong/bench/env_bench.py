"""Environment throughput: refractive Pong (single, made, vector) against ALE Pong with DQN
preprocessing, measured in the same run with random actions.

``apex-pong bench env [--seconds S] [--no-ale] [--json]`` (or ``python -m
apex_pong.bench.env_bench``, or ``benchmarks/env_throughput.py``) prints the figures, with
``--json`` as one JSON object. Every case is measured in
``ROUNDS`` interleaved rounds and reports its best round, so a burst of load from elsewhere on
the machine hits all cases alike instead of one; ``ratio_to_ale`` compares with the ALE case of
the same run. Steps count env steps (K per vector step); resets on episode end are included.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from apex_pong.bench.parsing import OneLineParser

ROUNDS = 3
VECTOR_SIZES = (16, 64)

# The targets on a 2-core machine (ALE with DQN preprocessing ~2,200 steps/s there).
TARGETS = {
    "single_pixels_raw": ("ratio_to_ale", 30.0),
    "single_state_raw": ("steps_per_s", 100_000.0),
    "vector_pixels_k64": ("ratio_to_ale", 50.0),
}


def _single_runner(env: Any, seed: int) -> Callable[[float], tuple[int, float]]:
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, 3, 1 << 16).tolist()

    def run(seconds: float) -> tuple[int, float]:
        n = 0
        step, reset = env.step, env.reset
        t0 = time.perf_counter()
        end = t0 + seconds
        while True:
            for a in actions[(n & 0xFFFF) : (n & 0xFFFF) + 256]:
                _, _, terminated, truncated, _ = step(a)
                if terminated or truncated:
                    reset()
            n += 256
            now = time.perf_counter()
            if now >= end:
                return n, now - t0

    return run


def _vector_runner(env: Any, seed: int) -> Callable[[float], tuple[int, float]]:
    env.reset(seed=seed)
    k = env.num_envs
    actions = np.random.default_rng(seed).integers(0, 3, (256, k))

    def run(seconds: float) -> tuple[int, float]:
        n = 0
        t0 = time.perf_counter()
        end = t0 + seconds
        while True:
            for i in range(16):
                env.step(actions[(n + i) & 0xFF])
            n += 16
            now = time.perf_counter()
            if now >= end:
                return n * k, now - t0

    return run


def _ale_env() -> Any | None:
    """ALE Pong-v5 with the DQN preprocessing, or None when ale-py is not installed."""
    try:
        import ale_py
        import gymnasium as gym
        from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation
    except ImportError:
        return None
    gym.register_envs(ale_py)
    env = gym.make("ALE/Pong-v5", frameskip=1)
    env = AtariPreprocessing(env, frame_skip=4, screen_size=84, grayscale_obs=True)
    return FrameStackObservation(env, stack_size=4)


def _cases(include_ale: bool) -> dict[str, Callable[[float], tuple[int, float]]]:
    import gymnasium as gym

    from apex_pong.envs import ENV_ID, RefractivePongEnv
    from apex_pong.envs.vector import RefractivePongVectorEnv

    cases = {
        "single_pixels_raw": _single_runner(RefractivePongEnv(obs_type="pixels"), 0),
        "single_pixels_make": _single_runner(gym.make(ENV_ID, obs_type="pixels"), 0),
        "single_state_raw": _single_runner(RefractivePongEnv(obs_type="state"), 0),
        "single_state_make": _single_runner(gym.make(ENV_ID, obs_type="state"), 0),
    }
    for k in VECTOR_SIZES:
        for obs_type in ("pixels", "state"):
            vec = RefractivePongVectorEnv(k, obs_type=obs_type)
            cases[f"vector_{obs_type}_k{k}"] = _vector_runner(vec, 0)
    if include_ale:
        ale = _ale_env()
        if ale is not None:
            cases["ale_pong_dqn"] = _single_runner(ale, 0)
    return cases


def run_env_benchmark(seconds_per_case: float = 2.0, include_ale: bool = True) -> dict:
    """Measure every case for about ``seconds_per_case`` seconds; return the figures as a dict.

    Keys: ``cases`` (name -> ``steps_per_s``, ``steps``, ``seconds``, and ``ratio_to_ale`` when
    ALE ran), ``ale`` (whether it ran), ``targets`` (name -> metric, threshold, met), and
    ``machine``.
    """
    if seconds_per_case <= 0:
        raise ValueError(f"seconds_per_case={seconds_per_case!r} is out of range; allowed: > 0")
    cases = _cases(include_ale)
    best: dict[str, dict[str, float]] = {}
    per_round = seconds_per_case / ROUNDS
    for run in cases.values():  # warm-up: caches, first chunk allocations
        run(min(0.05, per_round))
    for _ in range(ROUNDS):
        for name, run in cases.items():
            steps, secs = run(per_round)
            rate = steps / secs
            if name not in best or rate > best[name]["steps_per_s"]:
                best[name] = {"steps_per_s": round(rate, 1), "steps": steps, "seconds": round(secs, 4)}
    ale = best.get("ale_pong_dqn")
    if ale:
        for fig in best.values():
            fig["ratio_to_ale"] = round(fig["steps_per_s"] / ale["steps_per_s"], 2)
    targets = {}
    for name, (metric, threshold) in TARGETS.items():
        value = best[name].get(metric)
        targets[name] = {
            "metric": metric,
            "threshold": threshold,
            "value": value,
            "met": None if value is None else bool(value >= threshold),
        }
    return {
        "benchmark": "env_throughput",
        "seconds_per_case": seconds_per_case,
        "rounds": ROUNDS,
        "ale": ale is not None,
        "cases": best,
        "targets": targets,
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "numpy": np.__version__,
        },
    }


def result_text(result: dict[str, Any]) -> str:
    """The figures for people: one line a case (env steps/s, the ratio to ALE), then the targets."""
    lines = []
    for name, fig in result["cases"].items():
        ratio = f"  {fig['ratio_to_ale']:.2f}x ALE" if "ratio_to_ale" in fig else ""
        lines.append(f"{name:<22} {fig['steps_per_s']:>12,.0f} env steps/s{ratio}")
    if not result["ale"]:
        lines.append("(no ALE Pong: pip install 'apex-pong[bench]' for the ratios)")
    for name, target in result["targets"].items():
        met = {True: "met", False: "missed", None: "not measured"}[target["met"]]
        lines.append(f"target {name}: {target['metric']} >= {target['threshold']:g}: {met}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``apex-pong bench env``: the figures as text, or with ``--json`` as one JSON object."""
    parser = OneLineParser(
        prog="apex-pong bench env", description=__doc__.split("\n\n")[0].replace("\n", " ")
    )
    parser.add_argument("--seconds", type=float, default=2.0, help="seconds per case (default: 2)")
    parser.add_argument("--no-ale", action="store_true", help="skip the ALE Pong comparison")
    parser.add_argument("--json", action="store_true", help="print one JSON object (default: a short text)")
    args = parser.parse_args(argv)
    if args.seconds <= 0:
        parser.error(f"--seconds={args.seconds} is out of range; allowed: > 0")
    result = run_env_benchmark(args.seconds, include_ale=not args.no_ale)
    print(json.dumps(result, indent=2) if args.json else result_text(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
