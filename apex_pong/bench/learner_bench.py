"""Learner benchmark: the bare PyTorch DQN step against the library's real learner path.

This module is the command, ``apex-pong bench learner`` (:func:`main`): it reads the flags, runs
:func:`~apex_pong.bench.learner_measure.run_learner_benchmark` (what is measured, and how, is
told there), with ``--sweep`` :func:`~apex_pong.bench.learner_sweep.run_precision_sweep`, or with
``--peak`` :func:`~apex_pong.bench.learner_peak.run_peak_benchmark` (the update's FLOPs per second
over the CPU's matmul peak), and prints one JSON object (``--json``) or a short table.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import torch

from apex_pong.agents.learner import PRECISIONS
from apex_pong.bench.learner_inputs import OBS_TYPES
from apex_pong.bench.learner_measure import run_learner_benchmark
from apex_pong.bench.learner_peak import PEAK_VARIANTS, run_peak_benchmark
from apex_pong.bench.learner_sweep import run_precision_sweep
from apex_pong.bench.parsing import OneLineParser

__all__ = ["main"]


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
    parser.add_argument(
        "--batch-sizes", default=None, help="batch sizes of --sweep (default 32,64,256) or --peak (32,64)"
    )
    parser.add_argument(
        "--peak", action="store_true", help="the update's FLOPs/s against a large matmul's, same threads"
    )
    parser.add_argument("--peak-threads", default="1,2", help="--peak: torch thread counts (comma list)")
    parser.add_argument(
        "--variants",
        default="default,nchw",
        help=f"--peak: update variants (comma list of {', '.join(PEAK_VARIANTS)})",
    )
    parser.add_argument("--matmul-n", type=int, default=1024, help="--peak: the matmul's size n (n x n)")
    parser.add_argument("--compile", action="store_true", help="--sweep: also the compiled bf16 update")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.sweep:
        return _main_sweep(args)
    if args.peak:
        return _main_peak(args)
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
        sizes = _int_list("batch_sizes", args.batch_sizes or "32,64,256")
        from apex_pong.agents import flush_denormals

        flush_denormals()
        result = run_precision_sweep(
            obs=args.obs,
            batch_sizes=sizes,
            seconds=args.seconds,
            device=args.device,
            dueling=args.dueling,
            noisy=args.noisy,
            rounds=args.rounds,
            compile=args.compile,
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


def _int_list(name: str, text: str) -> list[int]:
    """``"32,64"`` as ``[32, 64]``; a ValueError naming ``name`` otherwise."""
    try:
        return [int(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise ValueError(
            f"{name}={text!r} is invalid; allowed: a comma list of integers, e.g. 32,64"
        ) from None


def _main_peak(args: argparse.Namespace) -> int:
    try:
        from apex_pong.agents import flush_denormals

        flush_denormals()
        result = run_peak_benchmark(
            obs=args.obs,
            batch_sizes=_int_list("batch_sizes", args.batch_sizes or "32,64"),
            threads=_int_list("peak_threads", args.peak_threads),
            variants=[v.strip() for v in str(args.variants).split(",") if v.strip()],
            seconds=args.seconds,
            rounds=args.rounds,
            matmul_n=args.matmul_n,
            dueling=args.dueling,
        )
    except ValueError as err:
        print(f"apex-pong bench learner: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"learner {result['obs']} fp32 against the matmul peak "
        f"(n={result['matmul_n']}, {result['cpu_capability']})"
    )
    for run in result["runs"]:
        parts = [
            f"{k} {v['ms']:.1f} ms {v['fraction_of_peak']:.2f}" for k, v in run.items() if isinstance(v, dict)
        ]
        head = f"  {run['threads']} threads, batch {run['batch_size']:>3}: "
        head += f"peak {run['peak_gflops']:.0f} GFLOP/s | "
        print(head + " | ".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
