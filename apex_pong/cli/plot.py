"""`apex-pong plot RUN_DIR... --out FILE.png`: the experiments' figure for any runs
(:mod:`apex_pong.experiments.plots`).

Runs of the same algorithm (and medium, when the runs' media differ) are drawn as seeds of one
curve: their mean and a band from the lowest to the highest.
"""

from __future__ import annotations

import argparse

from apex_pong.cli.common import CliError, add_command


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = add_command(
        subparsers,
        "plot",
        run,
        help="reward and time steps per episode of runs, drawn like the paper's figures",
        description="The experiments' figure for any runs.",
    )
    p.add_argument(
        "run_dirs", nargs="+", metavar="RUN_DIR", help="run directories (episodes.csv, config.toml)"
    )
    p.add_argument("--out", required=True, metavar="FILE.png", help="the PNG to write")
    p.add_argument(
        "--window", type=int, default=10, metavar="N", help="moving-average episodes (default: 10)"
    )
    p.add_argument("--title", default=None, help="figure title (default: the number of runs, e.g. '3 runs')")
    p.add_argument("--force", action="store_true", help="replace FILE.png if it exists")
    return p


def run(args: argparse.Namespace) -> int:
    from apex_pong.experiments import plots

    try:
        plots.plot_runs(args.run_dirs, args.out, window=args.window, title=args.title, force=args.force)
    except (ValueError, OSError, KeyError) as exc:
        raise CliError(str(exc)) from None
    print(args.out)
    return 0
