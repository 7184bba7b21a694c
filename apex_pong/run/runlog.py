"""The run's logs on disk: ``metrics.csv``, ``evals.csv`` and TensorBoard event files.

Both trainers hand a :class:`RunLog` what they already export to Prometheus, so a run without a
Prometheus keeps it too:

- ``metrics.csv``: one row every ``log_interval`` env steps (the first report at or past each
  multiple of the interval): ``env_steps, wall_time_s, learner_updates, loss, q_mean,
  grad_norm, noisy_sigma, epsilon, replay_size, env_steps_per_s, updates_per_s``. The rates are
  over the rows' interval; an empty cell is a value the run did not have yet (no update before
  ``learning_starts``, no sigma in a DQN run).
- ``evals.csv``: one row per greedy evaluation (the periodic ones and the last):
  ``env_steps, wall_time_s, learner_updates, episodes, mean_reward, std_reward, min_reward,
  max_reward, snapshot_wall_time_s`` (std is the population standard deviation over the games;
  ``env_steps`` and ``learner_updates`` are those at which the evaluated weights were taken, at
  ``snapshot_wall_time_s``; ``wall_time_s`` is when the games ended).
- ``events.out.tfevents.*`` in the run directory itself, so ``tensorboard --logdir runs`` lists
  every run by its folder's name: the same values under ``train/``, ``explore/``, ``replay/``,
  ``speed/`` and ``eval/``, with the env steps as the step. Written with tensorboardX (a writer
  only; ``pip install tensorboard`` to view them).

A resumed run continues the same files: rows past the checkpoint's env steps (written after the
last checkpoint of a run that crashed) are dropped first, and TensorBoard is told to purge events
past that step, so every curve stays a function of the env steps.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from apex_pong.run.rundir import atomic_write_text

__all__ = ["EVAL_FIELDS", "METRIC_FIELDS", "RunLog", "read_csv"]

METRIC_FIELDS = (
    "env_steps",
    "wall_time_s",
    "learner_updates",
    "loss",
    "q_mean",
    "grad_norm",
    "noisy_sigma",
    "epsilon",
    "replay_size",
    "env_steps_per_s",
    "updates_per_s",
)
EVAL_FIELDS = (
    "env_steps",
    "wall_time_s",
    "learner_updates",
    "episodes",
    "mean_reward",
    "std_reward",
    "min_reward",
    "max_reward",
    "snapshot_wall_time_s",
)
TB_TAGS = {
    "loss": "train/loss",
    "q_mean": "train/q_mean",
    "grad_norm": "train/grad_norm",
    "noisy_sigma": "train/noisy_sigma",
    "epsilon": "explore/epsilon",
    "replay_size": "replay/size",
    "env_steps_per_s": "speed/env_steps_per_s",
    "updates_per_s": "speed/updates_per_s",
    "learner_updates": "train/learner_updates",
}


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.6g}"
    return str(value)


def read_csv(path: str | Path) -> list[dict[str, float | None]]:
    """Rows of a metrics.csv or evals.csv as numbers (None for an empty cell)."""
    with open(path, newline="") as fh:
        return [{k: (float(v) if v != "" else None) for k, v in row.items()} for row in csv.DictReader(fh)]


class _CsvLog:
    """An append-only CSV with a header; on reopen, rows past ``keep_until`` env steps are dropped."""

    def __init__(self, path: Path, fields: tuple[str, ...], keep_until: int | None) -> None:
        self.path = path
        self.fields = fields
        if keep_until is not None and path.exists():
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            if rows and tuple(rows[0]) == fields:
                kept = [r for r in rows[1:] if r and float(r[0]) <= keep_until]
                if len(kept) != len(rows) - 1:
                    text = "".join(",".join(r) + "\r\n" for r in [list(fields), *kept])
                    atomic_write_text(path, text)
            else:  # another layout (an older version): start over beside it
                path.rename(path.with_suffix(".old.csv"))
        new = not path.exists()
        self._fh = open(path, "a", newline="")  # noqa: SIM115
        self._writer = csv.writer(self._fh)
        if new:
            self._writer.writerow(fields)
            self._fh.flush()

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow([_cell(row.get(k)) for k in self.fields])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class RunLog:
    """metrics.csv, evals.csv and TensorBoard events of one run (see the module docstring).

    Args:
        run_dir: the run's folder.
        interval: env steps between metric rows (>= 1).
        start_env_steps, start_wall_time_s, start_learner_updates: where the run (re)starts; a
            resumed run passes its checkpoint's counters.
        resumed: keep and continue the existing files.
        tensorboard: write event files too.
    """

    def __init__(
        self,
        run_dir: str | Path,
        interval: int,
        *,
        start_env_steps: int = 0,
        start_wall_time_s: float = 0.0,
        start_learner_updates: int | None = None,
        resumed: bool = False,
        tensorboard: bool = True,
    ) -> None:
        if isinstance(interval, bool) or not isinstance(interval, int) or interval < 1:
            raise ValueError(f"log_interval={interval!r} is out of range; allowed: an integer >= 1")
        self.path = Path(run_dir)
        self.interval = interval
        keep = int(start_env_steps) if resumed else None
        self._metrics = _CsvLog(self.path / "metrics.csv", METRIC_FIELDS, keep)
        self._evals = _CsvLog(self.path / "evals.csv", EVAL_FIELDS, keep)
        self._last = (int(start_env_steps), float(start_wall_time_s), start_learner_updates)
        self._next = (int(start_env_steps) // interval + 1) * interval
        if not resumed:
            self._next = 0  # the first report (env step 0 or a little past it) gets a row
        self._tb: Any = None
        # The event file is opened with the first scalar: importing tensorboardX imports torch
        # (1-2 s), which a distributed run's driver must not pay before Ray starts, and a run
        # that fails before its first row leaves no event file behind.
        self._tb_wanted = bool(tensorboard)
        self._purge_step = int(start_env_steps) + 1 if resumed else None

    def _board(self) -> Any:
        """The TensorBoard writer, opened on first use (None when off or unavailable)."""
        if self._tb is None and self._tb_wanted:
            self._tb_wanted = False
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(
                    logdir=str(self.path),
                    purge_step=self._purge_step,
                    flush_secs=10,
                    # The writer names its file by the second and the host: a resume within the
                    # same second would otherwise write into (and replace) the first file.
                    filename_suffix=f".{os.getpid()}.{time.time_ns()}",
                )
            except Exception as exc:  # the CSVs still hold everything
                print(f"apex-pong: warning: no TensorBoard events ({exc})", file=sys.stderr)
        return self._tb

    @classmethod
    def for_run(cls, run_dir: str | Path, cfg: Any, resume: dict[str, Any] | None) -> RunLog:
        """The trainers' way in: the interval from ``cfg.log_interval``, the start from ``resume``."""
        counters = resume["counters"] if resume else {}
        return cls(
            run_dir,
            int(cfg.log_interval),
            start_env_steps=int(counters.get("env_steps", 0)),
            start_wall_time_s=float(counters.get("wall_time_s", 0.0)),
            start_learner_updates=int(counters.get("learner_updates", 0)),
            resumed=resume is not None,
        )

    def due(self, env_steps: int) -> bool:
        """True when ``env_steps`` reached the next row's step (cheap: call it every step)."""
        return env_steps >= self._next

    def metrics(
        self, env_steps: int, wall_time_s: float, learner_updates: int, **values: float | None
    ) -> None:
        """One metrics row (rates over the interval since the previous row) and its TB scalars."""
        unknown = set(values) - set(METRIC_FIELDS)
        if unknown:
            raise ValueError(f"unknown metric(s) {sorted(unknown)}; allowed: {', '.join(METRIC_FIELDS[3:9])}")
        last_steps, last_wall, last_updates = self._last
        dt = wall_time_s - last_wall
        row: dict[str, Any] = {
            "env_steps": int(env_steps),
            "wall_time_s": round(float(wall_time_s), 3),
            "learner_updates": int(learner_updates),
            **{k: (None if v is None else float(v)) for k, v in values.items()},
        }
        if dt > 0 and env_steps > last_steps:
            row["env_steps_per_s"] = (env_steps - last_steps) / dt
            if last_updates is not None:
                row["updates_per_s"] = (learner_updates - last_updates) / dt
        self._last = (int(env_steps), float(wall_time_s), int(learner_updates))
        self._next = (int(env_steps) // self.interval + 1) * self.interval
        self._metrics.write(row)
        board = self._board()
        if board is not None:
            for key, tag in TB_TAGS.items():
                value = row.get(key)
                if value is not None and math.isfinite(float(value)):
                    board.add_scalar(tag, float(value), int(env_steps), walltime=None)

    def eval(self, env_steps: int, wall_time_s: float, result: dict[str, Any], learner_updates: int) -> None:
        """One evaluations row from an ``evaluate`` result (its ``rewards`` give the spread)."""
        rewards = [float(r) for r in result.get("rewards") or [result["mean_reward"]]]
        mean = sum(rewards) / len(rewards)
        std = math.sqrt(sum((r - mean) ** 2 for r in rewards) / len(rewards))
        row = {
            "env_steps": int(env_steps),
            "wall_time_s": round(float(wall_time_s), 3),
            "learner_updates": int(learner_updates),
            "episodes": len(rewards),
            "mean_reward": float(result["mean_reward"]),
            "std_reward": std,
            "min_reward": min(rewards),
            "max_reward": max(rewards),
            "snapshot_wall_time_s": result.get("snapshot_wall_time_s"),
        }
        self._evals.write(row)
        board = self._board()
        if board is not None:
            board.add_scalar("eval/mean_reward", row["mean_reward"], int(env_steps))
            board.add_scalar("eval/std_reward", std, int(env_steps))

    def close(self) -> None:
        self._tb_wanted = False
        self._metrics.close()
        self._evals.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None
