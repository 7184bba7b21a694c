"""Run one of the paper's experiments into ``DIR/<experiment>/`` and write its tables and figure.

``DIR/figN/`` holds one run directory per algorithm and seed (``<algo>__seed<S>``; fig7 adds
``__finetune``, scaling ``__actors<N>``), and the experiment's files:

- ``experiment.json``: the settings every run shares (budget, observations, actors, the replay
  ratio in samples per inserted transition, env steps), the versions of the libraries and the
  machine, and how long the last invocation took;
- ``results.csv``: every episode of every run (``algorithm,seed,[num_actors,][phase,]episode,
  reward,length,env_steps,wall_time_s,medium_speed``);
- ``summary.csv``: per algorithm, over seeds, the mean and 95% bootstrap interval (rliable) of the
  final average reward, the episodes, env steps and wall time to a 10-episode average of +10 (over
  the seeds that reached it: ``*_reached`` says how many), the run's wall time and its greedy
  evaluation;
- ``figure.png`` (see :mod:`apex_pong.experiments.plots`); fig7 also ``forgetting.csv``.

Starting an experiment again with the same ``DIR`` skips every finished run (``summary.json``
present, not interrupted, at the budget) and resumes a cut-off one from its ``checkpoint.pt``; a
run cut off before its first checkpoint starts over. All distributed runs of one invocation share
one local Ray, started once.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig, config_from_dict
from apex_pong.experiments import executor
from apex_pong.experiments.executor import ExperimentFailed, ExperimentInterrupted
from apex_pong.experiments.paper import (
    ALGORITHMS,
    FORGETTING_GAMES,
    TARGET_REWARD,
    TARGET_WINDOW,
)
from apex_pong.experiments.planner import Experiment, chains, default_jobs
from apex_pong.experiments.reuse import (
    load_summary,
    run_state,
)
from apex_pong.experiments.runspec import RunSpec

RESULT_FIELDS = ("episode", "reward", "length", "env_steps", "wall_time_s", "medium_speed")
EVAL_SEED = 424_242  # seed of the forgetting table's greedy games (the same games for every model)


# ---------------------------------------------------------------- the tables
def run_rows(spec: RunSpec) -> list[dict[str, Any]]:
    from apex_pong.run.rundir import read_episodes

    if not (spec.path / "episodes.csv").is_file():
        return []
    return read_episodes(spec.path)


def results_rows(exp: Experiment, specs: Sequence[RunSpec]) -> list[dict[str, Any]]:
    rows = []
    for spec in specs:
        for r in run_rows(spec):
            row: dict[str, Any] = {"algorithm": spec.algorithm, "seed": spec.seed}
            if exp.name == "scaling":
                row["num_actors"] = spec.num_actors
            if exp.figure.pretrain_preset:
                row["phase"] = spec.phase
            row.update({k: r[k] for k in RESULT_FIELDS})
            rows.append(row)
    return rows


def samples_per_insert_of(cfg: dict[str, Any]) -> float:
    """The replay ratio a run trained at: learner samples per inserted transition (both trainers)."""
    return float(cfg.get("samples_per_insert", TrainConfig.samples_per_insert))


def run_metrics(spec: RunSpec, window: int) -> dict[str, Any]:
    """One run's figures: final average, first episode / env steps / wall time at +10, totals."""
    from apex_pong.config import load_toml
    from apex_pong.experiments.stats import final_average, first_reach

    rows = run_rows(spec)
    rewards = [r["reward"] for r in rows]
    reach = first_reach(rewards, TARGET_REWARD, TARGET_WINDOW)
    summary = load_summary(spec.path) or {}
    cfg = load_toml(spec.path / "config.toml") if (spec.path / "config.toml").is_file() else {}
    return {
        "final_avg_reward": final_average(rewards, window),
        "episodes_to_target": reach,
        "env_steps_to_target": rows[reach - 1]["env_steps"] if reach else None,
        "wall_time_to_target_s": rows[reach - 1]["wall_time_s"] if reach else None,
        "wall_time_s": summary.get("wall_time_s"),
        "env_steps": summary.get("env_steps"),
        "episodes": len(rows),
        "eval_mean_reward": (summary.get("eval") or {}).get("mean_reward"),
        "env_steps_per_s": summary.get("env_steps_per_s"),
        "samples_per_insert": samples_per_insert_of(cfg) if cfg else None,
    }


