"""The run directory: `config.toml`, `episodes.csv`, `checkpoint.pt`, `summary.json`.

Shared by the sequential trainer and the Ape-X runner (docs/reference.md, run directory). Every file that
replaces an earlier version is written to a temporary file in the same folder and renamed, so a
crash never leaves a half-written checkpoint or summary. Checkpoints hold only tensors, numbers,
strings, lists and dicts and are loaded with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import pickle
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any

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


def check_path_names(path: Path, what: str) -> None:
    """ValueError when a component of ``path`` (or the whole) is longer than its file system
    allows: the OS would refuse it only once the run had started writing."""
    probe = next((p for p in (path, *path.parents) if p.exists()), Path("."))
    try:
        name_max = os.pathconf(probe if probe.is_dir() else probe.parent, "PC_NAME_MAX")
        path_max = os.pathconf(probe if probe.is_dir() else probe.parent, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    for part in path.parts:
        if len(os.fsencode(part)) > name_max:
            raise ValueError(
                f"{what} {str(path)!r} has a name of {len(os.fsencode(part))} bytes; allowed: at most "
                f"{name_max} bytes a name on this file system"
            )
    if len(os.fsencode(str(path.absolute()))) >= path_max:
        raise ValueError(f"{what} {str(path)!r} is too long; allowed: under {path_max} bytes in all")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename.

    A write that fails part way (a full disk, a file size limit) removes the temporary file,
    leaves `path` as it was and raises OSError naming `path` (not the temporary file)."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """torch.save into memory, then :func:`atomic_write_bytes` (temporary file, fsync, rename).

    Serialising first keeps torch's own file writer (whose errors are RuntimeErrors without an
    errno) off the disk: a full disk is an OSError naming `path`, and the previous checkpoint
    stays as it was."""
    buffer = io.BytesIO()
    import torch  # here, not at the top: making a run directory needs no torch

    torch.save({"format": CHECKPOINT_FORMAT, **payload}, buffer)
    atomic_write_bytes(Path(path), buffer.getbuffer().tobytes())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint safely; a missing or corrupt file raises ValueError with the path."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise ValueError(f"checkpoint {str(path)!r} does not exist")
    try:
        import torch

        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch wraps every failure of its safe unpickler in "Weights only load failed"; only an
        # "Unsupported global" means the file is a real pickle of other Python objects.
        if "unsupported global" not in str(exc).lower():
            raise ValueError(f"checkpoint {str(path)!r} is corrupt or truncated (not a torch file)") from None
        # PyTorch's text here advises loading with weights_only=False, which can run any code the
        # file holds: never repeat that advice.
        raise ValueError(
            f"checkpoint {str(path)!r} is not an apex-pong checkpoint: it holds Python objects "
            "other than tensors, numbers, strings, lists and dicts, which are never loaded"
        ) from None
    except Exception as exc:  # torch raises many kinds for a damaged file
        raise ValueError(
            f"checkpoint {str(path)!r} is corrupt, truncated or not an apex-pong checkpoint "
            f"({type(exc).__name__})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT or "config" not in payload:
        raise ValueError(
            f"checkpoint {str(path)!r} is not an apex-pong checkpoint (format {CHECKPOINT_FORMAT})"
        )
    for key, kind in (("config", dict), ("learner", dict), ("counters", dict)):
        if not isinstance(payload.get(key), kind):
            raise ValueError(f"checkpoint {str(path)!r} is incomplete: {key!r} is missing or malformed")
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
        self._made_dirs: list[Path] = []
        self._saved_config: bytes | None = None
        self._names_at_open: set[str] = set()
        self._checkpoint_mtime: int | None = None
        self._episodes_at_open = 0
        self.records: dict[str, dict[str, Any]] = {}  # config.toml's record tables

    @classmethod
    def check_new(cls, cfg: TrainConfig) -> Path:
        """The folder a new run would use; ValueError if it exists and is not empty, or if the
        file system cannot hold its name (writes nothing). A folder holding only a lock file (a
        run that died before it wrote anything) counts as empty."""
        from apex_pong.run.lock import LOCK_NAME

        path = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        check_path_names(path, "run directory")
        if path.exists() and not path.is_dir():
            raise ValueError(f"run directory {str(path)!r} is a file; allowed: a new or empty folder")
        held = sorted(p.name for p in path.iterdir() if p.name != LOCK_NAME) if path.is_dir() else []
        if held:
            shown = ", ".join(held[:3]) + (", ..." if len(held) > 3 else "")
            run_files = {"checkpoint.pt", "episodes.csv", "summary.json"}
            what = "already holds a run" if run_files & set(held) else "is not empty"
            raise ValueError(
                f"run directory {str(path)!r} {what} ({shown}); "
                "use --resume to continue a run or pick another --run-dir"
            )
        return path

    @classmethod
    def create(
        cls,
        cfg: TrainConfig,
        records: dict[str, dict[str, Any]] | None = None,
        made_dirs: list[Path] | None = None,
    ) -> RunDir:
        """A new run's folder with its ``config.toml`` and an empty ``episodes.csv``.

        ``made_dirs``: the folders the caller made for it (what :meth:`discard` may remove)."""
        path = cls.check_new(cfg)
        run = cls(path)
        run.records = dict(records or {})
        if made_dirs is None:
            made_dirs = [p for p in (path, *path.parents) if not p.exists()]
            path.mkdir(parents=True, exist_ok=True)
        run._made_dirs = list(made_dirs)  # innermost first
        atomic_write_text(run.config_path, dump_toml(cfg, run.records))
        run._open_episodes(append=False)
        return run

    @classmethod
    def read_for_resume(cls, path: str | Path) -> tuple[RunDir, dict[str, Any], dict[str, Any]]:
        """The run, its saved settings and its checkpoint payload; reads only (nothing is written)."""
        run = cls(path)
        if not run.path.is_dir():
            raise ValueError(f"run directory {str(run.path)!r} does not exist")
        payload = load_checkpoint(run.checkpoint_path)
        settings = load_toml(run.config_path) if run.config_path.exists() else dict(payload["config"])
        run.records = load_records(run.config_path)
        return run, settings, payload

    @classmethod
    def open_for_resume(cls, path: str | Path) -> tuple[RunDir, dict[str, Any], dict[str, Any]]:
        """Returns the run, its saved settings and its checkpoint payload, ready to log episodes."""
        run, settings, payload = cls.read_for_resume(path)
        run.reopen(payload)
        return run, settings, payload

    def reopen(self, payload: dict[str, Any]) -> None:
        """Open a resumed run's episodes.csv for appending (after every check passed); rows
        written after the checkpoint ``payload`` are dropped first."""
        if self.config_path.exists():
            self._saved_config = self.config_path.read_bytes()
        self._names_at_open = {p.name for p in self.path.iterdir()}
        self._checkpoint_mtime = self.checkpoint_path.stat().st_mtime_ns
        counters = payload.get("counters") or {}
        if "episodes" in counters and self.episodes_path.exists():
            self._drop_episodes_after(int(counters["episodes"]))
        self._open_episodes(append=True)
        self._reload_recent_rewards()

    def holds_no_work(self) -> bool:
        """True while this run wrote no checkpoint (a new run) or kept the old one (a resume)
        and logged no episode: :meth:`discard` then loses nothing."""
        if self.num_episodes != self._episodes_at_open:
            return False
        if self._checkpoint_mtime is None:
            return not self.checkpoint_path.exists()
        path = self.checkpoint_path
        return path.exists() and path.stat().st_mtime_ns == self._checkpoint_mtime

    def discard(self) -> None:
        """Undo what this process wrote when a run fails before it starts (e.g. Ray could not be
        joined): a new run's files and folders go; a resumed run gets its config.toml back."""
        self.close()
        if not self.holds_no_work():
            return
        if self._checkpoint_mtime is not None:  # a resume: config.toml back, files it made gone
            if self._saved_config is not None:
                atomic_write_bytes(self.config_path, self._saved_config)
            for p in self.path.iterdir():
                if p.name not in self._names_at_open and p.is_file():
                    p.unlink(missing_ok=True)
            return
        # A new run's folder was empty when its lock was taken: all it holds is this run's.
        for p in self.path.iterdir() if self.path.is_dir() else ():
            if p.is_file() or p.is_symlink():
                p.unlink(missing_ok=True)
        for d in self._made_dirs:
            with contextlib.suppress(OSError):  # not empty: something else lives there
                d.rmdir()

    def _drop_episodes_after(self, kept: int) -> None:
        """Keep the first ``kept`` rows of episodes.csv (the checkpoint's count), drop the rest.

        A run killed after its last checkpoint logged episodes whose env steps the resumed run
        plays again; keeping them would count those steps twice and break the env-step order.
        The file is rewritten through a temporary file, so a crash here loses nothing.
        """
        with open(self.episodes_path, newline="") as fh:
            lines = fh.read().splitlines(keepends=True)
        if len(lines) <= kept + 1:
            return
        text = "".join(lines[: kept + 1])
        dropped = len(lines) - 1 - kept
        atomic_write_text(self.episodes_path, text)
        print(
            f"apex-pong: resume: {dropped} episode row(s) written after the checkpoint dropped "
            f"(their env steps are played again)",
            file=sys.stderr,
        )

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
        self._episodes_at_open = self.num_episodes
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
        try:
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
        except OSError as exc:  # a full disk: name the file (the CLI reports it in one line)
            raise OSError(exc.errno, exc.strerror, str(self.episodes_path)) from None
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
            # Never raises: a Redis that went away is counted, warned about once and retried
            # (the episodes wait for it); the run goes on with its run directory.
            self.store.send_episode(row)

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
