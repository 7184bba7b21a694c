"""`apex-pong train`: one training run, sequential (``--num-actors 0``) or Ape-X on Ray.

Every flag but ``--config``, ``--resume`` and ``--json`` is a setting of
:class:`~apex_pong.config.TrainConfig`, so the TOML keys and the flags are the same names (dashes
for underscores). The run is :func:`apex_pong.api.prepare_run`, then
:func:`apex_pong.api.run_training`; its exit status is its summary's (:func:`exit_status`).
"""

from __future__ import annotations

import argparse
import json
import sys

from apex_pong.cli.common import (
    CliError,
    CommandFailed,
    add_command,
    add_config_flags,
    config_overrides,
    exit_status,
    stdout_to_stderr,
)

EXAMPLES = """examples:
  apex-pong train --algo noisy --num-actors 2 --obs state --env-steps 200000
  apex-pong train --num-actors 0 --env-preset changing --seed 1 --run-dir runs/mine
  apex-pong train --config my.toml --lr 3e-4
  apex-pong train --resume runs/mine --env-steps 400000
  apex-pong train --json ... > summary.json     # the summary as JSON on stdout"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = add_command(
        subparsers,
        "train",
        run,
        help="train DQN or noisy-net, sequential (--num-actors 0) or Ape-X on Ray",
        description="Train one run. Every setting below is also a key of the --config TOML file.",
        epilog=EXAMPLES,
    )
    p.add_argument("--config", metavar="FILE.toml", help="settings file; CLI flags override it")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its checkpoint")
    p.add_argument(
        "--json", action="store_true", help="print the summary as JSON on stdout (default: a short text)"
    )
    add_config_flags(p)
    return p


def run(args: argparse.Namespace) -> int:
    from apex_pong.api import NotStarted, prepare_run, run_training

    if args.resume and args.config:
        raise CliError("--resume and --config cannot be combined: a resumed run keeps its settings")
    try:
        training = prepare_run(config_file=args.config, resume=args.resume, overrides=config_overrides(args))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(f"apex-pong: run directory {training.path}", file=sys.stderr)
    if training.cfg.metrics_port:
        from apex_pong.cluster.exposure import exposure_warning

        reachable = [f"the trainer's /metrics on port {training.cfg.metrics_port} (no authentication)"]
        warning = exposure_warning("--metrics-host", training.cfg.metrics_host, reachable)
        if warning:
            print(f"{args.prog}: {warning}", file=sys.stderr)
    try:
        with stdout_to_stderr():  # Ray and its processes print to stdout: keep it for the result
            summary = run_training(training)
    except NotStarted as exc:  # what the run had written was undone
        raise CliError(str(exc)) from None
    except OSError as exc:  # the run directory could not be written (a full disk, ...)
        where = str(exc.filename or "")
        if not where.startswith(str(training.path)):
            raise
        raise CommandFailed(
            f"could not write {where}: {exc.strerror or exc}; the run stopped and its last complete "
            f"checkpoint is kept (continue with --resume {training.path})"
        ) from None
    summary.pop("run_dir", None)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        from apex_pong.run.report import summary_text

        print(summary_text(summary, training.path, training.cfg))
    return exit_status(summary)
