"""Run one of the paper's experiments into ``DIR/<experiment>/`` and write its tables and figure.

``DIR/figN/`` holds one run directory per algorithm and seed (``<algo>__seed<S>``; fig7 adds
``__finetune``, scaling ``__actors<N>``), and the experiment's files:

- ``experiment.json``: the settings every run shares (budget, observations, actors, the replay
  ratio in samples per inserted transition, env steps), the versions of the libraries and the
  machine, and how long the last invocation took;
- ``results.csv``: every episode of every run (``algorithm,seed,[num_actors,][phase,]episode,
  reward,length,env_steps,wall_time_s,medium_speed``);
- ``summary.csv``: per algorithm, over seeds, the mean and 95% bootstrap interval (rliable) of the
  final average reward, the episodes, env steps and wall time to a 10-episode average of +10 (over
  the seeds that reached it: ``*_reached`` says how many), the run's wall time and its greedy
  evaluation;
- ``figure.png`` (see :mod:`apex_pong.experiments.plots`); fig7 also ``forgetting.csv``.

Starting an experiment again with the same ``DIR`` skips every finished run (``summary.json``
present, not interrupted, at the budget) and resumes a cut-off one from its ``checkpoint.pt``; a
run cut off before its first checkpoint starts over. All distributed runs of one invocation share
one local Ray, started once.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig, config_from_dict
from apex_pong.experiments.paper import (
    ALGORITHMS,
    BUDGETS,
    FIGURES,
    FORGETTING_GAMES,
    TARGET_REWARD,
    TARGET_WINDOW,
    Budget,
    Figure,
)
from apex_pong.experiments.reuse import (
    check_run_settings,
    extended_env_steps,
    is_finished,
    load_summary,
    read_identity,
    run_state,
)
from apex_pong.experiments.runspec import RunSpec

RESULT_FIELDS = ("episode", "reward", "length", "env_steps", "wall_time_s", "medium_speed")
EVAL_SEED = 424_242  # seed of the forgetting table's greedy games (the same games for every model)


class ExperimentInterrupted(Exception):
    """A run was stopped (Ctrl-C); the same command resumes it."""


class ExperimentFailed(Exception):
    """A run ended with an error (its summary names it)."""


@dataclass
class Experiment:
    """An experiment's settings; :meth:`plan` gives its runs, :func:`run_experiment` runs them."""

    name: str
    out: Path
    budget: Budget
    seeds: int = 1
    obs: str = "state"
    num_actors: int = 2
    algos: tuple[str, ...] = tuple(ALGORITHMS)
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

    @property
    def figure(self) -> Figure:
        return FIGURES[self.name]

    @property
    def folder(self) -> Path:
        return self.out / self.name

    def validate(self) -> Experiment:
        if self.name not in FIGURES:
            raise ValueError(f"experiment={self.name!r} is not allowed; allowed: {', '.join(FIGURES)}")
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
        self._check_existing()
        for spec in specs:
            check_run_settings(spec)
        self._check_outputs()
        self._check_machine(specs)
        return self

    def outputs(self) -> list[Path]:
        """The files :func:`write_outputs` writes for the user (experiment.json, the folder's
        own record, is rewritten by every invocation and is not one of them)."""
        names = ["results.csv", "summary.csv", "figure.png"]
        if self.figure.pretrain_preset:
            names.append("forgetting.csv")
        return [self.folder / n for n in names]

    def _check_outputs(self) -> None:
        """An earlier invocation's tables and figure are kept unless ``force``: refused before
        any run trains (a folder cut off before them completes without --force)."""
        from apex_pong.run.outputs import check_writable_output

        for path in self.outputs():
            check_writable_output(path, self.force, what="from an earlier invocation of this experiment")

    def _check_machine(self, specs: Sequence[RunSpec]) -> None:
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
            jobs = self.jobs or default_jobs()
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

    # ----------------------------------------------------------------- the runs
    def common_overrides(self) -> dict[str, Any]:
        from apex_pong.experiments.paper import RUN_DEFAULTS

        out = {**RUN_DEFAULTS, **self.budget.overrides, "obs": self.obs, **self.extra}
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
        overrides = {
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
        return RunSpec(algorithm, seed, num_actors, folder / name, overrides, episodes, phase, a.label)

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

    def _check_existing(self) -> None:
        saved = read_identity(self.folder)
        if saved is not None and saved != self.identity():
            diff = ", ".join(
                f"{k}={saved.get(k)!r}"
                for k in sorted(set(saved) | set(self.identity()))
                if saved.get(k) != self.identity().get(k)
            )
            raise ValueError(
                f"{str(self.folder)!r} holds this experiment with other settings ({diff}); "
                "pass the same settings to continue it or another --out"
            )

    def _fig4_reusable(self) -> bool:
        saved = read_identity(self.out / "fig4")
        if saved is None:
            return False
        mine = {**self.identity(), "experiment": "fig4"}
        return saved == mine


# ---------------------------------------------------------------- one run
def execute(spec: RunSpec, log: Callable[[str], None]) -> dict[str, Any]:
    """Run (or resume, or extend) one run until it is finished; returns its summary."""
    from apex_pong.api import NotStarted, prepare_run, run_training

    state = run_state(spec)
    what = f"{spec.label} seed {spec.seed}" + (f" ({spec.phase})" if spec.phase != "train" else "")
    if spec.num_actors:
        what += f", {spec.num_actors} actors"
    if state == "done":
        log(f"{what}: finished, skipped ({spec.path})")
        return load_summary(spec.path) or {}
    if state == "stale":
        log(f"{what}: cut off before its first checkpoint, starting over ({spec.path})")
        shutil.rmtree(spec.path)
    while True:
        if state in ("new", "stale"):
            log(f"{what}: training {spec.env_steps} env steps ({spec.path})")
            run = prepare_run(overrides=spec.overrides)
        else:
            target = max(spec.env_steps, extended_env_steps(spec))
            log(f"{what}: resuming to {target} env steps ({spec.path})")
            run = prepare_run(resume=spec.path, overrides={"env_steps": target})
        t0 = time.perf_counter()
        try:
            summary = run_training(run)
        except NotStarted as exc:  # what the run wrote was undone
            raise ExperimentFailed(f"{what}: {exc}") from None
        if summary.get("error"):
            raise ExperimentFailed(f"{what}: {summary['error']} ({spec.path})")
        if summary.get("interrupted"):
            raise ExperimentInterrupted(f"{what} was stopped at {summary.get('env_steps')} env steps")
        log(
            f"{what}: {summary.get('episodes')} episodes, final 10-episode average "
            f"{_fmt(summary.get('final_avg_reward_10'))}, {time.perf_counter() - t0:.0f} s"
        )
        if is_finished(spec, summary):
            return summary
        state = "resume"  # the paper budget: more episodes needed


def execute_reported(spec: RunSpec, log: Callable[[str], None]) -> dict[str, Any]:
    """:func:`execute`, with any error of the run (a checkpoint that does not load, a full disk,
    a library's exception) as ExperimentFailed naming the run, in one line."""
    try:
        return execute(spec, log)
    except (ExperimentFailed, ExperimentInterrupted):
        raise
    except Exception as exc:
        kind = "" if isinstance(exc, (ValueError, OSError)) else f"{type(exc).__name__}: "
        raise ExperimentFailed(f"{spec.path}: {kind}{first_line(exc)}") from None


def first_line(exc: BaseException) -> str:
    """The first line of an error's text (its type's name when it has none); an OSError with its
    file name, which ``str`` gives only for some."""
    text = str(exc).strip()
    if isinstance(exc, OSError) and exc.strerror and exc.filename:
        text = f"{exc.strerror}: {exc.filename}"
    return text.splitlines()[0] if text else type(exc).__name__


def _fmt(x: Any) -> str:
    return "n/a" if x is None else f"{float(x):+.2f}"


# ---------------------------------------------------------------- the tables
def run_rows(spec: RunSpec) -> list[dict[str, Any]]:
    from apex_pong.run.rundir import read_episodes

    if not (spec.path / "episodes.csv").is_file():
        return []
    return read_episodes(spec.path)


def results_rows(exp: Experiment, specs: Sequence[RunSpec]) -> list[dict[str, Any]]:
    rows = []
    for spec in specs:
        for r in run_rows(spec):
            row: dict[str, Any] = {"algorithm": spec.algorithm, "seed": spec.seed}
            if exp.name == "scaling":
                row["num_actors"] = spec.num_actors
            if exp.figure.pretrain_preset:
                row["phase"] = spec.phase
            row.update({k: r[k] for k in RESULT_FIELDS})
            rows.append(row)
    return rows


def samples_per_insert_of(cfg: dict[str, Any]) -> float:
    """The replay ratio a run trained at: learner samples per inserted transition (both trainers)."""
    return float(cfg.get("samples_per_insert", TrainConfig.samples_per_insert))


def run_metrics(spec: RunSpec, window: int) -> dict[str, Any]:
    """One run's figures: final average, first episode / env steps / wall time at +10, totals."""
    from apex_pong.config import load_toml
    from apex_pong.experiments.stats import final_average, first_reach

    rows = run_rows(spec)
    rewards = [r["reward"] for r in rows]
    reach = first_reach(rewards, TARGET_REWARD, TARGET_WINDOW)
    summary = load_summary(spec.path) or {}
    cfg = load_toml(spec.path / "config.toml") if (spec.path / "config.toml").is_file() else {}
    return {
        "final_avg_reward": final_average(rewards, window),
        "episodes_to_target": reach,
        "env_steps_to_target": rows[reach - 1]["env_steps"] if reach else None,
        "wall_time_to_target_s": rows[reach - 1]["wall_time_s"] if reach else None,
        "wall_time_s": summary.get("wall_time_s"),
        "env_steps": summary.get("env_steps"),
        "episodes": len(rows),
        "eval_mean_reward": (summary.get("eval") or {}).get("mean_reward"),
        "env_steps_per_s": summary.get("env_steps_per_s"),
        "samples_per_insert": samples_per_insert_of(cfg) if cfg else None,
    }


SUMMARY_METRICS = (
    "final_avg_reward",
    "episodes_to_target",
    "env_steps_to_target",
    "wall_time_to_target_s",
    "wall_time_s",
    "eval_mean_reward",
)


def summary_rows(exp: Experiment, specs: Sequence[RunSpec], forgetting: list[dict[str, Any]] | None = None):
    """Per algorithm (per actor count for scaling; the fine-tuning runs for fig7): means and CIs."""
    from apex_pong.experiments.stats import mean_ci

    window = exp.figure.window
    keep = [s for s in specs if s.phase != "pretrain"]
    groups: dict[tuple[str, int], list[RunSpec]] = {}
    for s in keep:
        groups.setdefault((s.algorithm, s.num_actors), []).append(s)
    out = []
    for (algorithm, n), mine in groups.items():
        per_run = [run_metrics(s, window) for s in mine]
        row: dict[str, Any] = {
            "algorithm": algorithm,
            "label": ALGORITHMS[algorithm].label,
            "num_actors": n,
            "seeds": len(mine),
            "budget": exp.budget.name,
            "obs": exp.obs,
            "env_steps_budget": mine[0].env_steps,
            "samples_per_insert": _same([m["samples_per_insert"] for m in per_run]),
            "episodes_mean": sum(m["episodes"] for m in per_run) / len(per_run),
            "window": window,
        }
        for key in SUMMARY_METRICS:
            ci = mean_ci([m[key] for m in per_run])
            row[f"{key}_mean"] = ci["mean"]
            row[f"{key}_ci_low"] = ci["ci_low"]
            row[f"{key}_ci_high"] = ci["ci_high"]
            row[f"{key}_n"] = f"{ci['n']}/{ci['of']}"
        if forgetting is not None:
            mine_f = [f for f in forgetting if f["algorithm"] == algorithm]
            for key in ("forgetting", "episodes_to_90pct", "baseline_before", "baseline_after"):
                ci = mean_ci([f[key] for f in mine_f])
                row[f"{key}_mean"] = ci["mean"]
                row[f"{key}_ci_low"] = ci["ci_low"]
                row[f"{key}_ci_high"] = ci["ci_high"]
                row[f"{key}_n"] = f"{ci['n']}/{ci['of']}"
        out.append(row)
    if exp.name == "scaling":
        _speedups(out)
    return out


def _speedups(rows: list[dict[str, Any]]) -> None:
    """Wall-time speed-up to +10 of each actor count against the smallest count of its algorithm."""
    for row in rows:
        base = min((r for r in rows if r["algorithm"] == row["algorithm"]), key=lambda r: r["num_actors"])
        a, b = float(base["wall_time_to_target_s_mean"]), float(row["wall_time_to_target_s_mean"])
        row["speedup_vs_fewest_actors"] = a / b if a == a and b == b and b > 0 else math.nan


def _same(values: list[Any]) -> Any:
    vals = {v for v in values if v is not None}
    return vals.pop() if len(vals) == 1 else ";".join(map(str, sorted(vals)))


# ---------------------------------------------------------------- fig7
def evaluate_run(path: Path, preset: str, games: int, seed: int = EVAL_SEED) -> float:
    """Mean greedy reward of a run's final weights over ``games`` games on ``preset``."""
    import torch

    from apex_pong.agents.build import make_learner
    from apex_pong.envs import RefractivePongEnv
    from apex_pong.run.evaluate import evaluate
    from apex_pong.run.rundir import load_checkpoint

    payload = load_checkpoint(path)
    cfg = config_from_dict({"device": "cpu"}, config_from_dict(dict(payload["config"])))
    env_kwargs = cfg.env_kwargs(preset)
    probe = RefractivePongEnv(**env_kwargs)
    learner = make_learner(cfg, tuple(probe.observation_space.shape), int(probe.action_space.n))
    probe.close()
    learner.load_state_dict(payload["learner"])
    with torch.no_grad():
        return float(evaluate(learner.online, env_kwargs, games, seed=seed, device="cpu")["mean_reward"])


def forgetting_rows(exp: Experiment, specs: Sequence[RunSpec], log: Callable[[str], None]):
    """Per algorithm and seed: greedy scores before/after fine-tuning on both media, the
    forgetting on the baseline, and the fine-tuning episodes to 90% of the pre-shift score."""
    from apex_pong.experiments.stats import first_reach

    pre = {(s.algorithm, s.seed): s for s in specs if s.phase == "pretrain"}
    rows = []
    for ft in (s for s in specs if s.phase == "finetune"):
        p = pre[(ft.algorithm, ft.seed)]
        base, new = exp.figure.pretrain_preset or "baseline", exp.figure.env_preset
        before_base = evaluate_run(p.path, base, FORGETTING_GAMES)
        after_base = evaluate_run(ft.path, base, FORGETTING_GAMES)
        before_new = evaluate_run(p.path, new, FORGETTING_GAMES)
        after_new = evaluate_run(ft.path, new, FORGETTING_GAMES)
        rewards = [r["reward"] for r in run_rows(ft)]
        threshold = 0.9 * before_base
        reach = first_reach(rewards, threshold, TARGET_WINDOW) if before_base > 0 else None
        rows.append(
            {
                "algorithm": ft.algorithm,
                "seed": ft.seed,
                "games": FORGETTING_GAMES,
                "baseline_before": before_base,
                "baseline_after": after_base,
                "forgetting": before_base - after_base,
                f"{new}_before": before_new,
                f"{new}_after": after_new,
                "target_90pct": threshold if before_base > 0 else math.nan,
                "episodes_to_90pct": reach,
                "finetune_episodes": len(rewards),
            }
        )
        log(
            f"{ft.label} seed {ft.seed}: baseline {before_base:+.1f} -> {after_base:+.1f} after "
            f"fine-tuning; {new} {before_new:+.1f} -> {after_new:+.1f}"
        )
    return rows


# ---------------------------------------------------------------- files
def write_csv(path: Path, rows: list[dict[str, Any]], fields: Sequence[str] | None = None) -> None:
    from apex_pong.run.rundir import atomic_write_text

    names = list(fields or [])
    for row in rows:
        for k in row:
            if k not in names:
                names.append(k)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(v) for k, v in row.items()})
    atomic_write_text(path, buf.getvalue())


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return v


