"""Actors benchmark (`apex-pong bench actors`): Ape-X throughput on Ray for N = 1, 2, 4, ... actors.

This module owns ``run_actors_benchmark`` and ``main``. In one local Ray session (loopback, as the
runner starts it) it measures two things, because on a small machine they compete for the same
cores and one number would hide which part is short:

1. **Acting** (``acting``: one row per N): N real actors and one replay shard, with an idle
   learner that only serves weights. Per N: ``env_steps_per_s`` (all actors, chunks finished in
   the window), ``inserts_per_s`` (transitions the shard stored, its own counter),
   ``scaling_vs_first``, and ``ray_call_share`` per actor: time in Ray calls (``.remote()``
   submissions, ``future.result()``/``ray.get`` waits for adds and weight pulls) over its wall
   time, as :class:`~apex_pong.apex.actor_transport.RayActorTransport` times it (mean and max), with the
   submission part and the packing of batches (our code, not Ray's) beside it.
2. **Learner** (``learner``): the learner's updates/s at ``--batch-size`` on a prefilled shard,
   alone (``solo``, before and after the rest) and while one unthrottled actor runs
   (``with_one_actor``); ``kept`` is their ratio. Both use the run's CPU placement
   (``--pin-cpus auto``, :mod:`apex_pong.apex.placement`): the shard and the actor pinned off
   the CPU kept for the learner; the learner itself unpinned.

``--with-learner`` adds rows of N actors with the learner training beside them (the training
layout; on 2 cores the actors then share one core); its row for one actor is ``with_one_actor``'s
window, measured once. The rate limiter is off
(``samples_per_insert 0``): this measures capacity, not a ratio. Machines are shared and noisy:
compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from apex_pong.bench.parsing import OneLineParser
from apex_pong.config import TrainConfig

__all__ = ["main", "run_actors_benchmark"]


def _parse_counts(text: str) -> list[int]:
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--num-actors={text!r} is invalid; allowed: e.g. 1,2,4") from None
    if not counts or any(c < 1 for c in counts):
        raise argparse.ArgumentTypeError(f"--num-actors={text!r} is invalid; allowed: integers >= 1")
    return counts


def _random_batch(n: int, dim: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "obs": rng.standard_normal((n, dim)).astype(np.float32),
        "next_obs": rng.standard_normal((n, dim)).astype(np.float32),
        "action": rng.integers(0, 3, n),
        "reward": rng.standard_normal(n).astype(np.float32),
        "discount": np.full(n, 0.97, np.float32),
        "priority": np.ones(n, np.float32),
    }


class _Bench:
    def __init__(self, cfg: TrainConfig, learner_threads: int, pin_cpus: str) -> None:
        from apex_pong.apex.placement import cpu_plan
        from apex_pong.envs import RefractivePongEnv

        self.cfg = cfg
        self.cfg_dict = cfg.to_dict()
        probe = RefractivePongEnv(**cfg.env_kwargs())
        self.obs_shape = tuple(int(d) for d in probe.observation_space.shape)
        probe.close()
        self.learner_threads = learner_threads
        self.plan = cpu_plan(pin_cpus, learner_threads)

    def _cpus(self, role: str, with_learner: bool) -> list[int] | None:
        """The CPU set of a process: the run's plan when the learner trains, else anywhere."""
        if not with_learner or self.plan is None:
            return None
        return self.plan[role]

    def _shard_and_learner(self, with_learner: bool = True) -> tuple[Any, Any]:
        import ray

        from apex_pong.apex.learner import apex_learner_class
        from apex_pong.apex.replay_actor import replay_shard_actor

        others = self._cpus("others", with_learner)
        shard = replay_shard_actor().remote(self.cfg_dict, self.obs_shape, 0, others)
        pixels = len(self.obs_shape) > 1
        if not pixels:  # state: random transitions of the right shape fill it at once
            rng = np.random.default_rng(0)
            for _ in range(max(1, self.cfg.learning_starts // 1000)):
                ray.get(shard.add.remote(_random_batch(1000, self.obs_shape[0], rng)))
        # Without a training learner the actors still pull weights: from one that never starts.
        learner = apex_learner_class(1.0 if with_learner else 0.0).remote(
            self.cfg_dict, self.obs_shape, 3, [shard], None, self.learner_threads
        )
        ray.get(learner.ping.remote())
        if pixels and with_learner:  # a pixel shard keeps frames and references: real ones
            self._fill(shard, learner, others)
        return shard, learner

    def _fill(self, shard: Any, learner: Any, cpus: list[int] | None) -> None:
        """Play real games into ``shard`` until it holds ``learning_starts`` transitions, so the
        learner trains from the first second of a window (before the timing starts)."""
        import ray

        from apex_pong.apex.actor import apex_actor_class

        filler = apex_actor_class(0.01, max_restarts=0).remote(self.cfg_dict, 0, 1, shard, learner, cpus)
        try:
            while (short := self.cfg.learning_starts - int(ray.get(shard.stats.remote())["size"])) > 0:
                ray.get(filler.run_chunk.remote(min(2000, short + self.cfg.envs * self.cfg.n_step)))
                ray.get(filler.flush.remote())
        finally:
            ray.kill(filler)

    def solo(self, seconds: float, warmup: float) -> float:
        """The learner's updates/s with no actors (a prefilled shard, the same batch size)."""
        import ray

        shard, learner = self._shard_and_learner()
        ray.get(learner.start.remote())
        time.sleep(warmup)
        u0, t0 = ray.get(learner.stats.remote())["num_updates"], time.perf_counter()
        time.sleep(seconds)
        u1, t1 = ray.get(learner.stats.remote())["num_updates"], time.perf_counter()
        ray.get(learner.stop.remote())
        ray.kill(learner)
        ray.kill(shard)
        return (u1 - u0) / (t1 - t0)

    def with_actors(self, n: int, seconds: float, warmup: float, with_learner: bool) -> dict[str, Any]:
        import ray

        from apex_pong.apex.actor import apex_actor_class

        shard, learner = self._shard_and_learner(with_learner)
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        actor_cpus = max(0.01, min(1.0, (cpus - (1.0 if with_learner else 0.0)) / n))
        cls = apex_actor_class(actor_cpus)
        actor_set = self._cpus("others", with_learner)
        actors = [cls.remote(self.cfg_dict, i, n, shard, learner, actor_set) for i in range(n)]
        ray.get([a.ping.remote() for a in actors])
        if with_learner:
            ray.get(learner.start.remote())
        chunk = 2000
        refs = {a.run_chunk.remote(chunk): i for i, a in enumerate(actors)}
        t_start = time.perf_counter()
        window: tuple[float, float] | None = None
        steps = 0
        keys = ("ray_seconds", "submit_seconds", "pack_seconds", "wall_seconds")
        timers = {key: np.zeros(n) for key in keys}
        marks: dict[str, Any] = {}
        first: dict[int, tuple[int, int]] = {}  # (transitions, batches) sent, cumulative
        last: dict[int, tuple[int, int]] = {}
        before: dict[int, tuple[int, int]] = {}
        targets: list[int] = []
        while True:
            now = time.perf_counter()
            if window is None and now - t_start >= warmup:
                window = (now, now + seconds)
                marks["inserts"] = ray.get(shard.stats.remote())["inserts"]
                marks["updates"] = ray.get(learner.stats.remote())["num_updates"]
            if window is not None and now >= window[1]:
                break
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.1)
            for ref in ready:
                i = refs.pop(ref)
                res = ray.get(ref)
                if window is None:  # warm-up: where each actor's counters stood before the window
                    before[i] = (res["transitions_sent"], res["batches_sent"])
                else:
                    steps += res["steps"]
                    for key, acc in timers.items():
                        acc[i] += res.get(key, 0.0)
                    sent = (res["transitions_sent"], res["batches_sent"])
                    # From the last warm-up result (or the actor's start): one slow chunk in the
                    # window still counts its calls.
                    first.setdefault(i, before.get(i, (0, 0)))
                    last[i] = sent
                    targets.append(res["batch_target"])
                refs[actors[i].run_chunk.remote(chunk)] = i
        t_end = time.perf_counter()
        inserts = ray.get(shard.stats.remote())["inserts"] - marks["inserts"]
        updates = ray.get(learner.stats.remote())["num_updates"] - marks["updates"]
        placement = ray.get(actors[0].placement.remote())
        elapsed = t_end - window[0]
        wall = np.maximum(timers["wall_seconds"], 1e-9)
        share = timers["ray_seconds"] / wall
        for a in actors:
            ray.kill(a)
        for h in (learner, shard):
            ray.kill(h)
        return {
            "num_actors": n,
            "actor_cpus": actor_cpus,
            "actor_cpu_set": placement["cpus"],
            "env_steps_per_s": steps / elapsed,
            "inserts_per_s": inserts / elapsed,
            "learner_updates_per_s": updates / elapsed if with_learner else None,
            "ray_call_share_mean": float(share.mean()),
            "ray_call_share_max": float(share.max()),
            "submit_share_mean": float((timers["submit_seconds"] / wall).mean()),
            "pack_share_mean": float((timers["pack_seconds"] / wall).mean()),
            # Transitions per replay call in the window (the batch grows while Ray takes too long).
            "mean_batch": sum(last[i][0] - first[i][0] for i in last)
            / max(1, sum(last[i][1] - first[i][1] for i in last)),
            "batch_target_max": max(targets) if targets else None,
            "window_s": elapsed,
        }


def _add_scaling(rows: list[dict[str, Any]], solo: float | None = None) -> None:
    base = rows[0]["env_steps_per_s"] if rows else 0.0
    for row in rows:
        row["scaling_vs_first"] = row["env_steps_per_s"] / base if base else None
        if solo and row.get("learner_updates_per_s") is not None:
            row["learner_kept"] = row["learner_updates_per_s"] / solo


def run_actors_benchmark(
    counts: Sequence[int] = (1, 2, 4),
    envs: int = 8,
    seconds: float = 15.0,
    warmup: float = 5.0,
    batch_size: int = 256,
    actor_batch: int = 50,
    actor_ray_budget: float = 0.05,
    learner_threads: int = 1,
    with_learner: bool = False,
    obs: str = "state",
    actor_nice: int = 0,
    pin_cpus: str = "auto",
    learning_starts: int | None = None,
) -> dict[str, Any]:
    """Run the benchmark in a local Ray session (started and shut down here); returns the figures.

    ``learning_starts`` (default: the larger of the batch and 5,000) is what the shard holds
    before the learner trains; it is filled before any window is timed (pixels: by a real actor).
    """
    import ray

    from apex_pong.apex.session import start_ray

    cfg = TrainConfig(
        obs=obs,
        envs=envs,
        batch_size=batch_size,
        actor_batch=actor_batch,
        actor_ray_budget=actor_ray_budget,
        samples_per_insert=0.0,
        num_actors=1,  # Ape-X settings (the bench starts its own actor counts)
        learning_starts=max(batch_size, 5000) if learning_starts is None else learning_starts,
        replay_capacity=200_000,
        metrics_port=0,
        actor_nice=actor_nice,
        pin_cpus=pin_cpus,
    ).validate()
    started = start_ray(num_cpus=os.cpu_count() or 1)
    try:
        bench = _Bench(cfg, learner_threads, pin_cpus)
        acting = [bench.with_actors(n, seconds, warmup, with_learner=False) for n in counts]
        solo_before = bench.solo(seconds, warmup)
        one = bench.with_actors(1, seconds, warmup, with_learner=True)
        # One actor beside the training learner is the same setting as ``one``: measured once.
        training = (
            [dict(one) if n == 1 else bench.with_actors(n, seconds, warmup, True) for n in counts]
            if with_learner
            else []
        )
        solo_after = bench.solo(seconds, warmup)
    finally:
        if started:
            ray.shutdown()
    solo = (solo_before + solo_after) / 2
    _add_scaling(acting)
    _add_scaling(training, solo)
    with_one = one["learner_updates_per_s"]
    return {
        "benchmark": "actors",
        "obs": obs,
        "envs_per_actor": envs,
        "actor_batch": actor_batch,
        "actor_ray_budget": actor_ray_budget,
        "learner_batch_size": batch_size,
        "learner_threads": learner_threads,
        "actor_nice": actor_nice,
        "pin_cpus": pin_cpus,
        "cpu_plan": bench.plan,
        "cpus": os.cpu_count(),
        "acting": acting,
        "learner": {
            "solo_updates_per_s": solo,
            "solo_updates_per_s_before_after": [solo_before, solo_after],
            "with_one_actor_updates_per_s": with_one,
            "kept": with_one / solo if solo else None,
            "one_actor": one,
        },
        "with_learner": training,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(prog="apex-pong bench actors", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--num-actors", type=_parse_counts, default=[1, 2, 4], metavar="N,N", help="default 1,2,4"
    )
    parser.add_argument("--envs", type=int, default=8, help="games per actor (default 8)")
    parser.add_argument(
        "--seconds", type=float, default=15.0, help="measured window per setting (default 15)"
    )
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds before each window (default 5)")
    parser.add_argument("--batch-size", type=int, default=256, help="learner batch (default 256)")
    parser.add_argument("--actor-batch", type=int, default=50, help="transitions per replay add (default 50)")
    parser.add_argument(
        "--actor-ray-budget",
        type=float,
        default=0.05,
        help="Ray share above which actors grow their batches (default 0.05; 0: fixed batches)",
    )
    parser.add_argument(
        "--learner-threads", type=int, default=1, help="torch threads of the learner (default 1)"
    )
    parser.add_argument(
        "--with-learner",
        action="store_true",
        help="also run every N with the learner training beside the actors (the training layout)",
    )
    parser.add_argument("--actor-nice", type=int, default=0, help="niceness of actor processes (default 0)")
    parser.add_argument(
        "--pin-cpus", choices=["auto", "off"], default="auto", help="CPU placement when the learner trains"
    )
    parser.add_argument("--obs", choices=["state", "pixels"], default="state")
    parser.add_argument("--json", action="store_true", help="print JSON only")
    args = parser.parse_args(argv)
    for name in ("envs", "batch_size", "actor_batch", "learner_threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} is out of range; allowed: >= 1")
    if args.seconds <= 0 or args.warmup < 0:
        parser.error("--seconds must be > 0 and --warmup >= 0")
    result = run_actors_benchmark(
        args.num_actors,
        envs=args.envs,
        seconds=args.seconds,
        warmup=args.warmup,
        batch_size=args.batch_size,
        actor_batch=args.actor_batch,
        actor_ray_budget=args.actor_ray_budget,
        learner_threads=args.learner_threads,
        with_learner=args.with_learner,
        obs=args.obs,
        actor_nice=args.actor_nice,
        pin_cpus=args.pin_cpus,
    )
    if args.json:
        print(json.dumps(result, sort_keys=True))
        return 0
    for row in result["acting"]:
        print(
            f"acting N={row['num_actors']}: {row['env_steps_per_s']:.0f} env steps/s "
            f"(x{row['scaling_vs_first']:.2f}), {row['inserts_per_s']:.0f} inserts/s, "
            f"Ray calls {100 * row['ray_call_share_mean']:.1f}% of actor time, "
            f"{row['mean_batch']:.0f} transitions per call"
        )
    lrn = result["learner"]
    print(
        f"learner at batch {args.batch_size}: {lrn['solo_updates_per_s']:.0f} updates/s alone, "
        f"{lrn['with_one_actor_updates_per_s']:.0f} with one actor (kept {lrn['kept']:.2f}), "
        f"CPU plan {result['cpu_plan']}"
    )
    for row in result["with_learner"]:
        print(
            f"training layout N={row['num_actors']}: {row['env_steps_per_s']:.0f} env steps/s "
            f"(x{row['scaling_vs_first']:.2f}), learner {row['learner_updates_per_s']:.0f} updates/s "
            f"(kept {row['learner_kept']:.2f}), Ray calls {100 * row['ray_call_share_mean']:.1f}%"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
