"""Training during the greedy evaluations of finished runs, from their own records.

Usage::

    python benchmarks/eval_overlap.py RUN_DIR [RUN_DIR ...] [--json]

For each run: the env steps and learner updates per second between each periodic evaluation's
snapshot and its end (``evals.csv``), against the run's mean while it learned (``metrics.csv``),
as :func:`apex_pong.run.eval_overlap.training_during_evaluations` reads them. Exit status 1 when
any evaluation of a distributed run read below half the mean rate.
"""

from __future__ import annotations

import argparse
import json
import sys

from apex_pong.run.eval_overlap import training_during_evaluations


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    reports = [training_during_evaluations(r) for r in args.runs]
    if args.json:
        print(json.dumps({"benchmark": "eval_overlap", "runs": reports}))
    else:
        for rep in reports:
            mean = rep["mean"] or {}
            print(
                f"{rep['run_dir']}: mean {mean.get('env_steps', 0):.1f} env steps/s, "
                f"{mean.get('learner_updates', 0):.2f} updates/s; lowest ratio {rep['min_ratio']}"
            )
            for ev in rep["evaluations"]:
                if "skipped" in ev:
                    print(f"  at {ev['env_steps']:>8}: skipped ({ev['skipped']})")
                else:
                    print(
                        f"  at {ev['env_steps']:>8}: {ev['seconds']:6.1f} s, "
                        f"env steps {ev['env_steps_ratio']:.2f}x, updates {ev['learner_updates_ratio']:.2f}x"
                    )
    low = [r for r in reports if r["min_ratio"] is not None and r["min_ratio"] < 0.5]
    return 1 if low else 0


if __name__ == "__main__":
    sys.exit(main())