SUMMARY_METRICS = (
    "final_avg_reward",
    "episodes_to_target",
    "env_steps_to_target",
    "wall_time_to_target_s",
    "wall_time_s",
    "eval_mean_reward",
)


def summary_rows(exp: Experiment, specs: Sequence[RunSpec], forgetting: list[dict[str, Any]] | None = None):
    """Per algorithm (per actor count for scaling; the fine-tuning runs for fig7): means and CIs."""
    from apex_pong.experiments.stats import mean_ci

    window = exp.figure.window
    keep = [s for s in specs if s.phase != "pretrain"]
    groups: dict[tuple[str, int], list[RunSpec]] = {}
    for s in keep:
        groups.setdefault((s.algorithm, s.num_actors), []).append(s)
    out = []
    for (algorithm, n), mine in groups.items():
        per_run = [run_metrics(s, window) for s in mine]
        row: dict[str, Any] = {
            "algorithm": algorithm,
            "label": ALGORITHMS[algorithm].label,
            "num_actors": n,
            "seeds": len(mine),
            "budget": exp.budget.name,
            "obs": exp.obs,
            "env_steps_budget": mine[0].env_steps,
            "samples_per_insert": _same([m["samples_per_insert"] for m in per_run]),
            "episodes_mean": sum(m["episodes"] for m in per_run) / len(per_run),
            "window": window,
        }
        for key in SUMMARY_METRICS:
            ci = mean_ci([m[key] for m in per_run])
            row[f"{key}_mean"] = ci["mean"]
            row[f"{key}_ci_low"] = ci["ci_low"]
            row[f"{key}_ci_high"] = ci["ci_high"]
            row[f"{key}_n"] = f"{ci['n']}/{ci['of']}"
        if forgetting is not None:
            mine_f = [f for f in forgetting if f["algorithm"] == algorithm]
            for key in ("forgetting", "episodes_to_90pct", "baseline_before", "baseline_after"):
                ci = mean_ci([f[key] for f in mine_f])
                row[f"{key}_mean"] = ci["mean"]
                row[f"{key}_ci_low"] = ci["ci_low"]
                row[f"{key}_ci_high"] = ci["ci_high"]
                row[f"{key}_n"] = f"{ci['n']}/{ci['of']}"
        out.append(row)
    if exp.name == "scaling":
        _speedups(out)
    return out


def _speedups(rows: list[dict[str, Any]]) -> None:
    """Wall-time speed-up to +10 of each actor count against the smallest count of its algorithm."""
    for row in rows:
        base = min((r for r in rows if r["algorithm"] == row["algorithm"]), key=lambda r: r["num_actors"])
        a, b = float(base["wall_time_to_target_s_mean"]), float(row["wall_time_to_target_s_mean"])
        row["speedup_vs_fewest_actors"] = a / b if a == a and b == b and b > 0 else math.nan


def _same(values: list[Any]) -> Any:
    vals = {v for v in values if v is not None}
    return vals.pop() if len(vals) == 1 else ";".join(map(str, sorted(vals)))


# ---------------------------------------------------------------- fig7
def evaluate_run(path: Path, preset: str, games: int, seed: int = EVAL_SEED) -> float:
    """Mean greedy reward of a run's final weights over ``games`` games on ``preset``."""
    import torch

    from apex_pong.agents.build import make_learner
    from apex_pong.envs import RefractivePongEnv
    from apex_pong.run.evaluate import evaluate
    from apex_pong.run.rundir import load_checkpoint

    payload = load_checkpoint(path)
    cfg = config_from_dict({"device": "cpu"}, config_from_dict(dict(payload["config"])))
    env_kwargs = cfg.env_kwargs(preset)
    probe = RefractivePongEnv(**env_kwargs)
    learner = make_learner(cfg, tuple(probe.observation_space.shape), int(probe.action_space.n))
    probe.close()
    learner.load_state_dict(payload["learner"])
    with torch.no_grad():
        return float(evaluate(learner.online, env_kwargs, games, seed=seed, device="cpu")["mean_reward"])


