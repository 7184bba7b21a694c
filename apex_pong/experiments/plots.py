"""Figures drawn like the paper's: reward per episode on top, time steps per episode below, and
under them the greedy evaluations over env steps.

Each algorithm's curve is a trailing moving average over episodes (10, or 100 for figure 6; the
first episodes average what there is so far). With several seeds the line is the mean over seeds
of each seed's moving average, over the episodes every seed has played, and the shaded band spans
the lowest to the highest seed. A dashed horizontal line marks each algorithm's final average
(the mean over seeds of the last ``window`` episodes' rewards) and the legend gives its value
beside the name, as in the paper.

The training average of a distributed run mixes in its exploring games (per-actor epsilons up to
0.4), which the paper's sequential curves do not have; the third panel draws what every algorithm
plays without exploring: each run's greedy evaluations (``evals.csv``: the mean reward of its
``eval_episodes`` games, at the env steps of the weights evaluated), the mean over seeds at the
env steps they share (each seed's curve interpolated there) and the band from the lowest to the
highest seed.

Every line carries a ``gid`` (``reward:<label>``, ``length:<label>``, ``final:<label>``,
``greedy:<label>``) so that tests and scripts can read back exactly what was drawn. matplotlib
runs on its Agg backend.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from apex_pong.experiments.stats import final_average, moving_average


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


#: label -> one (rewards, lengths) pair per seed, each in episode order.
Groups = dict[str, list[tuple[Sequence[float], Sequence[float]]]]
#: label -> one (env_steps, mean greedy reward) pair per seed, each in env-step order.
EvalGroups = dict[str, list[tuple[Sequence[float], Sequence[float]]]]


def greedy_curves(evals: EvalGroups) -> dict[str, dict[str, Any]]:
    """Per label: the env steps every seed's evaluations span (the first seed's points there),
    the mean over seeds there, and the lowest and highest seed."""
    out: dict[str, dict[str, Any]] = {}
    for label, seeds in evals.items():
        seeds = [(np.asarray(x, float), np.asarray(y, float)) for x, y in seeds if len(x)]
        if not seeds:
            continue
        lo, hi = max(x[0] for x, _ in seeds), min(x[-1] for x, _ in seeds)
        grid = next(x for x, _ in seeds)
        grid = grid[(grid >= lo) & (grid <= hi)]
        if not len(grid):
            continue
        ys = np.stack([np.interp(grid, x, y) for x, y in seeds])
        out[label] = {
            "env_steps": grid,
            "mean": ys.mean(axis=0),
            "low": ys.min(axis=0),
            "high": ys.max(axis=0),
            "seeds": len(seeds),
        }
    return out


def curves(groups: Groups, window: int) -> dict[str, dict[str, Any]]:
    """What :func:`draw_episodes` plots, per label: episodes, reward/length mean and band, final."""
    out: dict[str, dict[str, Any]] = {}
    for label, seeds in groups.items():
        seeds = [(np.asarray(r, float), np.asarray(n, float)) for r, n in seeds]
        n = min((len(r) for r, _ in seeds), default=0)
        if n == 0:
            continue
        rew = np.stack([moving_average(r, window)[:n] for r, _ in seeds])
        length = np.stack([moving_average(ln, window)[:n] for _, ln in seeds])
        finals = [final_average(r, window) for r, _ in seeds]
        out[label] = {
            "episode": np.arange(1, n + 1),
            "reward": rew.mean(axis=0),
            "reward_low": rew.min(axis=0),
            "reward_high": rew.max(axis=0),
            "length": length.mean(axis=0),
            "length_low": length.min(axis=0),
            "length_high": length.max(axis=0),
            "final": float(np.mean([f for f in finals if f is not None])),
            "seeds": len(seeds),
        }
    return out


def draw_episodes(
    groups: Groups,
    window: int,
    title: str,
    path: str | Path | None = None,
    evals: EvalGroups | None = None,
):
    """Draw the figure (two panels over episodes, and the greedy panel over env steps when
    ``evals`` holds any); saves it as PNG at ``path`` when given; returns the Figure."""
    plt = _pyplot()
    data = curves(groups, window)
    greedy = greedy_curves(evals or {})
    if greedy:
        fig, (top, bottom, third) = plt.subplots(3, 1, figsize=(9, 10), height_ratios=(1, 1, 1))
        bottom.sharex(top)
    else:
        fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, c) in enumerate(data.items()):
        color = colors[i % len(colors)]
        x = c["episode"]
        top.plot(x, c["reward"], color=color, gid=f"reward:{label}", label=f"{label} ({c['final']:+.1f})")
        bottom.plot(x, c["length"], color=color, gid=f"length:{label}", label=label)
        if c["seeds"] > 1:
            top.fill_between(x, c["reward_low"], c["reward_high"], color=color, alpha=0.2, lw=0)
            bottom.fill_between(x, c["length_low"], c["length_high"], color=color, alpha=0.2, lw=0)
        top.axhline(c["final"], color=color, ls="--", lw=1, gid=f"final:{label}")
    seeds = sorted({c["seeds"] for c in data.values()})
    seed_note = (
        f"\nmean of {'/'.join(map(str, seeds))} seeds, band: lowest to highest" if seeds != [1] else ""
    )
    top.set_title(title + seed_note, fontsize=10)
    top.set_ylabel(f"reward per episode\n({window}-episode moving average)", fontsize=9)
    bottom.set_ylabel(f"time steps per episode\n({window}-episode moving average)", fontsize=9)
    bottom.set_xlabel("episode")
    if data:
        top.legend(loc="lower right", fontsize=8, title="final average", title_fontsize=8)
    axes = [top, bottom]
    if greedy:
        labels = list(data) + [k for k in greedy if k not in data]
        for label, g in greedy.items():
            color = colors[labels.index(label) % len(colors)]
            third.plot(g["env_steps"], g["mean"], color=color, marker=".", gid=f"greedy:{label}", label=label)
            if g["seeds"] > 1:
                third.fill_between(g["env_steps"], g["low"], g["high"], color=color, alpha=0.2, lw=0)
        third.set_ylabel("greedy evaluation\n(mean reward, no exploration)", fontsize=9)
        third.set_xlabel("env steps")
        third.legend(loc="lower right", fontsize=8)
        axes.append(third)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    if path is not None:
        save(fig, path)
    return fig


def _num(row: dict[str, Any], key: str) -> float:
    try:
        return float(row.get(key, math.nan))
    except (TypeError, ValueError):
        return math.nan


def draw_scaling(rows: list[dict[str, Any]], title: str, path: str | Path | None = None):
    """Wall time and env steps to a 10-episode average of +10, and the final greedy evaluation,
    against the number of actors (0: the sequential trainer).

    ``rows``: one per (label, num_actors) with ``*_mean``, ``*_ci_low``, ``*_ci_high`` of
    ``wall_time_to_target_s``, ``env_steps_to_target`` and ``eval_mean_reward``. A count whose runs
    never got to +10 is not left out: it is drawn as an open marker at what the run spent (its
    ``wall_time_s_mean``, its ``env_steps_budget``), a lower bound, labelled "not reached"; those
    points carry the gid ``<key>:<label>:not-reached``.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    labels = sorted({r["label"] for r in rows})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    spent = {"wall_time_to_target_s": "wall_time_s_mean", "env_steps_to_target": "env_steps_budget"}
    for i, label in enumerate(labels):
        color = colors[i % len(colors)]
        mine = sorted((r for r in rows if r["label"] == label), key=lambda r: r["num_actors"])
        for ax, key in zip(axes, ("wall_time_to_target_s", "env_steps_to_target", "eval_mean_reward")):
            pts = [r for r in mine if not math.isnan(_num(r, f"{key}_mean"))]
            x = [r["num_actors"] for r in pts]
            y = np.array([_num(r, f"{key}_mean") for r in pts])
            lo = np.array([_num(r, f"{key}_ci_low") for r in pts])
            hi = np.array([_num(r, f"{key}_ci_high") for r in pts])
            err = np.vstack([np.nan_to_num(y - lo), np.nan_to_num(hi - y)]) if pts else None
            shown = f"{label} (0 actors: sequential)" if any(r["num_actors"] == 0 for r in mine) else label
            bars = ax.errorbar(x, y, yerr=err, marker="o", capsize=3, color=color, label=shown)
            bars.lines[0].set_gid(f"{key}:{label}")
            if key not in spent:
                continue
            missed = [
                r for r in mine if math.isnan(_num(r, f"{key}_mean")) and not math.isnan(_num(r, spent[key]))
            ]
            if missed:
                mx = [r["num_actors"] for r in missed]
                my = [_num(r, spent[key]) for r in missed]
                ax.plot(
                    mx,
                    my,
                    ls="none",
                    marker="^",
                    mfc="none",
                    color=color,
                    ms=9,
                    gid=f"{key}:{label}:not-reached",
                )
                for xv, yv in zip(mx, my):
                    ax.annotate(
                        "not reached\n(run ended here)",
                        (xv, yv),
                        textcoords="offset points",
                        xytext=(0, -26),
                        ha="center",
                        fontsize=7,
                        color=color,
                    )
    counts = sorted({int(r["num_actors"]) for r in rows})
    axes[0].set_title(title, fontsize=11)
    axes[0].set_ylabel("wall time to a 10-episode\naverage of +10 (s)", fontsize=9)
    axes[1].set_ylabel("env steps to a 10-episode\naverage of +10", fontsize=9)
    axes[2].set_ylabel("final greedy evaluation\n(mean reward)", fontsize=9)
    axes[2].set_xlabel("actors (0: the sequential trainer)")
    for ax in axes:
        ax.grid(alpha=0.3)
        if counts:
            ax.set_xticks(counts)
        if labels:
            ax.legend(fontsize=8)
    # Honest scales: time and env steps from 0, and the greedy panel at least 4 reward points
    # tall, so that one point lost in 10 games (+20.0 against +19.9) does not fill the panel.
    for ax in axes[:2]:
        ax.set_ylim(bottom=0)
    lo, hi = axes[2].get_ylim()
    if hi - lo < 4:
        mid = (lo + hi) / 2
        axes[2].set_ylim(mid - 2, mid + 2)
    fig.tight_layout()
    if path is not None:
        save(fig, path)
    return fig


