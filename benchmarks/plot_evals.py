"""Greedy evaluations of one or more runs against env steps, as a PNG (the learning curve of a run
too short for the 10-episode training average to mean much, such as the pixel run in README.md).

    python benchmarks/plot_evals.py RUN_DIR [RUN_DIR ...] --out FILE.png [--title TEXT]

Each run's ``evals.csv`` gives one line (the mean over the evaluation's games) and a band (its
lowest to highest game); the legend names each run by its directory's name.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def read_evals(run_dir: Path) -> list[dict[str, float]]:
    path = run_dir / "evals.csv"
    if not path.is_file():
        raise ValueError(
            f"run_dir={str(run_dir)!r} has no evals.csv; allowed: a run directory with evaluations"
        )
    from apex_pong.run.runlog import read_csv

    rows = read_csv(path)
    by_step: dict[float, dict[str, float]] = {}
    for row in rows:  # an evaluation repeated at the same step (the end of a stopped run): the last
        by_step[row["env_steps"]] = row
    return [by_step[k] for k in sorted(by_step)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.png")
    parser.add_argument("--title", default="greedy evaluations")
    args = parser.parse_args(argv)
    try:
        series = [(run, read_evals(run)) for run in args.runs]
    except ValueError as exc:
        print(f"plot_evals: error: {exc}", file=sys.stderr)
        return 2
    from apex_pong.experiments import plots

    fig, ax = plots._pyplot().subplots(figsize=(6.4, 3.8), dpi=110)
    for run, rows in series:
        steps = [r["env_steps"] / 1000 for r in rows]
        ax.plot(steps, [r["mean_reward"] for r in rows], marker="o", label=run.name)
        ax.fill_between(steps, [r["min_reward"] for r in rows], [r["max_reward"] for r in rows], alpha=0.2)
    ax.axhline(0, color="grey", linewidth=0.8, linestyle="--")
    ax.set_xlabel("env steps (thousands)")
    ax.set_ylabel("greedy game score (mean, min-max)")
    ax.set_ylim(-21, 21)
    ax.set_xlim(left=0)
    ax.set_title(args.title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    plots.save(fig, args.out)  # through a temporary file and a rename
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