def read_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("apex-pong", "torch", "numpy", "gymnasium", "ray", "rliable", "matplotlib", "scipy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "cpu": cpu, "system": platform.system()}


def write_experiment_json(exp: Experiment, specs: Sequence[RunSpec], extra: dict[str, Any]) -> None:
    from apex_pong.run.rundir import atomic_write_text

    sample = specs[0].overrides if specs else {}
    body = {
        "identity": exp.identity(),
        "figure": exp.figure.title,
        "env_preset": exp.figure.env_preset,
        "pretrain_preset": exp.figure.pretrain_preset,
        "algos": list(exp.algos),
        "seeds": list(range(exp.seeds)),
        "actor_counts": list(exp.actor_counts) if exp.name == "scaling" else None,
        # Every setting of the runs (the trainers' defaults included: samples_per_insert,
        # medium_sigma, ...), less what differs between them.
        "settings": {
            k: v
            for k, v in config_from_dict(sample).to_dict().items()
            if k not in ("run_dir", "seed", "algo", "num_actors", "init_from", "env_preset", "medium_sync")
        },
        "medium_sync": "shared" if any(s.overrides.get("medium_sync") == "shared" for s in specs) else "none",
        "runs": [str(s.path.relative_to(exp.out)) for s in specs],
        "versions": versions(),
        "machine": machine(),
        **extra,
    }
    atomic_write_text(exp.folder / "experiment.json", json.dumps(body, indent=2, sort_keys=True) + "\n")


# ---------------------------------------------------------------- the whole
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


_CHILD_LOG: Any = None  # in a pool's child: the queue its log lines go back to the parent by


def _child_init(queue: Any) -> None:
    """A pool child's start: a process group of its own (a Ctrl-C at the terminal reaches the
    parent only, which passes exactly one SIGINT on to each child), and a log back to the parent."""
    global _CHILD_LOG
    os.setpgrp()
    _CHILD_LOG = queue
    queue.put(("pid", os.getpid()))


def _execute_chain(chain: list[RunSpec]) -> None:
    """A pool's job: run ``chain`` in this (child) process; its log lines go to the parent."""
    for spec in chain:
        execute_reported(spec, lambda msg: _CHILD_LOG.put(("log", msg)))


def _run_sequential_in_parallel(
    exp: Experiment, todo: list[list[RunSpec]], jobs: int, log: Callable[[str], None]
) -> None:
    """Train the sequential chains ``todo``, ``jobs`` at a time, each in a spawned process with
    ``max(1, cores // jobs)`` torch threads (unless the experiment sets ``torch_threads``).

    Ctrl-C (SIGINT to this process) is passed on to every child: each checkpoints its run and
    stops (a second Ctrl-C aborts them, as it does a single run), and ExperimentInterrupted is
    raised once all have. A failed run's error is raised after the runs already going have
    finished (they are not cut off); chains not started yet are dropped.
    """
    import concurrent.futures
    import multiprocessing
    import queue as queue_module
    import signal

    threads = max(1, (os.cpu_count() or 1) // jobs)
    for chain in todo:
        for spec in chain:
            if "torch_threads" not in exp.extra:
                spec.overrides["torch_threads"] = threads
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold Ray or torch threads
    messages = ctx.Queue()
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=_child_init, initargs=(messages,)
    )
    children: set[int] = set()
    interrupted = False

    def drain(timeout_s: float) -> None:
        try:
            kind, value = messages.get(timeout=timeout_s)
            while True:
                if kind == "pid":
                    children.add(int(value))
                else:
                    log(str(value))
                kind, value = messages.get_nowait()
        except queue_module.Empty:
            pass

    try:
        futures = [pool.submit(_execute_chain, chain) for chain in todo]
        error: BaseException | None = None
        pending = set(futures)
        while pending:
            try:
                drain(0.2)
                done = {f for f in pending if f.done()}
                pending -= done
                for fut in done:
                    exc = None if fut.cancelled() else fut.exception()
                    if exc is not None and error is None:
                        error = exc
                        for other in futures:
                            other.cancel()
            except KeyboardInterrupt:
                interrupted = True
                for other in futures:
                    other.cancel()
                for pid in children:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGINT)
        drain(0.0)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if interrupted:
        raise ExperimentInterrupted("stopped (Ctrl-C) while sequential runs were training")
    if isinstance(error, concurrent.futures.process.BrokenProcessPool):
        raise ExperimentFailed(f"a run's process died ({error})") from None
    if error is not None:
        raise error


