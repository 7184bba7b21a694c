"""Decision latency of the greedy policy at batch 1 on one core: PyTorch beside its exported files.

For state (MLP) and pixel (Nature CNN) networks of the default architecture (dueling; a noisy
net is the same plain network once exported), one decision is one observation in, one action out:

- ``torch_module``: the plain ``QNetwork`` + argmax under ``torch.inference_mode`` on a tensor
  (the PyTorch module's own cost, the baseline);
- ``load_policy_act``: ``GreedyPolicy.act(obs)`` from a numpy observation to an int (what a
  Python user of ``load_policy`` pays);
- ``onnxruntime``: the ``apex-pong export --format onnx`` file in an onnxruntime session with one
  intra-op and one inter-op thread (skipped with a note when onnxruntime is not installed);
- ``torchscript``: the ``--format torchscript`` file.

One core: torch runs one thread, onnxruntime one intra-op thread, and the process is pinned to
one CPU (``--cpu``, Linux). Each figure is the median (and 90th percentile) over ``--repeats``
timed decisions after ``--warmup`` untimed ones, the ways taken in alternating blocks of 50 calls
(a busy spell of a shared machine then falls on all of them); weights come from ``--checkpoint`` when given
(only its obs type is timed) and are random otherwise (latency does not depend on them).
Targets (issue 13): state <= 50 us and pixels <= 1 ms a decision.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

TARGET_US = {"state": 50.0, "pixels": 1000.0}


def _time_interleaved(
    fns: dict[str, Callable[[], Any]], repeats: int, warmup: int, block: int = 50
) -> dict[str, dict[str, float]]:
    """Per-call times of every function, taken in alternating blocks of ``block`` calls, so that a
    busy spell of a shared machine falls on all of them alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {name: np.empty(repeats, dtype=np.float64) for name in fns}
    clock = time.perf_counter_ns
    for start in range(0, repeats, block):
        for name, fn in fns.items():
            out = times[name]
            for i in range(start, min(start + block, repeats)):
                t0 = clock()
                fn()
                out[i] = clock() - t0
    result = {}
    for name, ns in times.items():
        us = ns / 1e3
        result[name] = {
            "median_us": float(np.median(us)),
            "p90_us": float(np.percentile(us, 90)),
            "min_us": float(us.min()),
        }
    return result


def _random_policy(obs_type: str, seed: int) -> Any:
    import torch

    from apex_pong.agents.networks import QNetwork
    from apex_pong.config import TrainConfig
    from apex_pong.envs import RefractivePongEnv
    from apex_pong.policy.greedy import GreedyPolicy

    cfg = TrainConfig(obs=obs_type)
    env = RefractivePongEnv(**cfg.env_kwargs())
    shape = tuple(env.observation_space.shape)
    env.close()
    torch.manual_seed(seed)
    net = QNetwork(shape, 3, noisy=False, dueling=cfg.dueling, hidden=tuple(cfg.hidden))
    return GreedyPolicy(net, cfg.to_dict())


def _observation(policy: Any, seed: int) -> np.ndarray:
    from apex_pong.envs import RefractivePongEnv

    # the run's own stack: a pixels or state-positions policy may take another than the default
    env = RefractivePongEnv(obs_type=policy.obs_type, frame_stack=int(policy.config.get("frame_stack", 4)))
    obs, _ = env.reset(seed=seed)
    for _ in range(30):
        obs, *_ = env.step(1)
    env.close()
    return np.ascontiguousarray(obs)


