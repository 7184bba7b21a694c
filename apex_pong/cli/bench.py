"""`apex-pong bench NAME [ARGS]`: one benchmark of :mod:`apex_pong.bench`, with its own arguments.

Each benchmark module parses its own arguments in ``main(argv)`` (also ``python -m
apex_pong.bench.<module>``) and returns its exit status; ``--json`` prints one JSON object.
"""

from __future__ import annotations

import argparse
import importlib

from apex_pong.cli.common import add_command

#: name -> (module of apex_pong.bench, what it measures)
BENCHMARKS = {
    "env": ("env_bench", "env steps/s of refractive Pong beside ALE Pong"),
    "learner": ("learner_bench", "the learner's update beside a bare PyTorch DQN step"),
    "replay": ("replay_bench", "the replay layer's throughput (numpy, one process)"),
    "actors": ("actors_bench", "Ape-X on Ray for 1, 2, 4, ... actors"),
    "trainer": ("trainer_bench", "the sequential trainer beside Stable-Baselines3's DQN"),
    "policy": ("policy_bench", "the greedy policy's decision latency, PyTorch beside its exported files"),
    "startup": ("startup_bench", "seconds from a training command's start to a greedy score"),
}
EXAMPLES = """examples:
  apex-pong bench env --json
  apex-pong bench policy --json
  apex-pong bench startup --json
  apex-pong bench learner --help"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    listed = "\n".join(f"  {name:<9}{what}" for name, (_, what) in BENCHMARKS.items())
    p = add_command(
        subparsers,
        "bench",
        run,
        help="benchmarks (JSON figures, each with its same-run baseline)",
        description=f"benchmarks:\n{listed}",
        epilog=EXAMPLES,
    )
    p.add_argument("which", choices=tuple(BENCHMARKS), metavar="NAME", help="the benchmark (above)")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments of the benchmark (see its --help)")
    return p


def run(args: argparse.Namespace) -> int:
    module = importlib.import_module(f"apex_pong.bench.{BENCHMARKS[args.which][0]}")
    return int(module.main(list(args.rest)) or 0)
