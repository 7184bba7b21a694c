"""One changing medium for a whole distributed run (``--medium-sync shared``).

Without it every game of every actor has a medium of its own (the random walk restarts with each
game). With ``medium_sync = "shared"`` (Ape-X only; medium ``random_walk`` or a schedule) the run
has ONE medium, so that at any medium step every game of every actor sees the same speed:

- **The medium** is a sequence of speeds, one per *medium step* m = 0, 1, 2, ...:
  :class:`MediumWalk`. The random walk starts at ``refraction_speed`` (m = 0) and each step adds
  ``medium_sigma * z_m``, clipped to [0.5, 2] x ``refraction_speed``; its draws z_m come from one
  generator seeded from the run's seed, so the walk is a fixed function of (seed, m) that every
  process computes the same way. A schedule gives the speed of its entry at m.
- **The clock**: one medium step is one vector step of the whole run, that is N x K env steps
  (N actors of K games): the run's env steps divided by its number of games.
- **The owner**, :class:`MediumClock`, lives in the runner (the driver process, which counts the
  run's env steps) and is the only one that advances the clock. Each chunk of env steps it hands
  to an actor carries the medium step that chunk starts at: ``m0 = max(E // (N K), next_i)``
  with E the env steps the run has counted so far and ``next_i`` the step after the last one
  actor i played. Each vector step of the chunk then plays the next medium step (while one actor
  plays a vector step the whole run plays about N of them, N K env steps: one medium step). An
  actor's medium steps therefore never go back, and one that fell behind the run (a slow or
  restarted actor) jumps forward to the run's clock at its next chunk. A chunk lost with a dead
  actor is played again by its restarted actor, from the same step on.
- **Publication**: the start step rides with the ``run_chunk`` call the runner makes anyway (no
  Ray call per step: each actor reads the speed of a step from its copy of the walk), and the
  owner writes every step it has handed out to the run directory's ``medium.csv``
  (``medium_step,speed``, one row per step, in order) and, with ``--redis-url``, the clock's
  step and speed to the Redis hash ``apex-pong:<run>:medium`` (msgpack values).
- ``episodes.csv``'s ``medium_step`` is the medium step at which a game ended, so each episode
  lines up with ``medium.csv``.

Inside an actor the vector env reads the medium through :class:`SharedMediumView`, an external
``Medium`` (:mod:`apex_pong.envs.medium`: stepped once per vector step, never reset by the env).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from apex_pong.envs.medium import Medium, random_walk_step, schedule_speed
from apex_pong.envs.params import RANDOM_WALK_HIGH, RANDOM_WALK_LOW, make_params

__all__ = [
    "MediumClock",
    "MediumWalk",
    "SharedMediumView",
    "medium_walk",
    "read_medium",
    "shared_medium_view",
]

_BLOCK = 4096  # walk steps computed at a time
_SEED_TAG = 0x3ED1  # the walk's stream, spawned from the run's seed


class MediumWalk:
    """The shared medium's speed at every medium step (see the module docstring).

    A random walk is computed forward in blocks and kept only from the oldest step its reader
    can still ask for (:meth:`forget_before`: an actor's view never goes back, the runner's
    clock only a little behind its newest row), so that its memory stays bounded however long
    the run; a step before that is a ValueError. Dropping changes no value: the walk goes on
    from its newest speed with the same draws.

    Args:
        medium: ``"random_walk"`` or a schedule ``((start_step, speed), ...)``.
        refraction_speed, sigma: the walk's start and step std (``medium_sigma``).
        seed: the run's seed.
    """

    def __init__(self, medium: Any, refraction_speed: float, sigma: float, seed: int) -> None:
        if medium == "random_walk":
            self.kind = "random_walk"
            self.low = RANDOM_WALK_LOW * refraction_speed
            self.high = RANDOM_WALK_HIGH * refraction_speed
            self.sigma = float(sigma)
            self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SEED_TAG]))
            self._speeds = [float(refraction_speed)]  # the speeds of steps _first, _first + 1, ...
            self._first = 0
            self._oldest = 0  # the oldest step the reader may still ask for (forget_before)
            self.max_speed = self.high
        elif isinstance(medium, tuple):
            self.kind = "schedule"
            self._starts = [int(s) for s, _ in medium]
            self._values = [float(v) for _, v in medium]
            self.max_speed = max(self._values)
        else:
            raise ValueError(f"medium={medium!r} cannot be shared; allowed: random_walk or a schedule")

    def speed(self, m: int) -> float:
        """The speed at medium step ``m`` (>= 0)."""
        if m < 0:
            raise ValueError(f"medium step {m!r} is out of range; allowed: an integer >= 0")
        if self.kind == "schedule":
            return schedule_speed(self._starts, self._values, m)
        if m < self._oldest:
            raise ValueError(
                f"medium step {m!r} was dropped; allowed: an integer >= {self._oldest} (the walk "
                "keeps only the steps its reader can still ask for)"
            )
        speeds = self._speeds
        while m - self._first >= len(speeds):
            s = speeds[-1]
            for z in self._rng.standard_normal(_BLOCK).tolist():
                s = random_walk_step(s, z, self.sigma, self.low, self.high)
                speeds.append(s)
        return speeds[m - self._first]

    def forget_before(self, m: int) -> None:
        """The reader will not ask for steps before ``m`` again: their speeds may go (a block at
        a time; the newest computed one always stays, the walk goes on from it)."""
        if self.kind == "schedule" or m <= self._oldest:
            return
        self._oldest = int(m)
        drop = min(self._oldest - self._first, len(self._speeds) - 1)
        if drop >= _BLOCK:
            del self._speeds[:drop]
            self._first += drop

    @property
    def kept(self) -> int:
        """How many speeds the walk holds now (bounded over a run; 0 for a schedule)."""
        return len(self._speeds) if self.kind == "random_walk" else 0


def medium_walk(cfg: Any, env_kwargs: dict[str, Any] | None = None) -> MediumWalk:
    """The run's shared walk from its settings."""
    p = make_params(**(env_kwargs if env_kwargs is not None else cfg.env_kwargs()))
    return MediumWalk(p.medium, p.refraction_speed, p.medium_sigma, cfg.seed)


