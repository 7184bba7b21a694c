"""What every command of `apex-pong` is made of: its parser, its help's layout, the training
settings as flags, the errors it reports and the exit status of a run.

A command module (``train``, ``eval``, ...) has ``add_parser(subparsers)``, which registers the
command with :func:`add_command`, and ``run(args) -> int``, its work: the command's arguments
turned into a call of the library. It reports bad input by raising :class:`CliError` (exit
status 2) and a failure by raising :class:`CommandFailed` (exit status 1); Ctrl-C is 130
(:class:`Interrupted` says more than "interrupted"). :func:`apex_pong.cli.main` prints each as
one line, ``apex-pong <command>: error: <why>``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import textwrap
from collections.abc import Callable, Collection, Mapping
from dataclasses import fields
from typing import Any

from apex_pong.bench.parsing import OneLineParser
from apex_pong.config import (
    ALGOS,
    DEVICES,
    EPSILON_SCHEDULES,
    MEDIUM_SYNC,
    OBS_TYPES,
    PIN_MODES,
    PRECISIONS,
    TrainConfig,
)

__all__ = [
    "CHOICES",
    "CliError",
    "CommandFailed",
    "Formatter",
    "Interrupted",
    "OneLineParser",
    "add_command",
    "add_config_flags",
    "config_overrides",
    "exit_status",
    "stdout_to_stderr",
]

# Settings with a fixed set of values: --help shows them as {a,b} (TrainConfig.validate refuses others).
CHOICES: dict[str, tuple[str, ...]] = {
    "algo": ALGOS,
    "obs": OBS_TYPES,
    "epsilon_schedule": EPSILON_SCHEDULES,
    "device": DEVICES,
    "precision": PRECISIONS,
    "pin_cpus": PIN_MODES,
    "medium_sync": MEDIUM_SYNC,
}


class CliError(Exception):
    """Bad input: reported as one line, exit status 2 (nothing on disk was touched)."""


class CommandFailed(Exception):
    """The command's work failed: reported as one line, exit status 1."""


class Interrupted(Exception):
    """Stopped by Ctrl-C, with what to do next: reported as one line, exit status 130."""


class Formatter(argparse.HelpFormatter):
    """Every command's help: a wider option column; descriptions and epilogs keep their line
    breaks and indented lines (the examples), and a long line is wrapped."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=32)

    def _split_lines(self, text: str, width: int) -> list[str]:
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        lines = []
        for line in text.splitlines():
            if line.startswith(" ") or len(indent + line) <= width:
                lines.append(indent + line)
            else:
                lines.append(
                    textwrap.fill(
                        line, width, initial_indent=indent, subsequent_indent=indent, break_on_hyphens=False
                    )
                )
        return "\n".join(lines)


def add_command(
    subparsers: Any,
    name: str,
    run: Callable[[argparse.Namespace], int],
    *,
    prog_name: str | None = None,
    **kwargs: Any,
) -> argparse.ArgumentParser:
    """Register command ``name`` (its help laid out by :class:`Formatter`); ``main`` calls
    ``run(args)`` for it and reports its errors as ``<prog_name>: error: ...``. ``prog_name``
    (default: the parser's prog, ``apex-pong train``) may name arguments, which ``main`` fills
    in: ``"apex-pong experiment {experiment}"``."""
    parser = subparsers.add_parser(name, formatter_class=Formatter, **kwargs)
    parser.set_defaults(run=run, prog=prog_name or parser.prog)
    return parser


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


def _shown(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    return "unset" if value is None else str(value)


def add_config_flags(
    parser: argparse.ArgumentParser,
    *,
    defaults: Mapping[str, Any] | None = None,
    helps: Mapping[str, str] | None = None,
    hidden: Collection[str] = (),
) -> None:
    """One flag per :class:`~apex_pong.config.TrainConfig` setting (``--num-actors`` for
    ``num_actors``), in its group, with its help and its default: ``defaults`` for the settings
    whose default is the command's own (``cluster up``), else the setting's. ``helps`` replaces a
    setting's help text; ``hidden`` settings are accepted (so that the command can refuse them
    with its reason) but not listed. A flag that is not given is not in ``args`` (see
    :func:`config_overrides`)."""
    from apex_pong.envs import ENV_PRESETS

    defaults, helps = defaults or {}, helps or {}
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in fields(TrainConfig):
        group_name = f.metadata["group"]
        group = groups.get(group_name) or groups.setdefault(group_name, parser.add_argument_group(group_name))
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        default = defaults.get(f.name, default)
        help_text = helps.get(f.name, f.metadata["help"])
        if "default" not in help_text or f.name in defaults:  # say the default once
            help_text += f" (default: {_shown(default)})"
        kw: dict[str, Any] = {
            "dest": f.name,
            "default": argparse.SUPPRESS,
            "help": argparse.SUPPRESS if f.name in hidden else help_text,
        }
        if f.name in CHOICES or f.name == "env_preset":
            # Shown as {a,b}; the value is checked by TrainConfig.validate, whose message names it.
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


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The training settings given as flags (those :func:`add_config_flags` made), by name."""
    return {k: v for k, v in vars(args).items() if k in TrainConfig.__dataclass_fields__}


def exit_status(summary: Mapping[str, Any]) -> int:
    """A run's exit status from its summary (:mod:`apex_pong.cli`'s rule): 1 when it failed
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
