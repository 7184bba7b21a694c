"""One planned training run of an experiment: its algorithm, seed, actors, folder and settings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class RunSpec:
    """One training run of an experiment."""

    algorithm: str  # ALGORITHMS key
    seed: int
    num_actors: int
    path: Path
    overrides: dict[str, Any]  # TrainConfig settings (run_dir and env_steps included)
    episodes_target: int | None = None
    phase: str = "train"  # train, pretrain or finetune
    label: str = ""

    @property
    def env_steps(self) -> int:
        return int(self.overrides["env_steps"])
