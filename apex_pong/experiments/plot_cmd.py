"""`apex-pong plot RUN_DIR... --out FILE.png`: the experiments' figure for any runs.

Runs of the same algorithm (and medium, when the runs' media differ) are drawn as seeds of one
curve: their mean and a band from the lowest to the highest.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "plot",
        help="reward and time steps per episode of runs, drawn like the paper's figures",
        description=__doc__.splitlines()[0].split(": ", 1)[1],
    )
    p.add_argument(
        "run_dirs", nargs="+", metavar="RUN_DIR", help="run directories (episodes.csv, config.toml)"
    )
    p.add_argument("--out", required=True, metavar="FILE.png", help="the PNG to write")
    p.add_argument("--window", type=int, default=10, metavar="N", help="moving-average episodes (default 10)")
    p.add_argument("--title", default=None, help="figure title (default: the runs' media)")
    p.add_argument("--force", action="store_true", help="replace FILE.png if it exists")
    p.set_defaults(run_command=run)
    return p


def run(args: argparse.Namespace) -> int:
    from apex_pong.experiments import plots

    prog = "apex-pong plot"
    try:
        if args.window < 1:
            raise ValueError(f"--window={args.window} is out of range; allowed: an integer >= 1")
        if not str(args.out).lower().endswith(".png"):
            raise ValueError(f"--out={args.out!r} has an unsupported suffix; allowed: .png")
        from apex_pong.run.outputs import check_writable_output

        # Before the runs are read: an existing figure is kept without --force (missing folders
        # above it are made).
        out = check_writable_output(args.out, args.force, "--out")
        groups = plots.groups_from_run_dirs(args.run_dirs)
    except (ValueError, OSError, KeyError) as exc:
        print(f"{prog}: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    title = args.title or f"{len(args.run_dirs)} run{'s' if len(args.run_dirs) > 1 else ''}"
    fig = plots.draw_episodes(groups, args.window, title)
    try:
        plots.save(fig, out, force=args.force)
    except ValueError as exc:  # the file appeared while the figure was drawn
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    print(args.out)
    return 0
