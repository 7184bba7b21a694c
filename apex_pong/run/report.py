"""The end of a run for a person: a few lines instead of the summary's JSON (``--json`` keeps that).

The result of a run is its greedy evaluation (``eval``: no exploration, noisy nets on their mean
weights, ``eval_episodes`` games). ``final_avg_reward_10`` is the mean of the last ten training
episodes, played with exploration (epsilon or the noise), so it is usually lower; it is shown
second and named for what it is. A game's reward is the agent's points minus the opponent's:
+20 is a 20-0 win, -20 a 20-0 loss.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from apex_pong.telemetry.progress import format_duration

__all__ = ["summary_text"]

RUN_FILES = ("summary.json", "episodes.csv", "metrics.csv", "evals.csv", "checkpoint.pt")


def _reward(value: float | None) -> str:
    return "-" if value is None else f"{value:+.2f}"


def summary_text(summary: dict[str, Any], run_dir: str | Path, cfg: Any = None) -> str:
    """Lines for stdout at the end of ``apex-pong train`` (what the run gave and where it is)."""
    run_dir = Path(run_dir)
    actors = int(summary.get("num_actors") or 0)
    how = f"Ape-X with {actors} actor{'s' if actors != 1 else ''}" if actors else "sequential"
    budget = getattr(cfg, "env_steps", None)
    steps = int(summary.get("env_steps") or 0)
    state = "finished"
    if summary.get("error"):
        state = f"failed: {summary['error']}"
    elif summary.get("interrupted"):
        state = "interrupted" + (f" at {steps:,} of {budget:,} env steps" if budget else "")
    lines = [
        f"apex-pong: {summary.get('algo')} ({how}) on {summary.get('env_preset')}, "
        f"{summary.get('obs')} observations: {state}",
        f"  time         {format_duration(float(summary.get('wall_time_s') or 0.0))}",
        f"  env steps    {steps:,} ({float(summary.get('env_steps_per_s') or 0.0):,.0f}/s), "
        f"learner updates {int(summary.get('learner_updates') or 0):,}, "
        f"episodes {int(summary.get('episodes') or 0):,}",
    ]
    ev = summary.get("eval")
    if ev:
        games = int(ev["episodes"])
        lines.append(
            f"  result       {_reward(ev['mean_reward'])} mean reward over {games} greedy game"
            f"{'s' if games != 1 else ''} (+20 is a 20-0 win)"
        )
    else:
        lines.append("  result       no greedy evaluation (eval_episodes = 0)")
    lines.append(
        f"  exploring    {_reward(summary.get('final_avg_reward_10'))} mean of the last 10 training "
        "episodes, with exploration (final_avg_reward_10)"
    )
    present = [name for name in RUN_FILES if (run_dir / name).exists()]
    if any(run_dir.glob("events.out.tfevents.*")):
        present.append("TensorBoard events")
    lines.append(f"  files        {run_dir}/ ({', '.join(present)})")
    lines.append(f"  next         apex-pong eval --checkpoint {run_dir} --video game.gif")
    return "\n".join(lines)
