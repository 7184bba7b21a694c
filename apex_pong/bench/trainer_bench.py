"""Sequential trainer throughput beside Stable-Baselines3 DQN, measured in the same run.

Both train on state observations of the baseline medium with the same batch size, replay ratio
(``--samples-per-insert``, as ``apex-pong train`` names it: SB3's ``train_freq`` is batch size /
ratio env steps per gradient step), replay size, learning start and MLP (256, 256), for the same
number of env steps, and report env steps per second including learning. SB3 is what a
user would pick instead (docs/reference.md, peer figures: `DQN(policy, env, buffer_size=50000,
learning_starts=1000, train_freq=4, batch_size=32)`); it needs the optional `bench` extra (`pip install
stable-baselines3`), and without it only apex-pong's figures are printed.

apex-pong runs twice: with SB3's algorithm (``same_algorithm``: uniform replay, 1-step targets, no
dueling head, the max target instead of double Q, the target network every 10,000 env steps:
the headline ratio, like for like) and with its own defaults (``defaults``: prioritized replay,
3-step double Q, dueling: more work per update than SB3 does, reported beside it).
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

from apex_pong.bench.parsing import OneLineParser

# What Stable-Baselines3's DQN computes, in apex-pong's settings (its defaults, 2.x docs).
SB3_ALGORITHM: dict[str, Any] = {"prioritized": False, "n_step": 1, "dueling": False, "double_q": False}


def run_apex_pong(
    env_steps: int,
    batch_size: int,
    samples_per_insert: float,
    envs: int,
    seed: int,
    same_algorithm_as_sb3: bool = True,
    *,
    obs: str = "state",
    algo: str = "dqn",
    num_actors: int = 0,
    precision: str = "fp32",
) -> dict[str, Any]:
    import torch

    from apex_pong.api import prepare_run, run_training
    from apex_pong.config import TrainConfig

    threads = torch.get_num_threads()
    algorithm = dict(SB3_ALGORITHM) if same_algorithm_as_sb3 else {}
    if same_algorithm_as_sb3:  # SB3 copies its target every 10,000 env steps
        algorithm["target_update_interval"] = max(1, round(10_000 * samples_per_insert / batch_size))
    with tempfile.TemporaryDirectory(prefix="apex-bench-") as tmp:
        # Ape-X: the same replay ratio (samples_per_insert, below) on N actors.
        extra: dict[str, Any] = {"num_actors": num_actors} if num_actors else {}
        cfg = TrainConfig(
            **algorithm,
            **extra,
            algo=algo,
            obs=obs,
            precision=precision,
            envs=envs,
            env_steps=env_steps,
            batch_size=batch_size,
            samples_per_insert=samples_per_insert,
            replay_capacity=50_000 if obs == "state" else 20_000,
            learning_starts=1000,
            seed=seed,
            run_dir=f"{tmp}/run",
            metrics_port=0,
            eval_episodes=0,
            eval_interval=0,
            checkpoint_interval=10**9,
            progress=False,
        ).validate()
        run = prepare_run(cfg)
        t0 = time.perf_counter()
        summary = run_training(run)
        seconds = time.perf_counter() - t0
    torch.set_num_threads(threads)
    return {
        "algo": algo,
        "obs": obs,
        "num_actors": num_actors,
        "precision": precision,
        "env_steps": summary["env_steps"],
        "learner_updates": summary["learner_updates"],
        "learner_busy_fraction": (summary.get("learner") or {}).get("busy_fraction"),
        "seconds": seconds,
        "env_steps_per_s": summary["env_steps"] / seconds,
        "envs": envs,
        "algorithm": {key: getattr(cfg, key) for key in (*SB3_ALGORITHM, "target_update_interval")},
    }


# Untimed env steps of each warm-up run: past learning_starts (1,000), so a few updates run too.
WARM_UP_ENV_STEPS = 1_200


def warm_up(algos: Sequence[str], envs: int, seed: int) -> float:
    """Pay this process's one-time costs before anything is timed; returns the seconds spent.

    The first run in a process pays for more than its training: the first torch optimizer
    imports ``torch._dynamo`` (1.2-2.6 s on the 2-core VM of ``benchmarks/README.md``), and the
    first calls of many modules load and compile them. Timed as part of the first run (DQN in
    ``--noisy-vs-dqn``, apex-pong before SB3, whose optimizer is made before its clock starts),
    they slowed that run alone. A short untimed run of each algorithm (state, sequential) takes
    them out of every figure.
    """
    t0 = time.perf_counter()
    for algo in algos:
        run_apex_pong(WARM_UP_ENV_STEPS, 32, 8.0, envs, seed, same_algorithm_as_sb3=False, algo=algo)
    return time.perf_counter() - t0


def run_sb3(
    env_steps: int, batch_size: int, train_freq: int, seed: int, obs: str = "state"
) -> dict[str, Any] | None:
    try:
        from stable_baselines3 import DQN
    except ImportError:
        return None
    import torch

    from apex_pong.config import TrainConfig
    from apex_pong.envs import RefractivePongEnv
    from apex_pong.training.sequential import learner_threads

    # SB3's own default is all cores. For fairness it gets the threads apex-pong's sequential
    # learner takes: one for the state MLP, all for the CNN.
    threads = torch.get_num_threads()
    torch.set_num_threads(learner_threads(TrainConfig(obs=obs)))
    env = RefractivePongEnv(obs_type=obs)
    model = DQN(
        "MlpPolicy" if obs == "state" else "CnnPolicy",
        env,
        buffer_size=50_000 if obs == "state" else 20_000,
        learning_starts=1000,
        train_freq=train_freq,
        batch_size=batch_size,
        policy_kwargs={"net_arch": [256, 256]} if obs == "state" else None,
        device="cpu",
        seed=seed,
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=env_steps)
    seconds = time.perf_counter() - t0
    torch.set_num_threads(threads)
    return {"env_steps": env_steps, "seconds": seconds, "env_steps_per_s": env_steps / seconds}


def run_noisy_vs_dqn(
    env_steps: int,
    batch_size: int,
    samples_per_insert: float,
    envs: int,
    seed: int,
    rounds: int = 2,
    num_actors: int = 0,
) -> dict[str, Any]:
    """apex-pong's defaults with ``--algo dqn`` and ``--algo noisy`` (state), alternating runs of
    the same settings: env steps/s of each and noisy over DQN (median of the per-round ratios:
    with an even number of rounds, the mean of the middle two)."""
    runs: dict[str, list[dict[str, Any]]] = {"dqn": [], "noisy": []}
    for _ in range(rounds):
        for algo in ("dqn", "noisy"):
            runs[algo].append(
                run_apex_pong(
                    env_steps,
                    batch_size,
                    samples_per_insert,
                    envs,
                    seed,
                    same_algorithm_as_sb3=False,
                    algo=algo,
                    num_actors=num_actors,
                )
            )
    ratios = [n["env_steps_per_s"] / d["env_steps_per_s"] for d, n in zip(runs["dqn"], runs["noisy"])]
    return {
        "benchmark": "noisy_vs_dqn",
        "num_actors": num_actors,
        "settings": {
            "batch_size": batch_size,
            "samples_per_insert": samples_per_insert,
            "env_steps": env_steps,
            "envs": envs,
        },
        "dqn_env_steps_per_s": [round(r["env_steps_per_s"], 1) for r in runs["dqn"]],
        "noisy_env_steps_per_s": [round(r["env_steps_per_s"], 1) for r in runs["noisy"]],
        "ratio_noisy_over_dqn": round(statistics.median(ratios), 3),
        "per_round_ratios": [round(r, 3) for r in ratios],
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``apex-pong bench trainer``: env steps/s of both trainers, with the ratio."""
    parser = OneLineParser(prog="apex-pong bench trainer", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--env-steps",
        type=int,
        default=30_000,
        metavar="N",
        help="env steps each trainer runs (default: 30000)",
    )
    parser.add_argument("--batch-size", type=int, default=32, metavar="N", help="learner batch (default: 32)")
    parser.add_argument(
        "--samples-per-insert",
        type=float,
        default=8.0,
        metavar="X",
        help="replay ratio, as apex-pong train names it: transitions sampled per inserted one (SB3: "
        "train_freq = batch size / this env steps per gradient step; default: 8, SB3's train_freq 4 "
        "at batch 32)",
    )
    parser.add_argument(
        "--envs", type=int, default=8, metavar="N", help="games in apex-pong's vector env (default: 8)"
    )
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed of both (default: 0)")
    parser.add_argument("--no-sb3", action="store_true", help="skip Stable-Baselines3")
    parser.add_argument("--obs", choices=("state", "pixels"), default="state", help="observations (network)")
    parser.add_argument("--num-actors", type=int, default=0, help="0: sequential; N: Ape-X with N actors")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="apex-pong's learner")
    parser.add_argument(
        "--noisy-vs-dqn", action="store_true", help="instead: apex-pong noisy against dqn, alternating runs"
    )
    parser.add_argument("--rounds", type=int, default=2, help="--noisy-vs-dqn: runs of each")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(list(argv) if argv is not None else None)

    def fail(message: str) -> int:
        print(f"apex-pong bench trainer: error: {message}", file=sys.stderr)
        return 2

    for name in ("env_steps", "batch_size", "envs"):
        if getattr(args, name) < 1:
            return fail(f"{name}={getattr(args, name)} is out of range; allowed: >= 1")
    if args.samples_per_insert <= 0:
        return fail(f"samples_per_insert={args.samples_per_insert:g} is out of range; allowed: > 0")
    train_freq = args.batch_size / args.samples_per_insert  # SB3's: env steps per gradient step
    if not (args.no_sb3 or args.noisy_vs_dqn) and (train_freq < 1 or train_freq != int(train_freq)):
        return fail(
            f"samples_per_insert={args.samples_per_insert:g} is invalid beside SB3; allowed: a ratio that "
            "makes batch_size / samples_per_insert a whole number of env steps >= 1 (or --no-sb3)"
        )
    if args.num_actors < 0 or args.rounds < 1:
        print("apex-pong bench trainer: error: num_actors >= 0 and rounds >= 1 required", file=sys.stderr)
        return 2
    common = (args.env_steps, args.batch_size, args.samples_per_insert, args.envs, args.seed)
    algos = ("dqn", "noisy") if args.noisy_vs_dqn else ("dqn",)
    # In-process (sequential) runs share this process's one-time costs; Ape-X runs start their
    # learner and actors in processes of their own each time, alike for every run.
    warm_up_s = warm_up(algos, args.envs, args.seed) if args.num_actors == 0 else 0.0
    if args.noisy_vs_dqn:
        res = run_noisy_vs_dqn(*common, rounds=args.rounds, num_actors=args.num_actors)
        res["warm_up_s"] = round(warm_up_s, 2)
        print(
            json.dumps(res)
            if args.json
            else (
                f"noisy {res['noisy_env_steps_per_s']} vs dqn {res['dqn_env_steps_per_s']} env steps/s: "
                f"noisy/dqn {res['ratio_noisy_over_dqn']:.2f}"
            )
        )
        return 0
    mode = {"obs": args.obs, "num_actors": args.num_actors, "precision": args.precision}
    ours = run_apex_pong(*common, same_algorithm_as_sb3=True, **mode)
    sb3 = (
        None
        if args.no_sb3
        else run_sb3(args.env_steps, args.batch_size, int(train_freq), args.seed, obs=args.obs)
    )
    defaults = run_apex_pong(*common, same_algorithm_as_sb3=False, **mode)
    result: dict[str, Any] = {
        "benchmark": "trainer",
        "settings": {
            "batch_size": args.batch_size,
            "samples_per_insert": args.samples_per_insert,
            "sb3_train_freq": None if args.no_sb3 else int(train_freq),
            "env_steps": args.env_steps,
            **mode,
        },
        "apex_pong": ours,
        "apex_pong_defaults": defaults,
        "sb3": sb3,
        "warm_up_s": round(warm_up_s, 2),
    }
    if sb3:
        result["ratio_env_steps_per_s"] = ours["env_steps_per_s"] / sb3["env_steps_per_s"]
        result["ratio_defaults_env_steps_per_s"] = defaults["env_steps_per_s"] / sb3["env_steps_per_s"]
    if args.json:
        print(json.dumps(result))
    else:
        line = (
            f"apex-pong {ours['env_steps_per_s']:,.0f} env steps/s with SB3's algorithm, "
            f"{defaults['env_steps_per_s']:,.0f} with its defaults"
        )
        if sb3:
            line += (
                f"; SB3 {sb3['env_steps_per_s']:,.0f} env steps/s; ratios "
                f"{result['ratio_env_steps_per_s']:.2f}x / {result['ratio_defaults_env_steps_per_s']:.2f}x"
            )
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