class SharedMediumView(Medium):
    """An actor's window on the shared medium: an external ``Medium`` for its vector env.

    ``t`` is the medium step of the vector step last played; :meth:`seek` sets where the next
    chunk starts (the runner's clock), :meth:`step` (called by the env once per vector step)
    plays the next medium step.
    """

    def __init__(self, walk: MediumWalk) -> None:
        self.walk = walk
        self.t = -1
        super().__init__(walk.speed(0))
        self.max_speed = walk.max_speed

    def seek(self, m: int) -> None:
        """The next :meth:`step` plays medium step ``m`` (``m`` >= the step after ``t``)."""
        if m < self.t + 1:
            raise ValueError(f"medium step {m!r} is behind this actor's ({self.t + 1}); it never goes back")
        self.t = int(m) - 1
        self.speed = self.walk.speed(max(0, self.t))
        self.walk.forget_before(self.t)  # never asked for again: a view only goes forward

    def step(self, rng: np.random.Generator | None = None) -> float:
        self.t += 1
        self.speed = self.walk.speed(self.t)
        self.walk.forget_before(self.t)
        return self.speed


def shared_medium_view(cfg: Any, env_kwargs: dict[str, Any]) -> SharedMediumView | None:
    """The actor's view of the shared medium, or None when ``medium_sync`` is ``none``."""
    if getattr(cfg, "medium_sync", "none") != "shared":
        return None
    return SharedMediumView(medium_walk(cfg, env_kwargs))


class MediumClock:
    """The shared medium's owner in the runner (see the module docstring).

    Args:
        walk: the run's :class:`MediumWalk`.
        games: N x K, the run's games.
        num_actors: N.
        path: ``medium.csv`` (appended to; its rows say how far it was written).
        store: the run's Redis store or None.
        next_steps: per actor, the step after the last it played (a resumed run's).
    """

    def __init__(
        self,
        walk: MediumWalk,
        games: int,
        num_actors: int,
        path: str | Path,
        store: Any = None,
        next_steps: list[int] | None = None,
    ) -> None:
        self.walk = walk
        self.games = int(games)
        self.next = list(next_steps) if next_steps else [0] * int(num_actors)
        self.path = Path(path)
        self.store = store
        self.written = self._rows_on_disk()  # steps 0..written-1 are in medium.csv
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fh = open(self.path, "a", newline="")  # noqa: SIM115
        if new:
            self._fh.write("medium_step,speed\n")
            self._fh.flush()

    def _rows_on_disk(self) -> int:
        if not self.path.exists():
            return 0
        with open(self.path) as fh:
            return max(0, sum(1 for _ in fh) - 1)

    def step_at(self, env_steps: int) -> int:
        """The clock: the medium step of the run's ``env_steps``."""
        return int(env_steps) // self.games

    def chunk_start(self, actor: int, env_steps: int) -> int:
        """The medium step actor ``actor``'s next chunk starts at."""
        return max(self.step_at(env_steps), self.next[actor])

    def chunk_done(self, actor: int, played: list[int] | None, env_steps: int) -> None:
        """Actor ``actor`` played medium steps ``played = [first, last]``; write what is new."""
        if played is None or played[1] < played[0]:
            return
        self.next[actor] = max(self.next[actor], int(played[1]) + 1)
        upto = max(self.next)
        if upto > self.written:
            speed = self.walk.speed
            self._fh.write("".join(f"{m},{speed(m):.9g}\n" for m in range(self.written, upto)))
            self._fh.flush()
            self.written = upto
        oldest = self.written  # medium.csv's next row: what this clock asks for from now on
        if self.store is not None:
            # The clock's step, but never one no game has played yet (medium.csv's last row at most).
            # Neither the run's env steps nor the rows go back: a later call asks for no older step.
            m = min(self.step_at(env_steps), self.written - 1)
            oldest = min(oldest, max(m, 0))
            try:
                self.store.set_medium(m, self.walk.speed(m))
            except Exception as exc:  # Redis went away: the run goes on with its run directory
                import sys

                redact = getattr(self.store, "redact", str)  # no password in the message
                print(
                    f"apex-pong: warning: the medium no longer goes to Redis ({redact(str(exc))})",
                    file=sys.stderr,
                )
                self.store = None
        self.walk.forget_before(oldest)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_medium(path: str | Path) -> dict[int, float]:
    """``{medium_step: speed}`` of a run's ``medium.csv`` (a run directory or the file)."""
    path = Path(path)
    if path.is_dir():
        path = path / "medium.csv"
    out: dict[int, float] = {}
    with open(path) as fh:
        next(fh)
        for line in fh:
            m, s = line.strip().split(",")
            out[int(m)] = float(s)
    return out
