"""`apex-pong`: train, eval, export and benchmark Ape-X DQN / noisy-net agents on a refractive Pong.

Exit status, the same for every command (``train``, ``eval``, ``export``, ``bench``,
``experiment``, ``plot``, ``cluster``): 0 finished; 1 failed (one line on stderr says why; a run's
``summary.json`` has ``status = "failed"`` and its ``error``); 2 bad input (unknown values,
negative counts, a missing or corrupt checkpoint, an unreachable Ray or Redis address: one line
on stderr, nothing on disk is touched); 130 stopped by Ctrl-C (a run writes its checkpoint and
``summary.json`` with ``status = "stopped"`` first); docs/reference.md, "Command line".

Every `train` flag is generated from `apex_pong.config.TrainConfig`, so the TOML keys and the
flags are the same names (dashes for underscores).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
from dataclasses import fields
from typing import Any

from apex_pong import __version__
from apex_pong.bench.parsing import OneLineParser
from apex_pong.config import ALGOS, DEVICES, EPSILON_SCHEDULES, OBS_TYPES, PIN_MODES, PRECISIONS, TrainConfig

# Settings with a fixed set of values: --help shows them as {a,b} (TrainConfig.validate refuses others).
CHOICES: dict[str, tuple[str, ...]] = {
    "algo": ALGOS,
    "obs": OBS_TYPES,
    "epsilon_schedule": EPSILON_SCHEDULES,
    "device": DEVICES,
    "precision": PRECISIONS,
    "pin_cpus": PIN_MODES,
}

EXAMPLES = {
    "train": """examples:
  apex-pong train --algo noisy --num-actors 2 --obs state --env-steps 200000
  apex-pong train --num-actors 0 --env-preset changing --seed 1 --run-dir runs/mine
  apex-pong train --config my.toml --lr 3e-4
  apex-pong train --resume runs/mine --env-steps 400000
  apex-pong train --json ... > summary.json     # the summary as JSON on stdout""",
    "eval": """examples:
  apex-pong eval --checkpoint runs/mine --episodes 10
  apex-pong eval --checkpoint runs/mine/checkpoint.pt --env-preset changing --json
  apex-pong eval --checkpoint runs/mine --video game.gif""",
    "bench": """examples:
  apex-pong bench env --json
  apex-pong bench policy --json
  apex-pong bench startup --json
  apex-pong bench learner -- --help""",
}


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' line breaks; wider option column."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=32)

_Parser = OneLineParser  # one line and exit 2 on bad usage; no prefix abbreviations of flags


class CliError(Exception):
    """An error reported as one line and exit status 2."""


def _parse_hidden(text: str) -> list[int]:
    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"hidden={text!r} is invalid; allowed: comma-separated ints"
        ) from None
    return sizes


