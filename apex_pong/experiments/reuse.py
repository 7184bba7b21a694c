"""What an earlier invocation left that can be reused: finished, resumable or refused runs and folders."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig, config_from_dict
from apex_pong.experiments.runspec import RunSpec

#: Setting groups that decide what a run learns; a finished or cut-off run of an experiment is
#: reused only when its config.toml matches this version's in all of them. The other groups
#: (distributed: Ray calls and placement; run: threads, evaluation, logging) change its speed.
LEARNING_GROUPS = ("algorithm", "learning rule", "exploration", "replay", "env")
LEARNING_KEYS = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.metadata["group"] in LEARNING_GROUPS
)


def read_identity(folder: Path) -> dict[str, Any] | None:
    """The identity an experiment folder's experiment.json records; None when it has none."""
    from apex_pong.config.reading import read_small_text

    path = folder / "experiment.json"
    if not os.path.exists(path):
        return None
    text = read_small_text(path, "experiment file")  # a FIFO, a device, ...: one line
    try:
        return dict(json.loads(text)["identity"])
    except (ValueError, KeyError, TypeError):
        raise ValueError(f"{str(path)!r} is not an apex-pong experiment file") from None


def check_identity(folder: Path, identity: dict[str, Any]) -> None:
    """Refuse (ValueError, one line) an experiment folder that holds the experiment with another
    ``identity`` than it would run with now."""
    saved = read_identity(folder)
    if saved is not None and saved != identity:
        diff = ", ".join(
            f"{k}={saved.get(k)!r}"
            for k in sorted(set(saved) | set(identity))
            if saved.get(k) != identity.get(k)
        )
        raise ValueError(
            f"{str(folder)!r} holds this experiment with other settings ({diff}); "
            "pass the same settings to continue it or another --out"
        )


def check_run_settings(spec: RunSpec) -> None:
    """Refuse (ValueError, one line) a run directory trained with other learning settings than
    ``spec`` would train with now, e.g. by an apex-pong of other defaults: reusing it would mix
    two learning rules in one figure (or fine-tune in fig7 with another one)."""
    from apex_pong.config import load_toml

    state = run_state(spec)
    if state not in ("done", "resume"):
        return  # new, or cut off before its first checkpoint: trained from the start
    path = spec.path / "config.toml"
    try:
        # A setting the run's version did not have yet reads as its default here.
        saved = config_from_dict(load_toml(path)).to_dict()
    except ValueError as exc:
        raise ValueError(
            f"{str(spec.path)!r} cannot be reused: its settings do not load ({exc}); "
            "use another --out, or remove that run to train it again"
        ) from None
    now = config_from_dict(spec.overrides).to_dict()
    differ = [k for k in LEARNING_KEYS if saved.get(k) != now.get(k)]
    if differ:
        what = ", ".join(f"{k}={saved.get(k)!r} (now {now.get(k)!r})" for k in differ)
        raise ValueError(
            f"{str(spec.path)!r} was trained with other settings: {what}; "
            "use another --out, or remove that run to train it again"
        )
    # A cut-off run resumes from its checkpoint; fig7 fine-tunes from the pretraining run's and
    # scores both runs' weights (forgetting.csv): a corrupt one is refused now, not mid-way.
    if state == "resume" or spec.phase in ("pretrain", "finetune"):
        from apex_pong.run.rundir import load_checkpoint

        try:
            load_checkpoint(spec.path / "checkpoint.pt")
        except ValueError as exc:
            raise ValueError(
                f"{str(spec.path)!r} cannot be reused: {exc}; "
                "use another --out, or remove that run to train it again"
            ) from None


def run_state(spec: RunSpec) -> str:
    """``done``, ``resume`` (checkpoint present), ``stale`` (files but no checkpoint) or ``new``."""
    summary = load_summary(spec.path)
    if summary is not None and is_finished(spec, summary):
        return "done"
    if (spec.path / "checkpoint.pt").is_file():
        return "resume"
    if spec.path.is_dir() and any(spec.path.iterdir()):
        return "stale"
    return "new"


def load_summary(path: Path) -> dict[str, Any] | None:
    """A run's summary.json; None when it has none or it holds no JSON object. One the OS will
    not read as a small text file (a folder, a FIFO, a device) is a ValueError naming it."""
    from apex_pong.config.reading import read_small_text

    file = Path(path) / "summary.json"
    if not os.path.exists(file):
        return None
    text = read_small_text(file, "run summary")
    try:
        summary = json.loads(text)
    except ValueError:
        return None
    return summary if isinstance(summary, dict) else None


def is_finished(spec: RunSpec, summary: dict[str, Any]) -> bool:
    """Whether a run of ``summary`` is done: not stopped, no error, at its env steps and episodes."""
    if summary.get("interrupted") or summary.get("error"):
        return False
    if int(summary.get("env_steps", 0)) < spec.env_steps:
        return False
    return not (spec.episodes_target and int(summary.get("episodes", 0)) < spec.episodes_target)


def extended_env_steps(spec: RunSpec) -> int:
    """Env steps to resume to: the budget's, or, short of the episode target, enough for it."""
    summary = load_summary(spec.path)
    if not summary or not spec.episodes_target or summary.get("interrupted"):
        return spec.env_steps
    episodes = int(summary.get("episodes", 0))
    if episodes >= spec.episodes_target:
        return spec.env_steps
    done = int(summary.get("env_steps", 0))
    per_episode = done / max(1, episodes)
    more = int((spec.episodes_target - episodes) * per_episode * 1.1)
    return done + max(10_000, more)
