"""`apex-pong experiment fig4|fig5|fig6|fig7|scaling|claims`: one of the paper's experiments, end
to end (:func:`apex_pong.experiments.runner.run_experiment`), or its claims against the figures
(:func:`apex_pong.experiments.claims.write_claims`)."""

from __future__ import annotations

import argparse

from apex_pong.cli.common import CliError, CommandFailed, Interrupted, add_command, stdout_to_stderr
from apex_pong.experiments.paper import ALGORITHM_KEYS, BUDGET_NAMES, EXPERIMENTS, algorithm_key, budgets_help


def _ints(text: str) -> list[int]:
    try:
        values = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is invalid; allowed: comma-separated integers") from None
    if not values:
        raise argparse.ArgumentTypeError(f"{text!r} is empty; allowed: comma-separated integers")
    return values


def _algos(text: str) -> list[str]:
    values = [algorithm_key(p.strip()) for p in text.split(",") if p.strip()]  # apex-dqn: dqn-apex
    bad = [v for v in values if v not in ALGORITHM_KEYS]
    if bad or not values:
        raise argparse.ArgumentTypeError(
            f"{text!r} is invalid; allowed: a comma-separated list of {', '.join(ALGORITHM_KEYS)}"
        )
    return values


#: Settings an experiment decides itself, and the flag that sets them where there is one.
OWN_SETTINGS = {
    "algo": "--algos",
    "num_actors": "--num-actors",
    "obs": "--obs",
    "env_steps": "--env-steps",
    "samples_per_insert": "--samples-per-insert",
    "ray_address": "--ray-address",
    "env_preset": None,
    "seed": None,
    "run_dir": None,
    "init_from": None,
    "medium_sync": None,
}


