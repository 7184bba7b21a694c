"""Figure 7's re-evaluation: greedy scores of the weights before and after fine-tuning, on both media."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

from apex_pong.config import config_from_dict
from apex_pong.experiments.paper import FIRST_GAMES, FORGETTING_GAMES, TARGET_WINDOW
from apex_pong.experiments.planner import Experiment
from apex_pong.experiments.runspec import RunSpec
from apex_pong.experiments.tables import run_rows

EVAL_SEED = 424_242  # seed of the forgetting table's greedy games (the same games for every model)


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
    forgetting on the medium trained on first, and the fine-tuning episodes to 90% of the
    pre-shift score; ``first_games_mean``: the mean reward of the first :data:`FIRST_GAMES`
    fine-tuning games (training games, with the run's exploration). ``baseline_*`` are on that
    first medium (fig7: the baseline; pomdp: the changing medium, also written as ``changing_*``)."""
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
                f"{base}_before": before_base,
                f"{base}_after": after_base,
                f"{new}_before": before_new,
                f"{new}_after": after_new,
                "target_90pct": threshold if before_base > 0 else math.nan,
                "episodes_to_90pct": reach,
                "first_games_mean": float(sum(rewards[:FIRST_GAMES]) / len(rewards[:FIRST_GAMES]))
                if rewards
                else math.nan,
                "finetune_episodes": len(rewards),
            }
        )
        log(
            f"{ft.label} seed {ft.seed}: {base} {before_base:+.1f} -> {after_base:+.1f} after "
            f"fine-tuning; {new} {before_new:+.1f} -> {after_new:+.1f}"
        )
    return rows
