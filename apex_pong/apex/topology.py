"""The Ray actors of one distributed run, made and placed: replay shards and the learner on the
driver's node, the evaluator beside them, N actors wherever each fits (its CPU share from the
nodes, :func:`~apex_pong.apex.placement.actor_share`), all named after the run."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from apex_pong.apex.supervision import RunFailed, start_failure
from apex_pong.run.lifecycle import RunLifecycle

__all__ = ["Topology", "actor_name", "build_topology"]

START_TIMEOUT_S = 300.0  # the shards, the learner and the evaluator answer their first ping
SNAPSHOT_TIMEOUT_S = 300.0  # every shard's replay written beside a checkpoint (pixels: ~1 s a GB)


def actor_name(run_name: str, actor_id: int) -> str:
    """The Ray name of a run's actor i (``ray.get_actor`` finds it; ``ray list actors`` shows it)."""
    return f"apex-pong/{run_name}/actor-{actor_id}"


@dataclass
class Topology:
    """The handles of a run's Ray actors and where they were placed (``summary.json`` names it)."""

    obs_shape: tuple[int, ...]
    num_actions: int
    learner_state: dict[str, Any] | None  # what the learner started from (a resume's, a source's)
    shards: list[Any]
    learner: Any
    evaluator: Any
    actors: list[Any]
    actor_cpus: float
    learner_node: dict[str, Any]
    cpu_plan: dict[str, Any] | None

    def save_replay(self, life: RunLifecycle, env_steps: int) -> None:
        """Every shard's buffer to its file beside the checkpoint about to be written, tagged with
        the run and ``env_steps`` (``checkpoint_replay``); raises what a shard raised."""
        import ray

        tag = life.replay_tag(env_steps)
        refs = [h.save_snapshot.remote(str(life.replay_path(s)), tag) for s, h in enumerate(self.shards)]
        ray.get(refs, timeout=SNAPSHOT_TIMEOUT_S)

    def kill(self) -> None:
        """Kill every actor of the run (already dead ones are skipped): Ray does not restart them."""
        import contextlib

        import ray

        for handle in [*self.actors, self.learner, self.evaluator, *self.shards]:
            with contextlib.suppress(Exception):
                ray.kill(handle, no_restart=True)

    def wait_started(self) -> None:
        """Until the shards, the learner and the evaluator answer; RunFailed names the one that
        did not start and why (its constructor's error)."""
        import ray

        try:
            pings = [s.ping.remote() for s in self.shards]
            ray.get(
                [*pings, self.learner.ping.remote(), self.evaluator.ping.remote()], timeout=START_TIMEOUT_S
            )
        except Exception as exc:
            raise RunFailed(start_failure(exc)) from None


def shard_snapshot(life: RunLifecycle, s: int) -> str | None:
    """The file shard ``s`` starts from, and that Ray's restart of it reads again: with
    ``checkpoint_replay`` its snapshot (a resume's must be the checkpoint's; a new run's does not
    exist until the first checkpoint), else none: it starts empty."""
    if not life.cfg.checkpoint_replay:
        return None
    if life.resume is not None:
        life.replay_to_restore(s)  # a snapshot that is not the checkpoint's is set aside
    return str(life.replay_path(s))


def build_topology(life: RunLifecycle, trace_medium: bool = False) -> Topology:
    """Make the run's actors (see the module docstring). A plan in which an actor cannot be
    placed is a ValueError before any actor is made."""
    import ray

    from apex_pong.agents.build import make_learner, network_spec
    from apex_pong.apex.actor import apex_actor_class
    from apex_pong.apex.evaluator import evaluator_actor
    from apex_pong.apex.learner import apex_learner_class
    from apex_pong.apex.placement import actor_share, cpu_plan, learner_gpus, learner_node, learner_threads
    from apex_pong.apex.replay_actor import replay_shard_actor

    cfg = life.cfg
    cfg_dict = cfg.to_dict()
    obs_shape, num_actions = network_spec(cfg)
    # A resume's learner state, or a fresh one holding a fine-tuning source's weights.
    learner_state = life.learner_state(lambda: make_learner(cfg, obs_shape, num_actions, device="cpu"))
    node_id = ray.get_runtime_context().get_node_id()
    total_cpus = float(ray.cluster_resources().get("CPU", 1.0))
    n = cfg.num_actors
    run_name = life.path.name
    shard_names = [f"apex-pong/{run_name}/replay-{s}" for s in range(cfg.replay_shards)]
    learner_name = f"apex-pong/{run_name}/learner"
    learner_cpus = min(1.0, total_cpus)
    alive = [node for node in ray.nodes() if node.get("Alive")]
    # Each actor's share such that every one fits a node (a ValueError before any work else).
    free = [
        float(node.get("Resources", {}).get("CPU", 0.0))
        - (learner_cpus if node["NodeID"] == node_id else 0.0)
        for node in alive
    ]
    actor_cpus = actor_share(free, n, cfg.actor_cpus or None)
    node = learner_node(node_id)
    gpus = learner_gpus(cfg.device, node["gpus"], ray.available_resources().get("GPU", 0.0))
    threads = learner_threads(cfg.torch_threads, node["cpus"], n, actor_cpus, cfg.obs)
    node["torch_threads"] = threads
    # Actors and shards stay off the learner's cores, on a one-node Ray on this machine only.
    plan = cpu_plan(cfg.pin_cpus, threads, local=cfg.ray_address is None and len(alive) == 1)
    others = plan["others"] if plan else None
    shards = [
        replay_shard_actor(node_id)
        .options(name=name)
        .remote(cfg_dict, obs_shape, s, others, snapshot=shard_snapshot(life, s))
        for s, name in enumerate(shard_names)
    ]
    learner = (
        apex_learner_class(learner_cpus, node_id, num_gpus=gpus)
        .options(name=learner_name)
        .remote(cfg_dict, obs_shape, num_actions, shards, learner_state, threads)
    )
    evaluator = (
        evaluator_actor(node_id)
        .options(name=f"apex-pong/{run_name}/evaluator")
        .remote(cfg_dict, obs_shape, num_actions, life.eval_seed, others)
    )
    actor_cls = apex_actor_class(actor_cpus)
    actors = [
        actor_cls.options(name=actor_name(run_name, i)).remote(
            cfg_dict, i, n, shard_names[i % len(shards)], learner_name, others, trace_medium
        )
        for i in range(n)
    ]
    return Topology(
        obs_shape, num_actions, learner_state, shards, learner, evaluator, actors, actor_cpus, node, plan
    )