def parse_settings(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items as training settings; ValueError (one line) for a bad one.

    VALUE is read as a TOML value (``5e-4``, ``1000``, ``true``, ``[64, 64]``, ``"text"``); a
    bare word that is not one (``linear``) is a string. KEY is a setting of ``apex-pong train``
    (``-`` or ``_``); the settings an experiment decides itself are refused."""
    from apex_pong.config import FIELD_NAMES, tomllib, unknown_setting_message

    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key or not text.strip():
            raise ValueError(f"--set {item!r} is invalid; allowed: KEY=VALUE, e.g. lr=5e-4")
        if key not in FIELD_NAMES:
            raise ValueError(unknown_setting_message(key))
        if key in OWN_SETTINGS:
            flag = OWN_SETTINGS[key]
            raise ValueError(
                f"--set {key}: use {flag}" if flag else f"--set {key}: the experiment sets it for each run"
            )
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        out[key] = value
    return out


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = add_command(
        subparsers,
        "experiment",
        run,
        prog_name="apex-pong experiment {experiment}",
        help="the paper's figures 4-7 and the actor scaling, with tables and a figure",
        description=(
            "Train every algorithm and seed of one experiment into DIR/<experiment>/, then write "
            "results.csv, summary.csv (means and 95% Student-t CIs over seeds), figure.png and, for "
            "fig7 and pomdp, forgetting.csv. fig4: baseline; fig5: half-speed layer; fig6: changing medium "
            "(random walk clipped to [0.5, 2]; distributed runs on one shared medium); fig7: trained "
            "on the baseline (DIR/fig4's runs when there), then fine-tuned on a double-speed layer; "
            "scaling: time to a 10-episode average of +10 against --num-actors; pomdp: the medium "
            "hidden (positions only, no velocities; R2D2 on one frame with its LSTM, DQN and "
            "noisy-net on 4 stacked frames) in the changing medium, then fine-tuned on a "
            "double-speed layer (also pretrain.png). Run it again with "
            "the same DIR to skip finished runs and resume cut-off ones."
        ),
        # argparse %-formats a description or epilog only when it holds "%(prog)": no escaping here.
        epilog=f"Budgets: {budgets_help()}.",
    )
    p.add_argument(
        "experiment",
        choices=(*EXPERIMENTS, "claims"),
        help="claims: compare the paper's claims with DIR's summaries (DIR/claims.md), no training",
    )
    p.add_argument(
        "--out", required=True, metavar="DIR", help="experiments folder (DIR/<experiment>/ is written)"
    )
    p.add_argument(
        "--budget", choices=BUDGET_NAMES, default="short", help="how long each run trains (default short)"
    )
    p.add_argument("--seeds", type=int, default=3, metavar="N", help="seeds 0..N-1 per algorithm (default 3)")
    p.add_argument(
        "--obs",
        choices=("state", "pixels"),
        default=None,
        help="observations (default: pixels with --budget pixels, else state)",
    )
    p.add_argument(
        "--num-actors",
        type=_ints,
        default=None,
        metavar="N[,N...]",
        help="Ray actors of the distributed runs (default 2); scaling: the actor counts (default "
        "1,2,4,10; 0 adds the sequential counterpart)",
    )
    p.add_argument(
        "--algos",
        type=_algos,
        default=None,
        metavar="A,A",
        help=f"algorithms, of {', '.join(ALGORITHM_KEYS)} (default the paper's four, dqn, noisy, "
        "dqn-apex and noisy-apex; pomdp: those and r2d2, r2d2-apex; scaling: noisy-apex)",
    )
    p.add_argument(
        "--env-steps", type=int, default=None, metavar="N", help="override the budget's env steps a run"
    )
    p.add_argument(
        "--samples-per-insert",
        type=float,
        default=None,
        metavar="R",
        help="replay ratio of every run: learner samples per inserted transition (default: train's)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="sequential runs (dqn, noisy, r2d2) trained at once, each in its own process with "
        "cores/N torch threads (default: one per core, at most 4); the distributed runs follow, "
        "one at a time. 1: every run one after another",
    )
    p.add_argument("--ray-address", default=None, metavar="HOST:PORT", help="run on this Ray cluster")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a training setting for every run, by `apex-pong train`'s names (repeatable; TOML "
        "values), e.g. --set lr=5e-4 --set target_update_interval=1000 for the earlier learning "
        "defaults; part of the folder's settings",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write results.csv, summary.csv, figure.png (fig7, pomdp: forgetting.csv; pomdp: "
        "pretrain.png) again over an "
        "earlier invocation's (claims: claims.md); finished runs are still reused, never trained "
        "again or removed",
    )
    return p


def run(args: argparse.Namespace) -> int:
    if args.experiment == "claims":
        from apex_pong.experiments.claims import write_claims

        try:
            print(write_claims(args.out, force=args.force), end="")
        except ValueError as exc:
            raise CliError(str(exc)) from None
        return 0
    from apex_pong.experiments.executor import ExperimentFailed, ExperimentInterrupted
    from apex_pong.experiments.planner import make_experiment
    from apex_pong.experiments.runner import run_experiment
    from apex_pong.run.errors import one_line

    kw = {
        "seeds": args.seeds,
        "obs": args.obs,
        "env_steps": args.env_steps,
        "samples_per_insert": args.samples_per_insert,
        "ray_address": args.ray_address,
        "jobs": args.jobs,
        "force": args.force,
    }
    if args.experiment == "scaling":
        kw["actor_counts"] = tuple(args.num_actors or (1, 2, 4, 10))
        kw["algos"] = tuple(args.algos or ("noisy-apex",))
    else:
        if args.num_actors is not None and len(args.num_actors) != 1:
            raise CliError("--num-actors takes one count here (a list is for scaling)")
        kw["num_actors"] = (args.num_actors or [2])[0]
        if args.algos:  # else the experiment's own (pomdp adds r2d2 and r2d2-apex)
            kw["algos"] = tuple(args.algos)
    try:
        kw["extra"] = parse_settings(args.set)
        exp = make_experiment(args.experiment, args.out, args.budget, **kw).validate()
        if exp.ray_address:  # joined (or refused) before DIR/<experiment>/ is written
            from types import SimpleNamespace

            from apex_pong.apex.session import check_ray_address

            check_ray_address(SimpleNamespace(ray_address=exp.ray_address))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    resume = "run the same command again to resume"
    try:
        with stdout_to_stderr():  # Ray prints to stdout; stdout is for the result
            result = run_experiment(exp)
    except ExperimentInterrupted as exc:
        raise Interrupted(f"{exc}; {resume}") from None
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted; {resume}") from None
    except ExperimentFailed as exc:
        raise CommandFailed(one_line(exc)) from None
    except Exception as exc:  # writing the tables or the figure: one line, not a traceback
        kind = "" if isinstance(exc, (ValueError, OSError)) else f"{type(exc).__name__}: "
        raise CommandFailed(f"{kind}{one_line(exc)}") from None
    print(result["folder"])
    return 0