def run_experiment(exp: Experiment, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run every missing run of ``exp``, then write results.csv, summary.csv, figure.png (and
    fig7's forgetting.csv). Raises ExperimentInterrupted when a run was stopped.

    With ``exp.jobs`` > 1 (default :func:`default_jobs`), the sequential runs train first,
    that many at once in processes of their own; then the distributed runs, one after another
    on one Ray (each uses every core it is given)."""
    exp.validate()
    prefix = f"apex-pong experiment {exp.name}"
    log = log or (lambda msg: print(f"{prefix}: {msg}", file=sys.stderr, flush=True))
    specs = exp.plan()
    exp.folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    write_experiment_json(exp, specs, {"status": "running"})
    started_ray, asked_ray = False, False
    jobs = exp.jobs or default_jobs()
    try:
        order = chains(specs)
        if jobs > 1:
            sequential = [c for c in order if all(s.num_actors == 0 for s in c)]
            todo = [c for c in sequential if any(run_state(s) != "done" for s in c)]
            if len(todo) > 1:  # one alone trains in this process, in order, like the rest
                log(f"training {len(todo)} sequential run(s), {min(jobs, len(todo))} at a time")
                _run_sequential_in_parallel(exp, todo, min(jobs, len(todo)), log)
                order = [c for c in order if c not in todo]
        for spec in (s for c in order for s in c):
            if spec.num_actors >= 1 and not asked_ray and run_state(spec) != "done":
                # Once, at the first distributed run that trains: later runs join it.
                from apex_pong.apex.session import start_ray

                started_ray, asked_ray = start_ray(address=exp.ray_address), True
            execute_reported(spec, log)
    except ExperimentInterrupted:
        write_experiment_json(
            exp, specs, {"status": "interrupted", "invocation_wall_s": time.perf_counter() - t0}
        )
        raise
    except ExperimentFailed:
        write_experiment_json(exp, specs, {"status": "failed", "invocation_wall_s": time.perf_counter() - t0})
        raise
    finally:
        if started_ray:
            from apex_pong.apex.session import stop_ray

            stop_ray()
    return write_outputs(exp, specs, log, invocation_wall_s=time.perf_counter() - t0)


def write_outputs(
    exp: Experiment, specs: Sequence[RunSpec], log: Callable[[str], None], invocation_wall_s: float = 0.0
) -> dict[str, Any]:
    from apex_pong.experiments import plots

    folder = exp.folder
    rows = results_rows(exp, specs)
    base_fields = ["algorithm", "seed"] + (["num_actors"] if exp.name == "scaling" else [])
    base_fields += ["phase"] if exp.figure.pretrain_preset else []
    write_csv(folder / "results.csv", rows, [*base_fields, *RESULT_FIELDS])
    forgetting = None
    if exp.figure.pretrain_preset:
        forgetting = forgetting_rows(exp, specs, log)
        write_csv(folder / "forgetting.csv", forgetting)
    summary = summary_rows(exp, specs, forgetting)
    write_csv(folder / "summary.csv", summary)
    if exp.name == "scaling":
        fig = plots.draw_scaling(summary, exp.figure.title)
    else:
        shown = [r for r in rows if r.get("phase", "train") != "pretrain"]
        groups = plots.groups_from_results(shown, {k: a.label for k, a in ALGORITHMS.items()})
        fig = plots.draw_episodes(groups, exp.figure.window, figure_title(exp))
    drawn = plots.lines_of(fig)
    plots.save(fig, folder / "figure.png")
    runs_wall = sum(float((load_summary(s.path) or {}).get("wall_time_s") or 0.0) for s in specs)
    write_experiment_json(
        exp, specs, {"status": "finished", "invocation_wall_s": invocation_wall_s, "runs_wall_s": runs_wall}
    )
    log(
        f"wrote {folder / 'results.csv'}, summary.csv, figure.png"
        + (", forgetting.csv" if forgetting else "")
    )
    return {
        "folder": str(folder),
        "summary": summary,
        "forgetting": forgetting,
        "runs": len(specs),
        "lines": drawn,
    }


def figure_title(exp: Experiment) -> str:
    return (
        f"{exp.figure.title}\n{exp.obs} observations, budget {exp.budget.name}, "
        f"{exp.seeds} seed{'s' if exp.seeds > 1 else ''}"
        + (
            f", {exp.num_actors} actors for the distributed runs"
            if any(ALGORITHMS[a].distributed for a in exp.algos)
            else ""
        )
    )


def make_experiment(name: str, out: str | Path, budget: str = "short", **kw: Any) -> Experiment:
    """An :class:`Experiment` by names (``budget`` one of smoke, short, paper)."""
    if budget not in BUDGETS:
        raise ValueError(f"budget={budget!r} is not allowed; allowed: {', '.join(BUDGETS)}")
    return Experiment(name=name, out=Path(out), budget=BUDGETS[budget], **kw)