def _parse_floats(text: str) -> list[float]:
    try:
        return [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is invalid; allowed: comma-separated numbers") from None


def _add_config_flags(parser: argparse.ArgumentParser) -> None:
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in fields(TrainConfig):
        group_name = f.metadata["group"]
        group = groups.get(group_name) or groups.setdefault(group_name, parser.add_argument_group(group_name))
        flag = "--" + f.name.replace("_", "-")
        shown = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        if isinstance(shown, bool):
            shown = "on" if shown else "off"
        elif isinstance(shown, list):
            shown = ",".join(str(v) for v in shown)
        help_text = f.metadata["help"]
        if "default" not in help_text:  # say the default once
            help_text += f" (default: {'unset' if shown is None else shown})"
        kw: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS, "help": help_text}
        if f.name in CHOICES or f.name == "env_preset":
            # Shown as {a,b}; the value is checked by TrainConfig.validate, whose message names it.
            from apex_pong.envs import ENV_PRESETS

            allowed = CHOICES.get(f.name) or tuple(ENV_PRESETS)
            group.add_argument(flag, type=str, metavar="{" + ",".join(allowed) + "}", **kw)
        elif f.type == "bool":
            group.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        elif f.name == "hidden":
            group.add_argument(flag, type=_parse_hidden, metavar="N,N", **kw)
        elif f.name == "layer":
            group.add_argument(flag, type=_parse_floats, metavar="X0,X1", **kw)
        elif f.type in ("int",):
            group.add_argument(flag, type=int, metavar="N", **kw)
        elif f.type in ("float", "float | None"):
            group.add_argument(flag, type=float, metavar="X", **kw)
        else:
            group.add_argument(flag, type=str, metavar="S", **kw)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="apex-pong",
        description=__doc__.splitlines()[0].strip("`").replace("apex-pong`: ", ""),
        epilog="examples:\n  apex-pong train --algo noisy --num-actors 2 --env-steps 200000\n"
        "  apex-pong eval --checkpoint runs/<run> --video game.gif\n"
        "  apex-pong export --checkpoint runs/<run> --format onnx --out policy.onnx\n"
        "  apex-pong <command> --help",
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"apex-pong {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    train = sub.add_parser(
        "train",
        help="train DQN or noisy-net, sequential (--num-actors 0) or Ape-X on Ray",
        description="Train one run. Every setting below is also a key of the --config TOML file.",
        epilog=EXAMPLES["train"],
        formatter_class=_Formatter,
    )
    train.add_argument("--config", metavar="FILE.toml", help="settings file; CLI flags override it")
    train.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its checkpoint")
    train.add_argument(
        "--json", action="store_true", help="print the summary as JSON on stdout (default: a short text)"
    )
    _add_config_flags(train)

    ev = sub.add_parser(
        "eval",
        help="greedy evaluation of a checkpoint",
        description="Play greedy games with a checkpoint (noisy nets on their mean weights).",
        epilog=EXAMPLES["eval"],
        formatter_class=_Formatter,
    )
    ev.add_argument("--checkpoint", required=True, metavar="PATH", help="checkpoint.pt or a run directory")
    ev.add_argument("--env-preset", default=None, help="evaluate on another preset (default: the run's)")
    ev.add_argument("--refraction-speed", type=float, default=None, help="override the layer speed ratio")
    ev.add_argument("--episodes", type=int, default=5, help="games to play (default 5)")
    ev.add_argument("--seed", type=int, default=12345, help="seed of the evaluation games")
    ev.add_argument("--device", default="auto", help="auto, cpu or cuda")
    ev.add_argument("--json", action="store_true", help="print the result as JSON")
    ev.add_argument(
        "--video",
        metavar="FILE",
        help="also record one whole game as GIF or MP4 (by suffix; MP4 needs imageio-ffmpeg)",
    )
    ev.add_argument(
        "--video-max-frames", type=int, default=0, metavar="N",
        help="stop the video after N frames (default: 0, the whole game)",
    )  # fmt: skip
    ev.add_argument("--force", action="store_true", help="replace the --video FILE if it exists")

    from apex_pong import export_cli

    export_cli.add_parser(sub, formatter_class=_Formatter)

    bench = sub.add_parser(
        "bench",
        help="benchmarks (JSON figures, each with its same-run baseline)",
        epilog=EXAMPLES["bench"],
        formatter_class=_Formatter,
    )
    bench.add_argument(
        "which", choices=["env", "learner", "replay", "actors", "trainer", "policy", "startup"]
    )
    bench.add_argument("rest", nargs=argparse.REMAINDER, help="arguments of the benchmark (see its --help)")
    from apex_pong import cluster

    cluster.add_parser(sub)
    from apex_pong.experiments import experiment_cmd, plot_cmd

    for module in (experiment_cmd, plot_cmd):
        module.add_parser(sub)
    return parser