def measure(policy: Any, repeats: int, warmup: int, seed: int = 0) -> dict[str, Any]:
    """Latency figures of one policy (see the module docstring)."""
    import torch

    from apex_pong.policy.export import export_policy_module, policy_module

    obs = _observation(policy, seed)
    x = torch.as_tensor(obs[None])
    module = policy_module(policy)  # a recurrent policy's also takes its state (zeros: a first step)
    args: tuple[Any, ...] = (x,)
    feed: dict[str, np.ndarray] = {"obs": obs[None]}
    if policy.recurrent:
        h0, c0 = policy.initial_state(1)
        args = (x, torch.from_numpy(h0), torch.from_numpy(c0))
        feed.update(h=h0, c=c0)

    def torch_call() -> int:
        with torch.inference_mode():
            return int(module(*args)[0][0])

    def first_act() -> int:  # a recurrent policy from a game's start, as the exported files are fed
        policy.reset()
        return policy.act(obs)

    target = TARGET_US["pixels" if policy.obs_type == "pixels" else "state"]  # state-positions: an MLP
    out: dict[str, Any] = {"obs_shape": list(policy.obs_shape), "target_us": target}
    fns: dict[str, Callable[[], Any]] = {"torch_module": torch_call}
    fns["load_policy_act"] = first_act
    with tempfile.TemporaryDirectory(prefix="apex-pong-bench-") as tmp:
        ts_path = Path(tmp) / "policy.pt"
        export_policy_module(module, policy, ts_path, "torchscript")
        scripted = torch.jit.load(str(ts_path))

        def ts_call() -> int:
            with torch.inference_mode():
                return int(scripted(*args)[0][0])

        fns["torchscript"] = ts_call
        try:
            import onnxruntime as ort
        except ImportError:
            out["onnxruntime"] = None
            out["onnxruntime_note"] = "onnxruntime is not installed (pip install 'apex-pong[export]')"
        else:
            onnx_path = Path(tmp) / "policy.onnx"
            export_policy_module(module, policy, onnx_path, "onnx")
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            opts.inter_op_num_threads = 1
            opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            session = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
            actions = session.run(["action"], feed)[0]
            assert int(actions[0]) == first_act(), "the exported policy picked another action"
            fns["onnxruntime"] = lambda: session.run(["action"], feed)
            out["onnxruntime_version"] = ort.__version__
        out.update(_time_interleaved(fns, repeats, warmup))
    best = min(v["median_us"] for k, v in out.items() if isinstance(v, dict) and "median_us" in v)
    out["best_median_us"] = best
    out["meets_target"] = best <= out["target_us"]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``apex-pong bench policy``: decision latency at batch 1 on one core, state and pixels."""
    from apex_pong.bench.parsing import OneLineParser  # usage errors: one line, exit 2

    parser: argparse.ArgumentParser = OneLineParser(
        prog="apex-pong bench policy", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--obs", choices=["state", "pixels", "both"], default="both")
    parser.add_argument("--checkpoint", metavar="RUN", help="time this run's policy (its obs type only)")
    parser.add_argument("--repeats", type=int, default=2000, help="timed decisions per figure")
    parser.add_argument("--warmup", type=int, default=200, help="untimed decisions first")
    parser.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: the last allowed)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(list(argv) if argv is not None else None)

    def fail(message: str) -> int:
        print(f"apex-pong bench policy: error: {message}", file=sys.stderr)
        return 2

    if args.repeats < 1:
        return fail(f"repeats={args.repeats} is out of range; allowed: >= 1")
    if args.warmup < 0:
        return fail(f"warmup={args.warmup} is out of range; allowed: >= 0")
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    cpu = args.cpu if args.cpu is not None else (allowed[-1] if allowed else None)
    if allowed and cpu not in allowed:
        return fail(f"cpu={args.cpu} is not allowed; allowed: one of {allowed}")
    policies: dict[str, Any] = {}
    if args.checkpoint:
        from apex_pong.policy.greedy import load_policy

        try:
            policy = load_policy(args.checkpoint)
        except ValueError as exc:
            return fail(str(exc).splitlines()[0])
        policies[policy.obs_type] = policy
    else:
        for obs_type in ("state", "pixels") if args.obs == "both" else (args.obs,):
            policies[obs_type] = _random_policy(obs_type, args.seed)

    import torch

    torch.set_num_threads(1)
    if cpu is not None and allowed:
        os.sched_setaffinity(0, {cpu})
    result: dict[str, Any] = {
        "benchmark": "policy_latency",
        "batch": 1,
        "threads": 1,
        "cpu": cpu,
        "repeats": args.repeats,
        "torch_version": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "checkpoint": args.checkpoint,
    }
    for obs_type, policy in policies.items():
        result[obs_type] = measure(policy, args.repeats, args.warmup, args.seed)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        for obs_type in policies:
            r = result[obs_type]
            cells = [
                f"{name} {r[name]['median_us']:.1f} us"
                for name in ("torch_module", "load_policy_act", "torchscript", "onnxruntime")
                if r.get(name)
            ]
            verdict = "meets" if r["meets_target"] else "misses"
            print(f"{obs_type}: {', '.join(cells)} (median; {verdict} the {r['target_us']:.0f} us target)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