def lines_of(fig) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every line of ``fig`` that has a gid: gid -> (x, y), exactly as drawn."""
    out = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            if line.get_gid():
                out[line.get_gid()] = (
                    np.asarray(line.get_xdata(), float),
                    np.asarray(line.get_ydata(), float),
                )
    return out


def save(fig, path: str | Path, force: bool = True) -> None:
    """Write the PNG through a temporary file and a rename (:func:`apex_pong.run.outputs.atomic_output`;
    ``force=False`` keeps a file that appeared meanwhile: ValueError), then close the figure."""
    from apex_pong.run.outputs import atomic_output

    plt = _pyplot()
    try:
        with atomic_output(path, force, "--out") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)


def groups_from_results(rows: list[dict[str, Any]], label_of_key: dict[str, str]) -> Groups:
    """results.csv rows (algorithm, seed, reward, length) grouped by the algorithm's label."""
    by: dict[tuple[str, int], tuple[list[float], list[float]]] = {}
    order: list[str] = []
    for row in rows:
        key = row["algorithm"]
        if key not in order:
            order.append(key)
        r, n = by.setdefault((key, int(row["seed"])), ([], []))
        r.append(float(row["reward"]))
        n.append(float(row["length"]))
    groups: Groups = {}
    for key in order:
        seeds = sorted(s for k, s in by if k == key)
        groups[label_of_key.get(key, key)] = [by[(key, s)] for s in seeds]
    return groups


