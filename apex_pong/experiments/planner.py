"""Which runs an experiment has, their settings, folders and order, and the checks before any trains."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from apex_pong.config import config_from_dict
from apex_pong.experiments.paper import ALGORITHMS, BUDGETS, FIGURES, Budget, Figure, algorithm_key, old_key
from apex_pong.experiments.reuse import check_identity, check_run_settings, read_identity, run_state
from apex_pong.experiments.runspec import RunSpec


@dataclass
class Experiment:
    """An experiment's settings; :meth:`plan` gives its runs,
    :func:`apex_pong.experiments.runner.run_experiment` runs them."""

    name: str
    out: Path
    budget: Budget
    seeds: int = 1
    obs: str | None = None  # None: the budget's (``pixels``), else state
    num_actors: int = 2
    algos: tuple[str, ...] | None = None  # None: the figure's (the paper's four; pomdp adds R2D2)
    actor_counts: tuple[int, ...] = (1, 2, 4, 10)
    env_steps: int | None = None  # overrides the budget's env steps
    samples_per_insert: float | None = None
    ray_address: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # further TrainConfig settings
    # Sequential runs trained at once, each in a process of its own (None: default_jobs()).
    # Not part of the experiment's identity: it changes how long it takes, not what it learns.
    jobs: int | None = None
    # Write the tables and figure over those an earlier invocation left (OUTPUTS); finished runs
    # are reused all the same. Not part of the identity either.
    force: bool = False

    def __post_init__(self) -> None:
        if self.obs is None:
            self.obs = self.budget.obs or "state"
        if self.algos is None:
            figure = FIGURES.get(self.name)
            self.algos = figure.algos if figure else ()

    @property
    def figure(self) -> Figure:
        return FIGURES[self.name]

    @property
    def folder(self) -> Path:
        return self.out / self.name

    def validate(self) -> Experiment:
        if self.name not in FIGURES:
            raise ValueError(f"experiment={self.name!r} is not allowed; allowed: {', '.join(FIGURES)}")
        if self.budget.obs is not None and self.obs != self.budget.obs:
            raise ValueError(
                f"obs={self.obs!r} is not allowed with budget={self.budget.name!r}, which is sized for "
                f"{self.budget.obs}; allowed: obs={self.budget.obs!r}, or another budget"
            )
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"seeds={self.seeds!r} is out of range; allowed: an integer >= 1")
        if not self.algos:
            raise ValueError("algos is empty; allowed: one or more of " + ", ".join(ALGORITHMS))
        for a in self.algos:
            if a not in ALGORITHMS:
                raise ValueError(f"algos={a!r} is not allowed; allowed: {', '.join(ALGORITHMS)}")
        if self.name == "scaling":
            if not self.actor_counts or any(
                isinstance(n, bool) or not isinstance(n, int) or n < 0 for n in self.actor_counts
            ):
                raise ValueError(
                    f"num_actors={list(self.actor_counts)!r} is invalid; allowed: integers >= 0 "
                    "(0: the sequential counterpart)"
                )
        elif isinstance(self.num_actors, bool) or not isinstance(self.num_actors, int) or self.num_actors < 1:
            raise ValueError(f"num_actors={self.num_actors!r} is out of range; allowed: an integer >= 1")
        if self.jobs is not None and (
            isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1
        ):
            raise ValueError(f"jobs={self.jobs!r} is out of range; allowed: an integer >= 1")
        if self.env_steps is not None and (not isinstance(self.env_steps, int) or self.env_steps < 1):
            raise ValueError(f"env_steps={self.env_steps!r} is out of range; allowed: an integer >= 1")
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"out={str(self.out)!r} is a file; allowed: a directory")
        specs = self.plan()
        for spec in specs:
            config_from_dict(spec.overrides).validate()
        check_identity(self.folder, self.identity())
        for spec in specs:
            check_run_settings(spec)
        self._check_outputs()
        _check_machine(specs, self.jobs or default_jobs())
        return self

    def outputs(self) -> list[Path]:
        """The files :func:`apex_pong.experiments.writers.write_outputs` writes for the user
        (experiment.json, the folder's own record, is rewritten by every invocation and is not one
        of them)."""
        names = ["results.csv", "summary.csv", "figure.png"]
        if self.figure.pretrain_preset:
            names.append("forgetting.csv")
        if self.figure.summarize_pretrain:
            names.append("pretrain.png")
        return [self.folder / n for n in names]

    def _check_outputs(self) -> None:
        """An earlier invocation's tables and figure are kept unless ``force``: refused before
        any run trains (a folder cut off before them completes without --force)."""
        from apex_pong.run.outputs import check_writable_output

        for path in self.outputs():
            check_writable_output(path, self.force, what="from an earlier invocation of this experiment")

    # ----------------------------------------------------------------- the runs
    def common_overrides(self) -> dict[str, Any]:
        from apex_pong.experiments.paper import RUN_DEFAULTS

        out = {**RUN_DEFAULTS, **self.budget.overrides, "obs": self.figure.obs_of(self.obs), **self.extra}
        if self.samples_per_insert is not None:
            out["samples_per_insert"] = float(self.samples_per_insert)
        if self.ray_address:
            out["ray_address"] = self.ray_address
        return out

    def _spec(
        self,
        algorithm: str,
        seed: int,
        num_actors: int,
        folder: Path,
        name: str,
        preset: str,
        env_steps: int,
        episodes: int | None,
        phase: str,
    ) -> RunSpec:
        a = ALGORITHMS[algorithm]
        stacked = self.figure.frame_stack.get(a.algo)
        overrides = {
            **({"frame_stack": stacked} if stacked is not None and "frame_stack" not in self.extra else {}),
            **self.common_overrides(),
            "algo": a.algo,
            "num_actors": num_actors,
            "env_preset": preset,
            "seed": seed,
            "env_steps": env_steps,
            "run_dir": str(folder / name),
        }
        if num_actors == 0:
            overrides.pop("ray_address", None)
        if preset == "changing" and num_actors >= 1 and self.figure.shared_medium:
            overrides["medium_sync"] = "shared"
        path, old = folder / name, old_key(algorithm)
        if old and not path.exists() and (folder / name.replace(algorithm, old, 1)).exists():
            path = folder / name.replace(algorithm, old, 1)  # an earlier invocation's run, reused
            overrides["run_dir"] = str(path)
        return RunSpec(algorithm, seed, num_actors, path, overrides, episodes, phase, a.label)

    def plan(self) -> list[RunSpec]:
        fig, budget = self.figure, self.budget
        steps = self.env_steps or budget.env_steps
        episodes = budget.episodes_for(self.name)
        specs: list[RunSpec] = []
        if self.name == "scaling":
            for algorithm in self.algos:
                for n in self.actor_counts:
                    for s in range(self.seeds):
                        specs.append(
                            self._spec(
                                algorithm,
                                s,
                                n,
                                self.folder,
                                f"{algorithm}__actors{n}__seed{s}",
                                fig.env_preset,
                                steps,
                                episodes,
                                "train",
                            )
                        )
            return specs
        for algorithm in self.algos:
            n = self.num_actors if ALGORITHMS[algorithm].distributed else 0
            for s in range(self.seeds):
                if fig.pretrain_preset is None:
                    specs.append(
                        self._spec(
                            algorithm,
                            s,
                            n,
                            self.folder,
                            f"{algorithm}__seed{s}",
                            fig.env_preset,
                            steps,
                            episodes,
                            "train",
                        )
                    )
                    continue
                pre_folder = self.out / "fig4" if self._fig4_reusable() else self.folder / "pretrain"
                pre = self._spec(
                    algorithm,
                    s,
                    n,
                    pre_folder,
                    f"{algorithm}__seed{s}",
                    fig.pretrain_preset,
                    steps,
                    episodes,
                    "pretrain",
                )
                ft_steps = (
                    budget.finetune_env_steps if self.env_steps is None else max(1, self.env_steps // 2)
                )
                ft = self._spec(
                    algorithm,
                    s,
                    n,
                    self.folder,
                    f"{algorithm}__seed{s}__finetune",
                    fig.env_preset,
                    ft_steps,
                    budget.finetune_episodes,
                    "finetune",
                )
                ft.overrides["init_from"] = str(pre.path)
                specs += [pre, ft]
        return specs

    # ------------------------------------------------------------ bookkeeping
    def identity(self) -> dict[str, Any]:
        """What runs in one folder must share (a second invocation must match it)."""
        ident = {
            "experiment": self.name,
            "budget": self.budget.name,
            "obs": self.obs,
            "env_steps": self.env_steps or self.budget.env_steps,
            "samples_per_insert": self.samples_per_insert,
            "extra": dict(sorted(self.extra.items())),
        }
        if self.name != "scaling":
            ident["num_actors"] = self.num_actors
        return ident

    def _fig4_reusable(self) -> bool:
        """fig7 pretrains as fig4 trains: DIR/fig4's runs are its pretraining when that folder's
        settings are this one's (a figure that pretrains elsewhere, or with other observations
        or frames per algorithm, trains its own)."""
        fig4, mine_fig = FIGURES["fig4"], self.figure
        if mine_fig.pretrain_preset != fig4.env_preset or mine_fig.observations or mine_fig.frame_stack:
            return False
        saved = read_identity(self.out / "fig4")
        if saved is None:
            return False
        mine = {**self.identity(), "experiment": "fig4"}
        return saved == mine


def _check_machine(specs: Sequence[RunSpec], jobs: int) -> None:
    """The runs that will train, against this machine: their actors against its CPUs, and
    the memory of the runs that train at once (``jobs`` sequential runs side by side, then
    each distributed run alone)."""
    from apex_pong.run.checks import check_actors
    from apex_pong.run.resources import check_memory, estimate_memory

    todo = [s for s in specs if run_state(s) != "done"]
    cfgs = {id(s): config_from_dict(s.overrides) for s in todo}
    seen: set[tuple[int, Any]] = set()
    for s in todo:
        cfg = cfgs[id(s)]
        if (cfg.num_actors, cfg.ray_address) not in seen:
            seen.add((cfg.num_actors, cfg.ray_address))
            check_actors(cfg)
    sequential = [cfgs[id(s)] for s in todo if s.num_actors == 0]
    if sequential:
        started = [c for c in chains(specs) if all(s.num_actors == 0 for s in c)]
        started = [c for c in started if any(id(s) in cfgs for s in c)]
        at_once = min(jobs, len(started)) if jobs > 1 and len(started) > 1 else 1
        biggest = max(sequential, key=lambda c: estimate_memory(c)["total"])
        try:
            check_memory(biggest, runs=at_once)
        except ValueError as exc:
            hint = f" or fewer at once (--jobs {at_once} now)" if at_once > 1 else ""
            raise ValueError(f"{exc}{hint}") from None
    done: set[tuple[Any, ...]] = set()
    for s in todo:
        cfg = cfgs[id(s)]
        key = (cfg.num_actors, cfg.replay_capacity, cfg.replay_shards, cfg.obs, cfg.envs)
        if s.num_actors >= 1 and key not in done:
            done.add(key)
            check_memory(cfg)


def default_jobs() -> int:
    """Sequential runs trained at once by default: one per core, at most 4 (each takes a core:
    one torch thread, its games and its learner in one process; about 0.5 GiB of memory)."""
    return max(1, min(4, os.cpu_count() or 1))


def chains(specs: Sequence[RunSpec]) -> list[list[RunSpec]]:
    """``specs`` as chains that must run in order (fig7: a pretraining run, then its fine-tuning
    run, which starts from its weights); other runs are chains of one."""
    out: list[list[RunSpec]] = []
    for spec in specs:
        if spec.phase == "finetune" and out and out[-1][-1].phase == "pretrain":
            out[-1].append(spec)
        else:
            out.append([spec])
    return out


def make_experiment(name: str, out: str | Path, budget: str = "short", **kw: Any) -> Experiment:
    """An :class:`Experiment` by names (``budget`` one of smoke, short, pixels, paper)."""
    if budget not in BUDGETS:
        raise ValueError(f"budget={budget!r} is not allowed; allowed: {', '.join(BUDGETS)}")
    if "algos" in kw:  # the old names of the distributed algorithms are read as their new ones
        kw["algos"] = tuple(algorithm_key(a) for a in kw["algos"])
    return Experiment(name=name, out=Path(out), budget=BUDGETS[budget], **kw)