def forgetting_rows(exp: Experiment, specs: Sequence[RunSpec], log: Callable[[str], None]):
    """Per algorithm and seed: greedy scores before/after fine-tuning on both media, the
    forgetting on the baseline, and the fine-tuning episodes to 90% of the pre-shift score."""
    from apex_pong.experiments.stats import first_reach

    pre = {(s.algorithm, s.seed): s for s in specs if s.phase == "pretrain"}
    rows = []
    for ft in (s for s in specs if s.phase == "finetune"):
        p = pre[(ft.algorithm, ft.seed)]
        base, new = exp.figure.pretrain_preset or "baseline", exp.figure.env_preset
        before_base = evaluate_run(p.path, base, FORGETTING_GAMES)
        after_base = evaluate_run(ft.path, base, FORGETTING_GAMES)
        before_new = evaluate_run(p.path, new, FORGETTING_GAMES)
        after_new = evaluate_run(ft.path, new, FORGETTING_GAMES)
        rewards = [r["reward"] for r in run_rows(ft)]
        threshold = 0.9 * before_base
        reach = first_reach(rewards, threshold, TARGET_WINDOW) if before_base > 0 else None
        rows.append(
            {
                "algorithm": ft.algorithm,
                "seed": ft.seed,
                "games": FORGETTING_GAMES,
                "baseline_before": before_base,
                "baseline_after": after_base,
                "forgetting": before_base - after_base,
                f"{new}_before": before_new,
                f"{new}_after": after_new,
                "target_90pct": threshold if before_base > 0 else math.nan,
                "episodes_to_90pct": reach,
                "finetune_episodes": len(rewards),
            }
        )
        log(
            f"{ft.label} seed {ft.seed}: baseline {before_base:+.1f} -> {after_base:+.1f} after "
            f"fine-tuning; {new} {before_new:+.1f} -> {after_new:+.1f}"
        )
    return rows


# ---------------------------------------------------------------- files
def write_csv(path: Path, rows: list[dict[str, Any]], fields: Sequence[str] | None = None) -> None:
    from apex_pong.run.rundir import atomic_write_text

    names = list(fields or [])
    for row in rows:
        for k in row:
            if k not in names:
                names.append(k)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(v) for k, v in row.items()})
    atomic_write_text(path, buf.getvalue())


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return v


