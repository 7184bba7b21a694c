"""Writes an experiment's files: results.csv, summary.csv, forgetting.csv, experiment.json, figure.png."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from apex_pong.config import config_from_dict
from apex_pong.experiments.evaluation import forgetting_rows
from apex_pong.experiments.paper import ALGORITHMS
from apex_pong.experiments.planner import Experiment
from apex_pong.experiments.reuse import load_summary
from apex_pong.experiments.runspec import RunSpec
from apex_pong.experiments.tables import RESULT_FIELDS, results_rows, summary_rows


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


def write_outputs(
    exp: Experiment, specs: Sequence[RunSpec], log: Callable[[str], None], invocation_wall_s: float = 0.0
) -> dict[str, Any]:
    """Write the experiment's files into ``DIR/figN/``, beside one run directory per algorithm and
    seed (``<algo>__seed<S>``; fig7 adds ``__finetune``, scaling ``__actors<N>``):

    - ``experiment.json``: the settings every run shares (budget, observations, actors, the replay
      ratio in samples per inserted transition, env steps), the versions of the libraries and the
      machine, and how long the last invocation took;
    - ``results.csv``: every episode of every run (``algorithm,seed,[num_actors,][phase,]episode,
      reward,length,env_steps,wall_time_s,medium_speed``);
    - ``summary.csv``: per algorithm, over seeds, the mean and 95% interval (Student-t, see
      :mod:`apex_pong.experiments.stats`) of the final average reward, the episodes, env steps
      and wall time to a 10-episode average of +10 (over the seeds that reached it: ``*_reached``
      says how many), the run's wall time and its greedy evaluation;
    - ``figure.png`` (see :mod:`apex_pong.experiments.plots`); fig7 also ``forgetting.csv``.
    """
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
        fig = _draw_phase(exp, specs, rows, pretrain=False)
    drawn = plots.lines_of(fig)
    plots.save(fig, folder / "figure.png")
    if exp.figure.summarize_pretrain:
        plots.save(_draw_phase(exp, specs, rows, pretrain=True), folder / "pretrain.png")
    runs_wall = sum(float((load_summary(s.path) or {}).get("wall_time_s") or 0.0) for s in specs)
    write_experiment_json(
        exp, specs, {"status": "finished", "invocation_wall_s": invocation_wall_s, "runs_wall_s": runs_wall}
    )
    log(
        f"wrote {folder / 'results.csv'}, summary.csv, figure.png"
        + (", forgetting.csv" if forgetting else "")
        + (", pretrain.png" if exp.figure.summarize_pretrain else "")
    )
    return {
        "folder": str(folder),
        "summary": summary,
        "forgetting": forgetting,
        "runs": len(specs),
        "lines": drawn,
    }


def _draw_phase(exp: Experiment, specs: Sequence[RunSpec], rows: list[dict[str, Any]], pretrain: bool):
    """The figure of the fine-tuning (or only) runs, or with ``pretrain`` of the pretraining ones:
    every game's reward as a moving average, the greedy evaluations beside it."""
    from apex_pong.experiments import plots

    def shown(phase: str) -> bool:
        return (phase == "pretrain") == pretrain

    groups = plots.groups_from_results(
        [r for r in rows if shown(r.get("phase", "train"))], {k: a.label for k, a in ALGORITHMS.items()}
    )
    evals: plots.EvalGroups = {}
    for spec in specs:  # the same runs, in the same order, as their games above
        if shown(spec.phase):
            evals.setdefault(ALGORITHMS[spec.algorithm].label, []).append(plots.evals_of(spec.path))
    title = figure_title(exp)
    if pretrain:
        first = f"{exp.figure.title.split(';')[0]}: the pretraining on {exp.figure.pretrain_preset}"
        title = title.replace(exp.figure.title, first)
    return plots.draw_episodes(groups, exp.figure.window, title, evals=evals)


def figure_title(exp: Experiment) -> str:
    stacks = exp.figure.frame_stack
    frames = (
        " (" + ", ".join(f"{algo} {n} frame{'s' if n > 1 else ''}" for algo, n in stacks.items()) + ")"
        if stacks and "frame_stack" not in exp.extra
        else ""
    )
    obs = exp.figure.obs_of(exp.obs or "state")
    gap = "\n" if frames else " "  # a long second line is broken before the budget
    return (
        f"{exp.figure.title}\n{obs} observations{frames},{gap}budget {exp.budget.name}, "
        f"{exp.seeds} seed{'s' if exp.seeds > 1 else ''}"
        + (
            f", {exp.num_actors} actors for the distributed runs"
            if any(ALGORITHMS[a].distributed for a in exp.algos)
            else ""
        )
    )
