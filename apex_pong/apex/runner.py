"""The Ape-X runner (`apex-pong train --num-actors N`): wires actors, replay shards and the learner on Ray.

This module owns :func:`train_distributed` (the distributed counterpart of
``training.sequential.train_sequential``: same run directory, same checkpoint payload, same
summary plus ``weights_version``, ``num_actors`` and ``actor_restarts``), :func:`check_ray_address`
(an unreachable ``--ray-address`` is a ValueError before anything is written) and
:func:`start_ray` (a local Ray whose every port is on 127.0.0.1).

Topology (RLlib's Ape-X, Acme's "the distributed agent is the single-process agent placed
differently"): ``replay_shards`` replay actors (``num_cpus=0``) and the learner actor on the
driver's node; N actors anywhere, each with a fractional CPU. Actor i pushes to shard
``i % replay_shards``; the learner pulls from all shards; actors pull weights from the learner.
The runner (this process) drives each actor in chunks of env steps (``run_chunk``), so it gets
the finished episodes with every chunk, notices a dead actor from the chunk's RayActorError (Ray
restarts it: ``max_restarts=-1``), and keeps the env-step budget exact. It polls the learner and
the shards about twice a second for the metrics, the progress bar and beta annealing. Greedy
evaluations (every ``eval_interval`` env steps, and the final one after the last chunk) play in
the evaluator actor (:mod:`apex_pong.apex.evaluator`) on a snapshot of the learner's weights,
off the training path: this process only hands it the snapshot and polls for the answer.

Starting or joining Ray (token, loopback, the cluster's versions) is
:mod:`apex_pong.apex.session`.

Placement: the learner and the replay shards are pinned to the driver's node (the node where
``apex-pong train`` runs: the head in the compose cluster); ``summary.json`` names it
(``learner_node``). Learner threads: ``torch_threads`` when set, else that node's CPUs less
those its actors can take, or all of them for pixels
(:func:`apex_pong.apex.placement.learner_threads`). GPU: the learner
asks Ray for one GPU of that node when ``device`` is ``auto`` or ``cuda`` and Ray counts one there
(:func:`apex_pong.apex.placement.learner_gpus`); ``summary.json``'s ``learner`` block names the
device it trained on and the GPU Ray gave it (``device``, ``gpu_ids``). CPU placement
(``pin_cpus``, :mod:`apex_pong.apex.placement`): on a local Ray that many CPUs
are kept for the learner and the actors and shards are pinned to the others; the plan is in
``summary.json`` (``cpu_plan``).
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

from apex_pong.apex.actor_setup import mean_epsilon
from apex_pong.apex.placement import learner_gpus, learner_node
from apex_pong.apex.ray_private import actor_state
from apex_pong.apex.session import start_ray, stop_ray
from apex_pong.apex.supervision import ActorSlot, RunFailed, Supervisor
from apex_pong.apex.watch import LearnerWatch, ShardWatch
from apex_pong.run.errors import one_line
from apex_pong.run.lifecycle import RunLifecycle
from apex_pong.run.records import StopFlag

__all__ = ["train_distributed"]

CHUNK_STEPS = 2000  # env steps per run_chunk call: ~0.1-1 s of an actor's time
POLL_S = 0.5
EVAL_TIMEOUT_S = 600.0  # the evaluator's greedy games (pixels on a busy CPU: minutes)


# ---------------------------------------------------------------------- the run
class _Runner:
    """How Ape-X plays and learns a run: actors, replay shards and the learner on Ray. The run's
    files, checks, evaluations' seed and summary belong to its :class:`RunLifecycle`."""

    def __init__(self, life: RunLifecycle, trace_medium: bool = False) -> None:
        cfg = self.cfg = life.cfg
        self.life = life
        self.trace_medium = trace_medium  # tests: actors record every step's medium (medium_traces)
        self.medium_traces: dict[int, list[Any]] = {}
        self.run_dir = life.dir
        self.metrics = life.metrics
        self.store = life.store
        self.progress = life.progress
        self.run_log = life.run_log
        self.episode_log = life.episodes
        self.error: str | None = None
        counters = life.start_counters
        self.env_steps = life.start_env_steps
        self.actor_restarts = int(counters.get("actor_restarts", 0))
        self.medium_next: list[int] | None = counters.get("medium_next")
        self.medium_clock: Any = None
        self.learner_updates = int(life.resume["learner"]["num_updates"]) if life.resume else 0
        self.weights_version = self.learner_updates
        self.last_eval: dict[str, Any] | None = None
        self.replay_totals = {"size": 0, "inserts": 0, "samples": 0}
        self.learner_state: dict[str, Any] | None = None
        self.dropped_transitions = 0  # counted env steps whose transitions never reached replay
        self._chunks_issued = 0
        self.learner_watch = LearnerWatch(self.metrics)
        self.shard_watch = ShardWatch(cfg.replay_shards, self._say, self.metrics.replay_add_errors)
        self.slots: list[ActorSlot] = []
        life.summary_fields = self.fields

    def _say(self, text: str) -> None:
        """A message for the user: above the progress bar, or on stderr with ``--no-progress``
        (what happened to an actor, a shard or the run must not depend on the bar)."""
        self.life.say(text)

    def wall(self) -> float:
        return self.life.wall()

    # ------------------------------------------------------------------ setup
    def _build(self) -> None:
        from apex_pong.apex.topology import build_topology

        top = build_topology(self.life, self.trace_medium)
        self.topology = top
        self.obs_shape, self.num_actions = top.obs_shape, top.num_actions
        self.learner_state = top.learner_state
        self.shards, self.learner, self.evaluator = top.shards, top.learner, top.evaluator
        self.learner_node, self.cpu_plan, self.actor_cpus = top.learner_node, top.cpu_plan, top.actor_cpus
        self.slots = [ActorSlot(i, handle) for i, handle in enumerate(top.actors)]
        self.supervisor = Supervisor(
            self.slots,
            self.cfg.envs,
            on_restart=self.metrics.actor_restart,
            write=self._say,  # above the bar, or on stderr with --no-progress
            check_infrastructure=self._check_infrastructure,
            restarts=self.actor_restarts,
        )
        top.wait_started()

    # ------------------------------------------------------------------ checkpoints
    def _fetch_learner_state(self, timeout_s: float = 60.0) -> bool:
        import ray

        try:
            self.learner_state = ray.get(self.learner.state_dict.remote(), timeout=timeout_s)
            self.learner_updates = int(self.learner_state["num_updates"])
            return True
        except Exception:
            return False

    def _save_replay(self) -> None:
        """Every shard's buffer beside the checkpoint about to be written (``checkpoint_replay``)."""
        try:
            self.topology.save_replay(self.life, self.env_steps)
        except Exception as exc:
            raise RunFailed(f"replay snapshot failed: {one_line(exc)}") from None

    def _checkpoint(self, replay: bool = True) -> None:
        if self.learner_state is None:
            return
        if replay and self.cfg.checkpoint_replay and getattr(self, "shards", None):
            self._save_replay()
        counters: dict[str, Any] = {"actor_restarts": self.restarts()}
        if self.medium_clock is not None:
            counters["medium_next"] = list(self.medium_clock.next)
        self.life.checkpoint(self.learner_state, self.env_steps, **counters)

    def restarts(self) -> int:
        sup = getattr(self, "supervisor", None)
        return sup.actor_restarts if sup is not None else self.actor_restarts

    def _publish_weights(self) -> None:
        """The learner's newest published weights to the run's Redis store, when they changed."""
        import ray

        store = self.store
        # The learner publishes when asked (ApexLearner.get_weights): compare with its update
        # count, not with the version last published, so the store's copy is asked for.
        if store is None or self.learner_updates <= store.weights_version:
            return
        reply = ray.get(self.learner.get_weights.remote(store.weights_version), timeout=30)
        if reply is not None:
            # That call may have published them: the newest version is this one now.
            self.weights_version = max(self.weights_version, int(reply[0]))
            store.offer_weights(int(reply[0]), lambda: ray.get(reply[1], timeout=30))

    def _start_eval(self, final: bool = False) -> bool:
        """Hand the evaluator the learner's newest weights (an object reference) and the run's
        counts now; the actors and the learner go on meanwhile. One at a time: a periodic one
        due while another plays is skipped, and said. Returns whether one was started."""
        import ray

        if not self.cfg.eval_episodes:
            return False
        if self._eval_ref is not None:
            if not final:
                self._say(f"apex-pong: evaluation at {self.env_steps} env steps skipped: the previous "
                          "one is still playing")  # fmt: skip
                return False
            self._finish_eval(wait=True)
        reply = ray.get(self.learner.get_weights.remote(-2), timeout=60)
        if reply is None:
            return False
        version = int(reply[0])
        self._eval_ref = self.evaluator.evaluate.remote(reply[1], version, self.env_steps, version)
        self._eval_snapshot_wall = self.wall()
        return True

    def _finish_eval(self, wait: bool = False, final: bool = False) -> None:
        """Record a finished evaluation (wait for it when ``wait``)."""
        import ray

        ref = self._eval_ref
        if ref is None:
            return
        ready, _ = ray.wait([ref], timeout=EVAL_TIMEOUT_S if wait else 0)
        if not ready:
            if wait:
                self._eval_ref = None
                self._say(f"apex-pong: warning: evaluation did not finish within {EVAL_TIMEOUT_S:.0f} s")
            return
        self._eval_ref = None
        try:
            result = ray.get(ref)
        except Exception as exc:  # a failed evaluation is reported, the run goes on
            self._say(f"apex-pong: warning: evaluation failed: {one_line(exc)}")
            return
        result["snapshot_wall_time_s"] = self._eval_snapshot_wall
        self.last_eval = result
        self.life.log_eval(result, result["env_steps"], int(result["learner_updates"]), final=final)

    # ------------------------------------------------------------------ chunks
    def _issue(self, slot: ActorSlot, steps: int) -> int:
        medium_step = None
        if self.medium_clock is not None:
            medium_step = self.medium_clock.chunk_start(slot.actor_id, self.env_steps)
        self._chunks_issued += 1
        slot.chunk = self._chunks_issued  # the chunk's progress rides with its adds (_salvage)
        return self.supervisor.issue(slot, steps, self.env_steps, medium_step=medium_step, chunk=slot.chunk)

    def _salvage(self, slot: ActorSlot) -> int:
        """What a dead actor's chunk left in replay: its last add carried the chunk's progress
        (env steps and finished episodes up to that add, and the transitions of those steps it
        still held). Those steps are counted and their episodes logged; the rest of the chunk
        is played again; the held transitions are counted in ``dropped_transitions``."""
        import ray

        shard = self.shards[slot.actor_id % len(self.shards)]
        try:
            progress = ray.get(shard.actor_progress.remote(slot.actor_id, slot.chunk), timeout=60)
        except Exception:  # the shard is gone too: its replay (and the progress) with it
            progress = None
        if progress is None:  # nothing of this chunk reached replay
            slot.drop(slot.open)
            self.dropped_transitions += slot.open
            slot.open = 0
            return 0
        self.dropped_transitions += int(progress["open"])
        slot.drop(int(progress["open"]))
        slot.open = 0
        steps = int(progress["steps"])
        slot.env_steps += steps
        slot.episodes += len(progress["episodes"])
        res = {
            "steps": steps,
            "episodes": progress["episodes"],
            "wall_seconds": float(progress.get("seconds", 0.0)),
            "weight_pull_seconds": [],
        }
        self._record(slot, res)
        return steps

    def _record(self, slot: ActorSlot, res: dict[str, Any]) -> None:
        """A finished chunk: its env steps, metrics, episodes (each stamped when it ended)."""
        i = slot.actor_id
        steps = int(res["steps"])
        self.env_steps += steps
        slot.open = int(res.get("open", 0))
        m = self.metrics
        m.actor_steps(i, steps)
        m.actor_epsilon(i, slot.epsilon)
        m.actor_weights_lag(i, max(0, self.weights_version - slot.weights_version))
        for seconds in res["weight_pull_seconds"]:
            m.weight_pull(i, seconds)
        if self.medium_clock is not None:
            self.medium_clock.chunk_done(i, res.get("medium_steps"), self.env_steps)
        if self.trace_medium and res.get("trace"):
            self.medium_traces.setdefault(i, []).extend(res["trace"])
        episodes = res["episodes"]
        if not episodes:
            return
        # When each game ended, on this process's clocks: the chunk began wall_seconds before it
        # came back, and the run's env steps went from issued_env_steps (when it was handed
        # out) to self.env_steps (now, this chunk included) meanwhile; a game that ended `step`
        # env steps into the chunk is stamped that far along (per actor the stamps increase;
        # rows of different actors interleave in the order their chunks came back).
        began = time.perf_counter() - float(res["wall_seconds"])
        issued = slot.issued_env_steps
        span = (self.env_steps - issued) / max(1, steps)
        stamps = [issued + round(span * int(ep[4])) for ep in episodes]
        walls = [self.life.wall_offset + began + float(ep[5]) - self.life.t0 for ep in episodes]
        self.episode_log.log(i, episodes, stamps, self.learner_updates, walls)

    # ------------------------------------------------------------------ polling
    def _check_infrastructure(self) -> None:
        """Raise RunFailed naming the learner or a shard that no longer answers (a shard that
        Ray is restarting is not a failure)."""
        import ray

        for name, handle in [("learner", self.learner)] + [
            (f"replay shard {s}", h) for s, h in enumerate(self.shards)
        ]:
            try:
                ray.get(handle.ping.remote(), timeout=30)
            except Exception as exc:
                if handle is self.learner or actor_state(handle) in ("DEAD", None):
                    raise RunFailed(f"{name} died: {one_line(exc)}") from None

    def _poll(self, force: bool = False) -> None:
        import ray

        now = time.perf_counter()
        if self._stats_refs is None and (force or now >= self._next_poll):
            self._next_poll = now + POLL_S
            self.learner.set_progress.remote(self.env_steps / max(1, self.cfg.env_steps))
            self._stats_refs = [self.learner.stats.remote()] + [s.stats.remote() for s in self.shards]
        if self._stats_refs is None:
            return
        ready, _ = ray.wait(self._stats_refs, num_returns=len(self._stats_refs), timeout=10.0 if force else 0)
        if len(ready) < len(self._stats_refs) and not force:
            return
        refs, self._stats_refs = self._stats_refs, None
        try:
            learner_stats = ray.get(refs[0], timeout=10)
        except Exception as exc:
            raise RunFailed(f"learner died: {one_line(exc)}") from None
        shard_stats = []
        for s, ref in enumerate(refs[1:]):
            try:
                stats = ray.get(ref, timeout=10)
            except Exception as exc:
                self.shard_watch.failed(s, self.shards[s], exc)
                stats = self.shard_watch.last(s)
            else:
                self.shard_watch.answered(s, stats)
            shard_stats.append(stats)
        if learner_stats.get("error"):
            self._check_infrastructure()  # a dead shard is the usual cause: name it
            raise RunFailed(f"learner failed: {learner_stats['error']}")
        self.learner_updates = int(learner_stats["num_updates"])
        self.weights_version = int(learner_stats["weights_version"])
        self._publish_weights()
        self.learner_watch.take(learner_stats, self.weights_version)
        self.shard_watch.stats = shard_stats
        self.replay_totals = {key: self.shard_watch.total(key) for key in ("size", "inserts", "samples")}
        self.metrics.replay(*(self.replay_totals[k] for k in ("size", "inserts", "samples")))
        if self.run_log.due(self.env_steps):
            self.run_log.metrics(
                self.env_steps, self.wall(), self.learner_updates, loss=learner_stats.get("loss"),
                q_mean=learner_stats.get("q_mean"), grad_norm=learner_stats.get("grad_norm"),
                noisy_sigma=learner_stats.get("noisy_sigma"), replay_size=self.replay_totals["size"],
                epsilon=mean_epsilon(self.cfg),
            )  # fmt: skip
        self.progress.update(self.env_steps, self.learner_updates, self.run_dir.avg_reward_10)

    # ------------------------------------------------------------------ main loop
    def _drive(self, flag: Any) -> bool:
        """Hand out chunks until the budget is played (or Ctrl-C); returns True if interrupted."""
        cfg = self.cfg
        sup = self.supervisor
        next_eval = self.env_steps + cfg.eval_interval if cfg.eval_interval else math.inf
        next_ckpt = self.env_steps + cfg.checkpoint_interval
        issued = self.env_steps
        while True:
            for slot in sup.idle(time.perf_counter()):
                if not flag.stop and issued < cfg.env_steps:
                    issued += self._issue(slot, min(CHUNK_STEPS, cfg.env_steps - issued))
            if not sup.busy():
                if flag.stop or issued >= cfg.env_steps:
                    break
                time.sleep(0.05)  # every live actor waits to be retried after a death
                continue
            for slot in sup.finished(timeout_s=0.2):
                planned = slot.steps
                res = sup.collect(slot)
                if res is None:  # the actor died: what reached replay counts, the rest is replayed
                    issued += self._salvage(slot) - planned
                else:
                    issued += int(res["steps"]) - planned
                    self._record(slot, res)
            self._poll()
            if self.env_steps >= next_ckpt:
                next_ckpt += cfg.checkpoint_interval
                self.run_dir.flush()
                if self._fetch_learner_state():
                    self._checkpoint()
                else:
                    self._say(
                        f"apex-pong: warning: checkpoint at {self.env_steps} env steps skipped: the learner "
                        "did not hand over its state in time (the previous checkpoint stays)"
                    )
            self._finish_eval()
            if self.env_steps >= next_eval:
                next_eval += cfg.eval_interval
                self._start_eval()
        return flag.stop or self.env_steps < cfg.env_steps

    def run(self) -> dict[str, Any]:
        import ray
        from ray.exceptions import RayError

        cfg = self.cfg
        self._stats_refs: list[Any] | None = None
        self._next_poll = 0.0
        if cfg.medium_sync == "shared":
            from apex_pong.apex.shared_medium import MediumClock, medium_walk

            self.medium_clock = MediumClock(
                medium_walk(cfg),
                cfg.num_actors * cfg.envs,
                cfg.num_actors,
                self.run_dir.path / "medium.csv",
                store=self.store,
                next_steps=self.medium_next,
            )
        self._eval_ref: Any = None
        self._eval_snapshot_wall = 0.0
        stopped = False
        keep_checkpoint = False
        # Ctrl-C stops the drive loop through the flag; the flag stays in place until the summary
        # is written, so a Ctrl-C during the run's end (flush, final evaluation, checkpoint) is only
        # recorded and a finished run is not lost in its last seconds (a second one aborts).
        with contextlib.ExitStack() as stack:
            try:
                try:
                    self._build()
                    if self.life.resume is None:
                        self._fetch_learner_state()
                        self._checkpoint()  # a usable checkpoint exists from the start
                    ray.get(self.learner.start.remote(), timeout=120)
                    flag = stack.enter_context(StopFlag())
                    stopped = self._drive(flag)
                    self._flush_actors()
                    self._poll(force=True)
                    self._finish_eval(wait=True)
                    ray.get(self.learner.stop.remote(), timeout=120)
                    self._poll(force=True)
                    if not self._fetch_learner_state():
                        raise RunFailed("the learner did not hand over its final state")
                    self._publish_weights()
                    if self.life.final_eval_due(self.last_eval, self.env_steps) and self._start_eval(True):
                        self._finish_eval(wait=True, final=True)
                    if cfg.checkpoint_replay:  # before the shards go: the final checkpoint's replay
                        self._save_replay()
                except RayError as exc:  # any Ray call of the run's: one line, the run ends
                    raise RunFailed(f"Ray: {one_line(exc)}") from None
            except RunFailed as exc:
                self.error = str(exc)
                stopped = True
                self._say(f"apex-pong: error: {self.error}")
                if not self._fetch_learner_state(timeout_s=20):
                    # Keep the last periodic checkpoint as it is: its counters match its weights.
                    keep_checkpoint = True
                    self._say("apex-pong: the checkpoint on disk is the last periodic one")
                elif cfg.checkpoint_replay:
                    try:
                        self._save_replay()
                    except RunFailed as again:  # the resume then starts with an empty replay
                        self._say(f"apex-pong: {again}; the last replay snapshot is an older one")
            finally:
                self._teardown()
                if self.medium_clock is not None:
                    self.medium_clock.close()
            if not keep_checkpoint:
                self._checkpoint(replay=False)  # the shards are gone: their replay was saved above
            return self.life.finish(self.fields(), stopped=stopped, error=self.error)

    def _flush_actors(self) -> None:
        """The end of the run: every live actor sends what it holds and waits for its adds; the
        n-step windows still open (under ``n_step * envs`` transitions an actor) are counted in
        ``dropped_transitions``."""
        import ray

        slots = [s for s in self.slots if s.alive and s.ref is None]
        refs = [s.handle.flush.remote() for s in slots]
        for slot, ref in zip(slots, refs):
            with contextlib.suppress(Exception):  # it died at the very end: what it held is lost
                slot.open = int(ray.get(ref, timeout=120))
            self.dropped_transitions += slot.open
            slot.dropped += slot.open
            slot.open = 0

    def _teardown(self) -> None:
        """Kill this run's actors, learner, evaluator and shards (a joined cluster outlives the run)."""
        if getattr(self, "topology", None) is not None:
            self.topology.kill()

    def fields(self) -> dict[str, Any]:
        """What this trainer puts in the summary (also of a run that failed part way)."""
        cfg = self.cfg
        return dict(
            env_steps=self.env_steps,
            learner_updates=self.learner_updates,
            weights_version=self.weights_version,
            last_eval=self.last_eval,
            replay_inserts=self.replay_totals["inserts"],
            last_loss=self.learner_watch.last_loss,
            replay_shards=cfg.replay_shards,
            replay_samples=self.replay_totals["samples"],
            actor_restarts=self.restarts(),
            actor_cpus=getattr(self, "actor_cpus", None),
            cpu_plan=getattr(self, "cpu_plan", None),
            learner_node=getattr(self, "learner_node", None),
            actors={str(s.actor_id): s.report() for s in self.slots},
            learner=self.learner_watch.summary(),
            # Counted env steps whose transitions never reached replay: open n-step windows of
            # an actor that died or of the run's end, and the transitions of failed adds.
            dropped_transitions=self.dropped_transitions + self.shard_watch.total("add_error_transitions"),
            **self.shard_watch.summary(),
        )


def train_distributed(life: RunLifecycle, trace_medium: bool = False) -> dict[str, Any]:
    """Train the opened run ``life`` with ``num_actors`` Ray actors; returns the summary.

    The summary is also written to ``summary.json``; its ``status`` is ``failed`` (and ``error``
    says why) when a replay shard, the learner or a Ray call failed: the run then ends early
    with its last usable checkpoint on disk.
    """
    cfg = life.cfg
    if cfg.num_actors < 1:
        raise ValueError(f"num_actors={cfg.num_actors!r} is out of range; allowed: an integer >= 1 on Ray")
    started = start_ray(address=cfg.ray_address)  # a joined cluster is checked first
    try:
        import ray

        # --device cuda where Ray counts no GPU on the learner's node: a ValueError before any work.
        learner_gpus(cfg.device, learner_node(ray.get_runtime_context().get_node_id())["gpus"])
        return _Runner(life, trace_medium=trace_medium).run()
    finally:
        if started:
            stop_ray()