def read_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("apex-pong", "torch", "numpy", "gymnasium", "ray", "rliable", "matplotlib", "scipy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "cpu": cpu, "system": platform.system()}


def write_experiment_json(exp: Experiment, specs: Sequence[RunSpec], extra: dict[str, Any]) -> None:
    from apex_pong.run.rundir import atomic_write_text

    sample = specs[0].overrides if specs else {}
    body = {
        "identity": exp.identity(),
        "figure": exp.figure.title,
        "env_preset": exp.figure.env_preset,
        "pretrain_preset": exp.figure.pretrain_preset,
        "algos": list(exp.algos),
        "seeds": list(range(exp.seeds)),
        "actor_counts": list(exp.actor_counts) if exp.name == "scaling" else None,
        # Every setting of the runs (the trainers' defaults included: samples_per_insert,
        # medium_sigma, ...), less what differs between them.
        "settings": {
            k: v
            for k, v in config_from_dict(sample).to_dict().items()
            if k not in ("run_dir", "seed", "algo", "num_actors", "init_from", "env_preset", "medium_sync")
        },
        "medium_sync": "shared" if any(s.overrides.get("medium_sync") == "shared" for s in specs) else "none",
        "runs": [str(s.path.relative_to(exp.out)) for s in specs],
        "versions": versions(),
        "machine": machine(),
        **extra,
    }
    atomic_write_text(exp.folder / "experiment.json", json.dumps(body, indent=2, sort_keys=True) + "\n")


# ---------------------------------------------------------------- the whole
def run_experiment(exp: Experiment, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run every missing run of ``exp``, then write results.csv, summary.csv, figure.png (and
    fig7's forgetting.csv). Raises ExperimentInterrupted when a run was stopped.

    With ``exp.jobs`` > 1 (default :func:`default_jobs`), the sequential runs train first,
    that many at once in processes of their own; then the distributed runs, one after another
    on one Ray (each uses every core it is given)."""
    exp.validate()
    prefix = f"apex-pong experiment {exp.name}"
    log = log or (lambda msg: print(f"{prefix}: {msg}", file=sys.stderr, flush=True))
    specs = exp.plan()
    exp.folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    write_experiment_json(exp, specs, {"status": "running"})
    started_ray, asked_ray = False, False
    jobs = exp.jobs or default_jobs()
    try:
        order = chains(specs)
        if jobs > 1:
            sequential = [c for c in order if all(s.num_actors == 0 for s in c)]
            todo = [c for c in sequential if any(run_state(s) != "done" for s in c)]
            if len(todo) > 1:  # one alone trains in this process, in order, like the rest
                log(f"training {len(todo)} sequential run(s), {min(jobs, len(todo))} at a time")
                executor.run_sequential_in_parallel(exp, todo, min(jobs, len(todo)), log)
                order = [c for c in order if c not in todo]
        for spec in (s for c in order for s in c):
            if spec.num_actors >= 1 and not asked_ray and run_state(spec) != "done":
                # Once, at the first distributed run that trains: later runs join it.
                from apex_pong.apex.session import start_ray

                started_ray, asked_ray = start_ray(address=exp.ray_address), True
            executor.execute_reported(spec, log)
    except ExperimentInterrupted:
        write_experiment_json(
            exp, specs, {"status": "interrupted", "invocation_wall_s": time.perf_counter() - t0}
        )
        raise
    except ExperimentFailed:
        write_experiment_json(exp, specs, {"status": "failed", "invocation_wall_s": time.perf_counter() - t0})
        raise
    finally:
        if started_ray:
            from apex_pong.apex.session import stop_ray

            stop_ray()
    return write_outputs(exp, specs, log, invocation_wall_s=time.perf_counter() - t0)


def write_outputs(
    exp: Experiment, specs: Sequence[RunSpec], log: Callable[[str], None], invocation_wall_s: float = 0.0
) -> dict[str, Any]:
    from apex_pong.experiments import plots

    folder = exp.folder
    rows = results_rows(exp, specs)
    base_fields = ["algorithm", "seed"] + (["num_actors"] if exp.name == "scaling" else [])
    base_fields += ["phase"] if exp.figure.pretrain_preset else []
    write_csv(folder / "results.csv", rows, [*base_fields, *RESULT_FIELDS])
    forgetting = None
    if exp.figure.pretrain_preset:
        forgetting = forgetting_rows(exp, specs, log)
        write_csv(folder / "forgetting.csv", forgetting)
    summary = summary_rows(exp, specs, forgetting)
    write_csv(folder / "summary.csv", summary)
    if exp.name == "scaling":
        fig = plots.draw_scaling(summary, exp.figure.title)
    else:
        shown = [r for r in rows if r.get("phase", "train") != "pretrain"]
        groups = plots.groups_from_results(shown, {k: a.label for k, a in ALGORITHMS.items()})
        fig = plots.draw_episodes(groups, exp.figure.window, figure_title(exp))
    drawn = plots.lines_of(fig)
    plots.save(fig, folder / "figure.png")
    runs_wall = sum(float((load_summary(s.path) or {}).get("wall_time_s") or 0.0) for s in specs)
    write_experiment_json(
        exp, specs, {"status": "finished", "invocation_wall_s": invocation_wall_s, "runs_wall_s": runs_wall}
    )
    log(
        f"wrote {folder / 'results.csv'}, summary.csv, figure.png"
        + (", forgetting.csv" if forgetting else "")
    )
    return {
        "folder": str(folder),
        "summary": summary,
        "forgetting": forgetting,
        "runs": len(specs),
        "lines": drawn,
    }


def figure_title(exp: Experiment) -> str:
    return (
        f"{exp.figure.title}\n{exp.obs} observations, budget {exp.budget.name}, "
        f"{exp.seeds} seed{'s' if exp.seeds > 1 else ''}"
        + (
            f", {exp.num_actors} actors for the distributed runs"
            if any(ALGORITHMS[a].distributed for a in exp.algos)
            else ""
        )
    )