def _train(args: argparse.Namespace) -> int:
    from apex_pong.api import NotStarted, prepare_run, run_training

    overrides = {k: v for k, v in vars(args).items() if k in TrainConfig.__dataclass_fields__}
    if args.resume and args.config:
        raise CliError("--resume and --config cannot be combined: a resumed run keeps its settings")
    try:
        run = prepare_run(config_file=args.config, resume=args.resume, overrides=overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(f"apex-pong: run directory {run.path}", file=sys.stderr)
    if run.cfg.metrics_port:
        from apex_pong.cluster import exposure_warning

        reachable = [f"the trainer's /metrics on port {run.cfg.metrics_port} (no authentication)"]
        warning = exposure_warning("apex-pong train", "--metrics-host", run.cfg.metrics_host, reachable)
        if warning:
            print(warning, file=sys.stderr)
    try:
        with stdout_to_stderr():  # Ray and its processes print to stdout: keep it for the result
            summary = run_training(run)
    except NotStarted as exc:  # what the run had written was undone
        raise CliError(str(exc)) from None
    except OSError as exc:  # the run directory could not be written (a full disk, ...)
        where = str(exc.filename or "")
        if not where.startswith(str(run.path)):
            raise
        print(
            f"apex-pong: error: could not write {where}: {exc.strerror or exc}; the run stopped and "
            f"its last complete checkpoint is kept (continue with --resume {run.path})",
            file=sys.stderr,
        )
        return 1
    summary.pop("run_dir", None)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        from apex_pong.run.report import summary_text

        print(summary_text(summary, run.path, run.cfg))
    return exit_status(summary)


def exit_status(summary: dict[str, Any]) -> int:
    """A run's exit status from its summary (the module docstring's rule): 1 when it failed
    (``error`` set; ``interrupted`` is true then as well), 130 when Ctrl-C stopped it, else 0."""
    status = summary.get("status")
    if summary.get("error") or status == "failed":
        return 1
    if status == "stopped" or (status is None and summary.get("interrupted")):
        return 130
    return 0


@contextlib.contextmanager
def stdout_to_stderr():
    """Send this process's stdout (file descriptor 1, which Ray's processes inherit, and
    ``sys.stdout``) to stderr while the block runs; the program's own output comes after."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no file descriptor 1 (embedded interpreters)
        saved = None
    if saved is not None:
        os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)


def _eval(args: argparse.Namespace) -> int:
    from apex_pong.policy.evaluate import evaluate_checkpoint

    try:
        result = evaluate_checkpoint(
            args.checkpoint, episodes=args.episodes, seed=args.seed, device=args.device,
            env_preset=args.env_preset, refraction_speed=args.refraction_speed, video=args.video,
            video_max_frames=args.video_max_frames, force=args.force,
        )  # fmt: skip
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(
            f"{result['algo']} on {result['env_preset']}: mean reward {result['mean_reward']:+.2f} over "
            f"{result['episodes']} games {result['rewards']}"
        )
        if args.video:
            video = result["video"]
            agent, opponent = video["score"] or (0, 0)
            how = (
                f"the whole game, {video['steps']} steps, {agent}-{opponent} for the agent (right paddle)"
                if video["complete"]
                else f"stopped at the frame cap of {args.video_max_frames} frames before the game ended "
                f"({agent}-{opponent} so far); --video-max-frames 0 records the whole game"
            )
            print(f"video {video['video']}: {how}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    rest = list(args.rest)
    if args.which == "env":
        from apex_pong.bench.env_bench import main as bench_main
    elif args.which == "learner":
        from apex_pong.bench.learner_bench import main as bench_main
    elif args.which == "replay":
        from apex_pong.bench.replay_bench import main as bench_main
    elif args.which == "trainer":
        from apex_pong.bench.trainer_bench import main as bench_main
    elif args.which == "policy":
        from apex_pong.bench.policy_bench import main as bench_main
    elif args.which == "startup":
        from apex_pong.bench.startup_bench import main as bench_main
    else:
        from apex_pong.bench.actors_bench import main as bench_main
    return int(bench_main(rest) or 0)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if hasattr(args, "run_command"):  # subcommands in their own modules
        try:
            return int(args.run_command(args))
        except KeyboardInterrupt:  # one rule for every command (the module docstring)
            print(f"apex-pong {args.command}: interrupted", file=sys.stderr)
            return 130
    try:
        if args.command == "train":
            return _train(args)
        if args.command == "eval":
            return _eval(args)
        if args.command == "export":
            from apex_pong import export_cli

            try:
                return export_cli.run(args)
            except ValueError as exc:
                raise CliError(str(exc)) from None
        if args.command == "cluster":
            from apex_pong import cluster

            return cluster.run(args)
        return _bench(args)
    except CliError as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"apex-pong {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"apex-pong {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
