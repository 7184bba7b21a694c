"""Fine-tuning (``--init-from RUN_DIR|CHECKPOINT``): a new run that starts from another run's weights.

The new run takes the source's online AND target networks; everything else is its own: a fresh
optimizer, its update and env-step counters from 0, an empty replay, its own exploration
(a DQN's epsilon schedule starts again from this run's ``epsilon0`` at its step 0: the source's
late epsilon was tuned for a medium that has now changed; pass a lower ``--epsilon0`` to lean on
the source's policy more). The source must have the same observation type, algorithm and
network (``obs``, ``algo``, ``dueling``, ``hidden``, ``frame_stack``): anything else is a
ValueError before the new run writes anything. Both trainers use it the same way.

``config.toml`` records where the weights came from: ``init_from`` holds the resolved checkpoint
path and the table ``[init_from_source]`` the source run's ``env_steps``, ``learner_updates``,
``env_preset`` and ``algo``. A resumed fine-tuned run continues from its own checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig

__all__ = ["InitSource", "expected_network", "fine_tune_state", "resolve_init_from"]

RECORD_TABLE = "init_from_source"


@dataclass
class InitSource:
    path: Path  # the checkpoint file, absolute
    payload: dict[str, Any]

    @property
    def record(self) -> dict[str, Any]:
        """What ``config.toml``'s ``[init_from_source]`` says about the source."""
        counters = self.payload.get("counters", {})
        config = self.payload.get("config", {})
        return {
            "checkpoint": str(self.path),
            "env_steps": int(counters.get("env_steps", 0)),
            "learner_updates": int(self.payload["learner"].get("num_updates", 0)),
            "env_preset": str(config.get("env_preset", "")),
            "algo": str(config.get("algo", "")),
        }


def expected_network(cfg: TrainConfig) -> dict[str, Any]:
    """The learner's network kwargs a run with ``cfg`` builds (as its learner core records them;
    r2d2's with ``kind`` and ``lstm_size``)."""
    from apex_pong.agents.build import network_kwargs, network_spec

    return network_kwargs(cfg, *network_spec(cfg))


def resolve_init_from(cfg: TrainConfig) -> InitSource:
    """Load and check ``cfg.init_from``; ValueError naming what differs (nothing is written)."""
    from apex_pong.run.rundir import load_checkpoint

    path = Path(cfg.init_from).expanduser()
    if path.is_dir():
        path = path / "checkpoint.pt"
    try:
        payload = load_checkpoint(path)
    except ValueError as exc:
        raise ValueError(f"init_from={cfg.init_from!r}: {exc}") from None
    source = dict(payload["config"])
    network = dict(payload["learner"].get("network", {}))
    mine = expected_network(cfg)
    differences = []
    for key, here in (("obs", cfg.obs), ("algo", cfg.algo)):
        there = source.get(key, TrainConfig.__dataclass_fields__[key].default)
        if there != here:
            differences.append(f"{key} {there!r} there, {here!r} here")
    for key, here in mine.items():
        there = network.get(key)
        if isinstance(there, (list, tuple)):
            there = [type(x)(x) for x in there]
        if there != here and key != "noisy":  # noisy follows algo, named above
            differences.append(f"network {key} {there!r} there, {here!r} here")
    if differences:
        raise ValueError(
            f"init_from={cfg.init_from!r} does not match this run: {'; '.join(differences)}; "
            "allowed: a run or checkpoint with the same obs, algo and network (dueling, hidden, frame_stack)"
        )
    return InitSource(path.resolve(), payload)


def fine_tune_state(learner: Any, source_payload: dict[str, Any]) -> None:
    """Give ``learner`` (a fresh ``DQNLearnerCore``) the source's online and target weights."""
    learner.load_weights(source_payload["learner"])