def evals_of(run_dir: str | Path) -> tuple[list[float], list[float]]:
    """A run's greedy evaluations (``evals.csv``): env steps and mean rewards, in order (empty
    lists for a run without that file)."""
    from apex_pong.run.runlog import read_csv

    path = Path(run_dir) / "evals.csv"
    if not path.is_file():
        return [], []
    rows = sorted((r for r in read_csv(path) if r.get("env_steps") is not None), key=lambda r: r["env_steps"])
    return [float(r["env_steps"]) for r in rows], [float(r["mean_reward"]) for r in rows]


def labelled_runs(run_dirs: Sequence[str | Path]) -> list[tuple[str, Path, list[dict[str, Any]]]]:
    """``(label, folder, episode rows)`` of each run directory: the paper's name of its algorithm,
    with the medium added when the runs do not all share one. ValueError for an unreadable run."""
    from apex_pong.config import load_toml
    from apex_pong.experiments.paper import label_of
    from apex_pong.run.rundir import read_episodes

    found = []
    for d in run_dirs:
        d = Path(d)
        if not (d / "episodes.csv").is_file() or not (d / "config.toml").is_file():
            raise ValueError(f"run directory {str(d)!r} has no episodes.csv and config.toml")
        try:
            cfg = load_toml(d / "config.toml")
            rows = read_episodes(d)
        except KeyError as exc:
            raise ValueError(f"run directory {str(d)!r}: episodes.csv lacks the column {exc}") from None
        except ValueError as exc:
            raise ValueError(f"run directory {str(d)!r}: {str(exc).splitlines()[0]}") from None
        found.append((cfg, d, rows))
    presets = {cfg.get("env_preset", "baseline") for cfg, _, _ in found}
    out = []
    for cfg, d, rows in found:
        label = label_of(cfg.get("algo", "dqn"), int(cfg.get("num_actors", 0)))
        if len(presets) > 1:
            label = f"{label} ({cfg.get('env_preset', 'baseline')})"
        out.append((label, d, rows))
    return out


