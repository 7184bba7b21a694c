"""`apex-pong`: train, eval, export and benchmark Ape-X DQN / noisy-net agents on a refractive Pong.

One module per command (:mod:`~apex_pong.cli.train`, :mod:`~apex_pong.cli.eval`,
:mod:`~apex_pong.cli.export`, :mod:`~apex_pong.cli.bench`, :mod:`~apex_pong.cli.experiment`,
:mod:`~apex_pong.cli.plot`, :mod:`~apex_pong.cli.cluster`): its arguments, then a call of the
library's public functions. What they share (the parser, the training settings as flags, the
errors, the exit status of a run) is :mod:`~apex_pong.cli.common`. Nothing outside this package
imports it.

Exit status, the same for every command (``train``, ``eval``, ``export``, ``bench``,
``experiment``, ``plot``, ``cluster``): 0 finished; 1 failed (one line on stderr says why; a run's
``summary.json`` has ``status = "failed"`` and its ``error``); 2 bad input (unknown values,
negative counts, a missing or corrupt checkpoint, an unreachable Ray or Redis address: one line
on stderr, nothing on disk is touched); 130 stopped by Ctrl-C (a run writes its checkpoint and
``summary.json`` with ``status = "stopped"`` first); docs/reference.md, "Command line".
"""

from __future__ import annotations

import argparse
import sys

from apex_pong import __version__
from apex_pong.cli import bench, cluster, experiment, export, plot, train
from apex_pong.cli import eval as evaluate
from apex_pong.cli.common import CliError, CommandFailed, Formatter, Interrupted, OneLineParser
from apex_pong.run.errors import one_line

__all__ = ["build_parser", "main"]

#: The commands, in the order --help lists them.
COMMANDS = (train, evaluate, export, bench, cluster, experiment, plot)
EXAMPLES = """examples:
  apex-pong train --algo noisy --num-actors 2 --env-steps 200000
  apex-pong eval --checkpoint runs/<run> --video game.gif
  apex-pong export --checkpoint runs/<run> --format onnx --out policy.onnx
  apex-pong <command> --help"""


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="apex-pong",
        description=__doc__.splitlines()[0].strip("`").replace("apex-pong`: ", ""),
        epilog=EXAMPLES,
        formatter_class=Formatter,
    )
    parser.add_argument("--version", action="version", version=f"apex-pong {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the command, return its exit status.

    Bad usage exits 2 from the parser (one line). The command's :class:`CliError` is one line
    ``apex-pong <command>: error: ...`` and 2, :class:`CommandFailed` the same line and 1, Ctrl-C
    ``apex-pong <command>: interrupted`` (or :class:`Interrupted`'s text) and 130."""
    args = build_parser().parse_args(argv)
    prog = args.prog.format_map(vars(args))
    try:
        return int(args.run(args))
    except CliError as exc:
        return _report(prog, f"error: {one_line(exc)}", 2)
    except CommandFailed as exc:
        return _report(prog, f"error: {one_line(exc)}", 1)
    except Interrupted as exc:
        return _report(prog, one_line(exc), 130)
    except KeyboardInterrupt:
        return _report(prog, "interrupted", 130)


def _report(prog: str, line: str, status: int) -> int:
    print(f"{prog}: {line}", file=sys.stderr)
    return status
