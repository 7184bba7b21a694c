"""The experiment's tables as rows: every episode of its runs, each run's metrics, the summary with CIs."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from apex_pong.config import TrainConfig
from apex_pong.experiments.paper import ALGORITHMS, TARGET_REWARD, TARGET_WINDOW
from apex_pong.experiments.planner import Experiment
from apex_pong.experiments.reuse import load_summary
from apex_pong.experiments.runspec import RunSpec

RESULT_FIELDS = ("episode", "reward", "length", "env_steps", "wall_time_s", "medium_speed")


def run_rows(spec: RunSpec) -> list[dict[str, Any]]:
    """A run's episodes (its episodes.csv); none when it has not written one."""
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
    """Per algorithm (per actor count for scaling; the fine-tuning runs for fig7, and for pomdp
    its pretraining runs too, a row per phase): means and CIs."""
    from apex_pong.experiments.stats import CI_METHOD, mean_ci

    window = exp.figure.window
    both = exp.figure.summarize_pretrain
    keep = [s for s in specs if both or s.phase != "pretrain"]
    groups: dict[tuple[str, int, str], list[RunSpec]] = {}
    for s in keep:
        groups.setdefault((s.algorithm, s.num_actors, s.phase), []).append(s)
    out = []
    for (algorithm, n, phase), mine in groups.items():
        per_run = [run_metrics(s, window) for s in mine]
        row: dict[str, Any] = {
            "algorithm": algorithm,
            **({"phase": phase} if both else {}),
            "label": ALGORITHMS[algorithm].label,
            "num_actors": n,
            "seeds": len(mine),
            "budget": exp.budget.name,
            "obs": exp.figure.obs_of(exp.obs or "state"),
            "frame_stack": _same([_frame_stack_of(s) for s in mine]),
            "env_steps_budget": mine[0].env_steps,
            "samples_per_insert": _same([m["samples_per_insert"] for m in per_run]),
            "episodes_mean": sum(m["episodes"] for m in per_run) / len(per_run),
            "window": window,
            "ci_method": CI_METHOD,
        }
        for key in SUMMARY_METRICS:
            ci = mean_ci([m[key] for m in per_run])
            row[f"{key}_mean"] = ci["mean"]
            row[f"{key}_ci_low"] = ci["ci_low"]
            row[f"{key}_ci_high"] = ci["ci_high"]
            row[f"{key}_n"] = f"{ci['n']}/{ci['of']}"
        if forgetting is not None and phase == "finetune":
            mine_f = [f for f in forgetting if f["algorithm"] == algorithm]
            keys = (
                "forgetting",
                "episodes_to_90pct",
                "baseline_before",
                "baseline_after",
                "first_games_mean",
            )
            keys += (f"{exp.figure.env_preset}_before",)  # the new medium's greedy score before
            for key in keys:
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


def _frame_stack_of(spec: RunSpec) -> int:
    return int(spec.overrides.get("frame_stack", TrainConfig.frame_stack))


def _same(values: list[Any]) -> Any:
    vals = {v for v in values if v is not None}
    return vals.pop() if len(vals) == 1 else ";".join(map(str, sorted(vals)))