def groups_from_run_dirs(run_dirs: Sequence[str | Path]) -> Groups:
    """Run directories grouped by :func:`labelled_runs`'s label (runs alike are seeds)."""
    groups: Groups = {}
    for label, _, rows in labelled_runs(run_dirs):
        groups.setdefault(label, []).append(([r["reward"] for r in rows], [r["length"] for r in rows]))
    return groups


def evals_from_run_dirs(run_dirs: Sequence[str | Path]) -> EvalGroups:
    """The runs' greedy evaluations grouped as :func:`groups_from_run_dirs` groups their games."""
    evals: EvalGroups = {}
    for label, d, _ in labelled_runs(run_dirs):
        evals.setdefault(label, []).append(evals_of(d))
    return evals


def plot_runs(
    run_dirs: Sequence[str | Path],
    out: str | Path,
    *,
    window: int = 10,
    title: str | None = None,
    force: bool = False,
) -> Path:
    """Draw ``run_dirs`` (:func:`groups_from_run_dirs`) as :func:`draw_episodes` does into the
    PNG ``out`` (missing folders above it are made); ``title`` defaults to the number of runs
    ("3 runs"). ValueError for a bad ``window`` or suffix, an unreadable run, or an existing
    ``out`` without ``force`` (checked before the runs are read)."""
    from apex_pong.run.outputs import check_writable_output

    if window < 1:
        raise ValueError(f"--window={window} is out of range; allowed: an integer >= 1")
    if not str(out).lower().endswith(".png"):
        raise ValueError(f"--out={str(out)!r} has an unsupported suffix; allowed: .png")
    path = check_writable_output(out, force, "--out")
    groups = groups_from_run_dirs(run_dirs)
    evals = evals_from_run_dirs(run_dirs)
    fig = draw_episodes(
        groups, window, title or f"{len(run_dirs)} run{'s' if len(run_dirs) > 1 else ''}", evals=evals
    )
    save(fig, path, force=force)
    return path
