"""The run lifecycle both trainers share: one object owns a run directory from open to close.

:class:`RunLifecycle` acts on a checked :class:`~apex_pong.run.plan.RunPlan`:

1. ``open``: take the run's lock (one process per run directory), check that a resumed
   checkpoint did not change since it was checked, bind the metrics port, and only then write:
   ``config.toml`` and ``episodes.csv`` of a new run, or a resumed run's files trimmed back to its
   checkpoint. Then the Redis store, the progress bar and the run's logs (``metrics.csv``,
   ``evals.csv``, TensorBoard). Whatever fails here is undone and released.
2. While the trainer plays and learns: the start counters of a resume, the learner's starting
   state (a resume's, or a fine-tuning source's weights), :meth:`checkpoint` (the run's identity
   in every checkpoint; the replay beside it with ``checkpoint_replay``), :meth:`evaluate` (the
   greedy games, one seed for every evaluation of a run) and :meth:`log_eval`.
3. ``finish``: the summary (``status`` ``finished``, ``stopped`` after Ctrl-C or ``failed`` with
   the ``error``), written to ``summary.json`` and the store.
4. ``close`` (``__exit__``, in a ``finally``): the logs, the store, the exporter and the lock are
   released however the run ended; a run that raised gets a ``failed`` summary beside its last
   good checkpoint.

The trainers keep only how steps are played and learned: :mod:`apex_pong.training.sequential`
(one process) and :mod:`apex_pong.apex.runner` (Ape-X on Ray).
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig
from apex_pong.run.lock import RunLock
from apex_pong.run.plan import IDENTITY_TABLE, RunPlan, settings_hash
from apex_pong.run.records import EpisodeLog, checkpoint_payload, open_metrics, run_summary
from apex_pong.run.rundir import RunDir, save_checkpoint

__all__ = ["EVAL_SEED_OFFSET", "NotStarted", "RunLifecycle"]

# Greedy evaluations play seeds apart from the training games' (seed, seed + 1000 k, ...).
EVAL_SEED_OFFSET = 10_000


class NotStarted(ValueError):
    """A run that failed before it did any work (what it wrote was undone)."""


class RunLifecycle:
    """One run directory, owned from :meth:`open` to :meth:`close` (a context manager)."""

    def __init__(self, plan: RunPlan) -> None:
        self.plan = plan
        self.cfg: TrainConfig = plan.cfg
        self.path = Path(plan.path)
        self.lock = RunLock(self.path)
        self.dir: RunDir | None = None
        self.metrics: Any = None
        self.store: Any = None
        self.progress: Any = None
        self.run_log: Any = None
        self.episodes: EpisodeLog | None = None
        self.summary: dict[str, Any] | None = None
        # What the trainer reports at any moment (env steps, updates, ...): a failed run's summary.
        self.summary_fields: Callable[[], dict[str, Any]] | None = None
        counters = (plan.resume or {}).get("counters", {})
        self.start_env_steps = int(counters.get("env_steps", 0))
        self.wall_offset = float(counters.get("wall_time_s", 0.0))
        self.resumes = int(counters.get("resumes", 0)) + 1 if plan.resume is not None else 0
        self.start_counters: dict[str, Any] = dict(counters)
        self.t0 = time.perf_counter()
        self._opened = False

    # ------------------------------------------------------------------ open / close
    @property
    def resume(self) -> dict[str, Any] | None:
        return self.plan.resume

    @property
    def eval_seed(self) -> int:
        return int(self.cfg.seed) + EVAL_SEED_OFFSET

    def open(self, actors: list[int]) -> RunLifecycle:
        """Lock, bind, then write (see the module docstring); undone when any step fails."""
        try:
            self._open_files()
            self.metrics.register_actors(actors)
            from apex_pong.run.runlog import RunLog
            from apex_pong.store import open_store
            from apex_pong.telemetry.progress import Progress

            self.store = open_store(self.cfg, self.path.name, on_error=self.metrics.store_error)
            self.dir.store = self.store
            self.progress = Progress(total=self.cfg.env_steps, enabled=self.cfg.progress,
                                     initial=self.start_env_steps)  # fmt: skip
            self.run_log = RunLog.for_run(self.path, self.cfg, self.resume)
            self.episodes = EpisodeLog(self.dir, self.metrics, self.progress)
        except BaseException:
            self._release()
            if self.dir is not None:
                self.dir.discard()
            self.lock.release()
            raise
        self._opened = True
        self.t0 = time.perf_counter()
        return self

    def _open_files(self) -> None:
        plan, cfg = self.plan, self.cfg
        if plan.resume is not None:
            self.lock.acquire()
            ckpt = self.path / "checkpoint.pt"
            if not ckpt.exists() or ckpt.stat().st_mtime_ns != plan.checkpoint_mtime:
                raise ValueError(
                    f"run directory {str(self.path)!r} changed while it was checked (its checkpoint was "
                    "rewritten); allowed: a run no other process writes (check again with --resume)"
                )
        self.metrics = open_metrics(cfg, self.path.name, actors=[])  # a busy port: refused here
        if plan.resume is not None:
            run = RunDir(self.path)
            run.records = dict(plan.records)
            run.reopen(plan.resume)
            self.dir = run
            run.write_config(cfg)
            return
        made = _make_dirs(self.path)
        try:
            self.lock.acquire()
        except BaseException:
            _remove_empty(made)
            raise
        self.dir = RunDir.create(cfg, plan.records, made_dirs=made)

    def close(self) -> None:
        """Release everything the run holds (idempotent): logs, store, exporter, files, lock."""
        self._release()
        if self.dir is not None:
            self.dir.close()
        self.lock.release()

    def _release(self) -> None:
        for part, how in ((self.progress, "close"), (self.run_log, "close")):
            if part is not None:
                with contextlib.suppress(Exception):
                    getattr(part, how)()
        if self.store is not None:
            store, self.store = self.store, None
            with contextlib.suppress(Exception):
                if self.summary is not None:
                    store.finish(self.summary)
                store.close()
        if self.metrics is not None:
            metrics, self.metrics = self.metrics, None
            with contextlib.suppress(Exception):
                if self.summary is not None:
                    metrics.await_final_scrape()  # a short run's last figures reach Prometheus
                metrics.close()

    def __enter__(self) -> RunLifecycle:
        return self

    def __exit__(self, kind: Any, exc: BaseException | None, tb: Any) -> None:
        try:
            if exc is not None and self._opened and self.summary is None:
                self._write_failed(exc)
        finally:
            self.close()

    def holds_no_work(self) -> bool:
        return self.dir is None or self.dir.holds_no_work()

    def discard(self) -> None:
        """Undo what :meth:`open` wrote (a run that failed before any work); releases all."""
        self._opened = False
        self._release()
        if self.dir is not None:
            self.dir.discard()
        self.lock.release()

    # ------------------------------------------------------------------ the learner's start
    def load_learner(self, core: Any) -> None:
        """Give a fresh learner core its starting state: a resume's (weights, optimizer,
        counters) or a fine-tuning source's weights (:mod:`apex_pong.run.init_from`)."""
        if self.resume is not None:
            core.load_state_dict(self.resume["learner"])
        elif self.plan.init_source is not None:
            from apex_pong.run.init_from import fine_tune_state

            fine_tune_state(core, self.plan.init_source.payload)

    def learner_state(self, make_core: Callable[[], Any]) -> dict[str, Any] | None:
        """The learner's starting state as a state dict (None: a fresh learner), for a learner
        built elsewhere (the Ape-X learner actor); ``make_core`` builds a CPU core when needed."""
        if self.resume is not None:
            return self.resume["learner"]
        if self.plan.init_source is None:
            return None
        core = make_core()
        self.load_learner(core)
        return core.state_dict()

    # ------------------------------------------------------------------ while it runs
    def wall(self) -> float:
        return self.wall_offset + time.perf_counter() - self.t0

    def checkpoint(self, learner_state: dict[str, Any], env_steps: int, **counters: Any) -> None:
        """Write ``checkpoint.pt`` (temporary file and rename): the settings, the learner's state,
        the run's counters and its identity. An OSError (a full disk) names the file."""
        assert self.dir is not None
        payload = checkpoint_payload(
            self.cfg,
            learner_state,
            {
                "env_steps": int(env_steps),
                "learner_updates": int(learner_state.get("num_updates", 0)),
                "wall_time_s": self.wall(),
                "episodes": self.dir.num_episodes,
                "resumes": self.resumes,
                **counters,
            },
        )
        payload["identity"] = {
            "run_id": self.plan.records.get(IDENTITY_TABLE, {}).get("id"),
            "settings_hash": settings_hash(self.cfg),
        }
        self.dir.flush()
        save_checkpoint(self.dir.checkpoint_path, payload)

    # ------------------------------------------------------------------ replay snapshots
    def replay_path(self, shard: int | None = None) -> Path:
        """Where ``checkpoint_replay`` writes the replay: ``replay.npz`` (one process) or
        ``replay-S.npz`` (Ape-X shard S), beside ``checkpoint.pt``."""
        return self.path / ("replay.npz" if shard is None else f"replay-{shard}.npz")

    def replay_tag(self, env_steps: int) -> dict[str, Any]:
        """What a replay snapshot written with a checkpoint at ``env_steps`` says of itself."""
        return {"run_id": self.plan.run_id, "env_steps": int(env_steps)}

    def replay_to_restore(self, shard: int | None = None) -> Path | None:
        """The snapshot a resumed run's replay starts from: the one written with the checkpoint
        it resumes (same run, same env steps). One written after it (the run died between the
        two files) is set aside as ``.stale`` and the replay starts empty, which is said."""
        if self.resume is None or not self.cfg.checkpoint_replay:
            return None
        from apex_pong.replay.snapshot import read_replay_header

        path = self.replay_path(shard)
        if not path.exists():
            self.say(f"apex-pong: resume: no {path.name} (the checkpoint was written without "
                     "--checkpoint-replay): the replay starts empty")  # fmt: skip
            return None
        try:
            meta = read_replay_header(path).get("meta", {})
        except ValueError as exc:
            meta = {"error": str(exc)}
        want = self.replay_tag(self.start_env_steps)
        if {k: meta.get(k) for k in want} == want:
            return path
        stale = path.with_name(path.name + ".stale")
        path.replace(stale)
        self.say(
            f"apex-pong: resume: {path.name} is not the checkpoint's (its env steps "
            f"{meta.get('env_steps')}, the checkpoint's {self.start_env_steps}); kept as {stale.name}, "
            "the replay starts empty"
        )
        return None

    def say(self, text: str) -> None:
        """A line for the user: above the progress bar, or on stderr without one."""
        if self.progress is not None and self.progress.enabled:
            self.progress.write(text)
        else:
            print(text, file=sys.stderr, flush=True)

    def evaluate(self, network: Any, device: Any = "cpu") -> dict[str, Any]:
        """The run's greedy games with ``network`` (same seed for every evaluation of a run)."""
        from apex_pong.run.evaluate import evaluate

        return evaluate(network, self.cfg.env_kwargs(), self.cfg.eval_episodes, seed=self.eval_seed,
                        device=device)  # fmt: skip

    def log_eval(
        self, result: dict[str, Any], env_steps: int, learner_updates: int, *, final: bool = False
    ) -> None:
        """Record an evaluation in ``evals.csv`` and TensorBoard, and say it above the bar."""
        result["env_steps"] = int(env_steps)
        self.run_log.eval(int(env_steps), self.wall(), result, int(learner_updates))
        if not final:
            self.progress.write(f"eval at {env_steps} env steps: mean reward {result['mean_reward']:+.2f}")

    def final_eval_due(self, last_eval: dict[str, Any] | None, env_steps: int) -> bool:
        """Whether the run's end needs greedy games of its own (none yet at these env steps)."""
        return bool(self.cfg.eval_episodes) and (last_eval is None or last_eval.get("env_steps") != env_steps)

    # ------------------------------------------------------------------ the end
    def finish(self, fields: dict[str, Any], *, stopped: bool, error: str | None = None) -> dict[str, Any]:
        """Write ``summary.json`` from the trainer's ``fields``; returns the summary."""
        assert self.dir is not None
        self.progress.close()
        self.run_log.close()
        self.dir.flush()
        summary = self._summary(fields, stopped=stopped, error=error)
        self.dir.write_summary(summary)
        self.summary = summary
        return summary

    def _summary(self, fields: dict[str, Any], *, stopped: bool, error: str | None) -> dict[str, Any]:
        fields = dict(fields)
        env_steps = int(fields.pop("env_steps", self.start_env_steps))
        status = (
            "failed" if error else ("stopped" if stopped or env_steps < self.cfg.env_steps else "finished")
        )
        summary = run_summary(
            self.cfg,
            env_steps=env_steps,
            start_env_steps=self.start_env_steps,
            started=self.t0,
            learner_updates=int(fields.pop("learner_updates", self.start_counters.get("learner_updates", 0))),
            weights_version=int(fields.pop("weights_version", 0)),
            run=self.dir,
            wall_time_s=self.wall(),
            last_eval=fields.pop("last_eval", None),
            interrupted=status != "finished",
            replay_inserts=int(fields.pop("replay_inserts", 0)),
            last_loss=fields.pop("last_loss", None),
            **fields,
        )
        summary["status"] = status
        summary["error"] = error
        return summary

    def _write_failed(self, exc: BaseException) -> None:
        """A run that raised: ``summary.json`` says ``failed`` and why, or ``stopped`` for a
        Ctrl-C that came where no stop flag was listening (best effort: on a full disk even that
        may not fit); the last good checkpoint stays as it is."""
        from apex_pong.run.errors import one_line

        fields: dict[str, Any] = {}
        if self.summary_fields is not None:
            with contextlib.suppress(Exception):
                fields = self.summary_fields()
        why = None if isinstance(exc, KeyboardInterrupt) else one_line(exc)  # Ctrl-C: stopped
        with contextlib.suppress(Exception):
            self.summary = self._summary(fields, stopped=True, error=why)
            self.dir.write_summary(self.summary)


def _make_dirs(path: Path) -> list[Path]:
    """Make ``path`` and its missing parents; returns those made (innermost first). An OSError
    (a read-only folder, a name too long) is a ValueError naming the path; nothing is left."""
    missing = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _remove_empty(missing)
        raise ValueError(
            f"run directory {str(path)!r} cannot be made ({exc.strerror or exc}); allowed: a folder this "
            "process can create and write"
        ) from None
    return missing


def _remove_empty(dirs: list[Path]) -> None:
    for d in dirs:
        with contextlib.suppress(OSError):  # not empty: something else lives there
            d.rmdir()
