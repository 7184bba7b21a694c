"""The run directory: `config.toml`, `episodes.csv`, `checkpoint.pt`, `summary.json`.

Shared by the sequential trainer and the Ape-X runner (DESIGN.md section 5). Every file that
replaces an earlier version is written to a temporary file in the same folder and renamed, so a
crash never leaves a half-written checkpoint or summary. Checkpoints hold only tensors, numbers,
strings, lists and dicts and are loaded with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any

import torch

from apex_pong.config import TrainConfig, dump_toml, load_records, load_toml

EPISODE_FIELDS = (
    "episode",
    "actor",
    "reward",
    "length",
    "env_steps",
    "learner_updates",
    "medium_speed",
    "medium_step",
    "wall_time_s",
)
CHECKPOINT_FORMAT = 1


def default_run_dir(cfg: TrainConfig) -> Path:
    """runs/<preset>__<algo>[-apex<N>]__<seed>__<time> (CleanRL-style run identity)."""
    algo = cfg.algo if cfg.num_actors == 0 else f"{cfg.algo}-apex{cfg.num_actors}"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.env_preset}__{algo}__{cfg.seed}__{stamp}"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """torch.save to a temporary file, then rename over `path`."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save({"format": CHECKPOINT_FORMAT, **payload}, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint safely; a missing or corrupt file raises ValueError with the path."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise ValueError(f"checkpoint {str(path)!r} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged file
        raise ValueError(
            f"checkpoint {str(path)!r} is corrupt or not an apex-pong checkpoint: {exc}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT or "config" not in payload:
        raise ValueError(
            f"checkpoint {str(path)!r} is not an apex-pong checkpoint (format {CHECKPOINT_FORMAT})"
        )
    return payload


class RunDir:
    """One run's folder. `create` refuses to reuse a folder that already holds a run."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.config_path = self.path / "config.toml"
        self.episodes_path = self.path / "episodes.csv"
        self.checkpoint_path = self.path / "checkpoint.pt"
        self.summary_path = self.path / "summary.json"
        self._episodes_fh = None
        self._writer: Any = None
        self.recent_rewards: deque[float] = deque(maxlen=10)
        self.num_episodes = 0
        self.store: Any = None  # a RedisStore that also gets every episode (``--redis-url``)
        self.records: dict[str, dict[str, Any]] = {}  # config.toml's record tables

    @classmethod
    def create(cls, cfg: TrainConfig, records: dict[str, dict[str, Any]] | None = None) -> RunDir:
        path = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        run = cls(path)
        run.records = dict(records or {})
        existing = [p.name for p in (run.checkpoint_path, run.episodes_path, run.summary_path) if p.exists()]
        if existing:
            raise ValueError(
                f"run directory {str(path)!r} already holds a run ({', '.join(existing)}); "
                "use --resume to continue it or pick another --run-dir"
            )
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run.config_path, dump_toml(cfg, run.records))
        run._open_episodes(append=False)
        return run

    @classmethod
    def open_for_resume(cls, path: str | Path) -> tuple[RunDir, dict[str, Any], dict[str, Any]]:
        """Returns the run, its saved settings and its checkpoint payload."""
        run = cls(path)
        if not run.path.is_dir():
            raise ValueError(f"run directory {str(run.path)!r} does not exist")
        payload = load_checkpoint(run.checkpoint_path)
        settings = load_toml(run.config_path) if run.config_path.exists() else dict(payload["config"])
        run.records = load_records(run.config_path)
        run._open_episodes(append=True)
        run._reload_recent_rewards()
        return run, settings, payload

    def write_config(self, cfg: TrainConfig) -> None:
        atomic_write_text(self.config_path, dump_toml(cfg, self.records))

    # -------------------------------------------------------------- episodes
    def _open_episodes(self, append: bool) -> None:
        new = not (append and self.episodes_path.exists())
        if not new:
            self._upgrade_episodes()
        self._episodes_fh = open(self.episodes_path, "a" if not new else "w", newline="")  # noqa: SIM115
        self._writer = csv.writer(self._episodes_fh)
        if new:
            self._writer.writerow(EPISODE_FIELDS)
            self._episodes_fh.flush()

    def _upgrade_episodes(self) -> None:
        """An episodes.csv of an older version (fewer columns) gets today's header; the
        columns it lacks stay empty in its old rows."""
        with open(self.episodes_path, newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows or tuple(rows[0]) == EPISODE_FIELDS:
            return
        header = rows[0]
        out = [",".join(EPISODE_FIELDS)]
        for row in rows[1:]:
            values = dict(zip(header, row))
            out.append(",".join(values.get(name, "") for name in EPISODE_FIELDS))
        atomic_write_text(self.episodes_path, "\n".join(out) + "\n")

    def _reload_recent_rewards(self) -> None:
        with open(self.episodes_path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        self.num_episodes = len(rows)
        for row in rows[-10:]:
            self.recent_rewards.append(float(row["reward"]))

    def log_episode(
        self,
        actor: int,
        reward: float,
        length: int,
        env_steps: int,
        learner_updates: int,
        medium_speed: float,
        medium_step: int,
        wall_time_s: float,
    ) -> None:
        self.num_episodes += 1
        self.recent_rewards.append(float(reward))
        self._writer.writerow(
            (
                self.num_episodes,
                actor,
                f"{reward:g}",
                int(length),
                int(env_steps),
                int(learner_updates),
                f"{medium_speed:.6g}",
                int(medium_step),
                f"{wall_time_s:.3f}",
            )
        )
        # Episodes are rare (thousands of steps each): flush each, so `tail -f` and plots see it.
        self._episodes_fh.flush()
        if self.store is not None:
            row = {
                "episode": self.num_episodes,
                "actor": int(actor),
                "reward": float(reward),
                "length": int(length),
                "env_steps": int(env_steps),
                "learner_updates": int(learner_updates),
                "medium_speed": float(medium_speed),
                "medium_step": int(medium_step),
                "wall_time_s": float(wall_time_s),
            }
            try:
                self.store.add_episodes([row])
            except Exception as exc:  # Redis went away: the run goes on with its run directory
                print(f"apex-pong: warning: episodes no longer go to Redis ({exc})", file=sys.stderr)
                self.store = None

    def flush(self) -> None:
        if self._episodes_fh is not None:
            self._episodes_fh.flush()

    @property
    def avg_reward_10(self) -> float | None:
        if not self.recent_rewards:
            return None
        return sum(self.recent_rewards) / len(self.recent_rewards)

    # -------------------------------------------------------------- summary
    def write_summary(self, summary: dict[str, Any]) -> None:
        atomic_write_text(self.summary_path, json.dumps(summary, indent=2, sort_keys=True) + "\n")

    def close(self) -> None:
        if self._episodes_fh is not None:
            self._episodes_fh.close()
            self._episodes_fh = None


def read_episodes(path: str | Path) -> list[dict[str, Any]]:
    """Rows of an episodes.csv (a run directory or the file), numbers converted."""
    path = Path(path)
    if path.is_dir():
        path = path / "episodes.csv"
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for row in rows:
        out.append(
            {
                "episode": int(row["episode"]),
                "actor": int(row["actor"]),
                "reward": float(row["reward"]),
                "length": int(row["length"]),
                "env_steps": int(row["env_steps"]),
                "learner_updates": int(row["learner_updates"]),
                "medium_speed": float(row["medium_speed"]),
                "medium_step": int(row["medium_step"]) if row.get("medium_step") else None,
                "wall_time_s": float(row["wall_time_s"]),
            }
        )
    return out
