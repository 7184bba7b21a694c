"""Outputs that exist are kept: every file a command writes for its user is refused in one line
(exit 2, nothing on disk changed) when it exists, unless the command is given --force, which
replaces it (whole: no temporary file left beside it).

Table-driven: one row per command and output. ``args`` may use ``{run}`` (a finished tiny run)
and ``{tmp}`` (the row's folder); ``setup`` makes what the command needs in ``{tmp}`` first;
``target`` is the output (relative to ``{tmp}``) that is made to exist before the command runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from apex_pong.cli import main


def _experiment_folder(tmp: Path, run: Path) -> None:
    """A finished fig4 (one DQN seed at the smoke budget) as an earlier invocation left it."""
    from apex_pong.config import config_from_dict, dump_toml
    from apex_pong.experiments.planner import make_experiment

    exp = make_experiment("fig4", tmp / "exp", "smoke", seeds=1, algos=("dqn",))
    (spec,) = exp.plan()
    spec.path.mkdir(parents=True)
    (spec.path / "config.toml").write_text(dump_toml(config_from_dict(spec.overrides)))
    shutil.copy(run / "episodes.csv", spec.path / "episodes.csv")
    summary = {"interrupted": False, "error": None, "env_steps": spec.env_steps, "episodes": 3}
    (spec.path / "summary.json").write_text(json.dumps(summary))
    (exp.folder / "experiment.json").write_text(json.dumps({"identity": exp.identity()}))


def _summaries(tmp: Path, run: Path) -> None:
    _experiment_folder(tmp, run)
    stats = ("mean", "ci_low", "ci_high", "n")
    cols = [f"{k}_{s}" for k in ("final_avg_reward", "episodes_to_target") for s in stats]
    row = ["1.0", "0.5", "1.5", "1/1", "20", "15", "25", "1/1"]
    text = "algorithm," + ",".join(cols) + "\n" + "dqn," + ",".join(row) + "\n"
    (tmp / "exp" / "fig4" / "summary.csv").write_text(text)


EXPERIMENT = (
    "experiment", "fig4", "--out", "{tmp}/exp", "--budget", "smoke", "--seeds", "1", "--algos", "dqn",
)  # fmt: skip


EVAL = (
    "eval", "--checkpoint", "{run}", "--episodes", "1", "--video", "{tmp}/game.gif",
    "--video-max-frames", "3",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Row:
    id: str
    args: tuple[str, ...]
    target: str
    setup: Callable[[Path, Path], None] | None = None


ROWS = [
    Row("eval-video", EVAL, "game.gif"),
    Row("plot-out", ("plot", "{run}", "--out", "{tmp}/fig.png"), "fig.png"),
    Row(
        "export-file",
        ("export", "--checkpoint", "{run}", "--format", "torchscript", "--out", "{tmp}/policy.pt"),
        "policy.pt",
    ),
    Row(
        "export-contract",
        ("export", "--checkpoint", "{run}", "--format", "torchscript", "--out", "{tmp}/policy.pt"),
        "policy.pt.json",
    ),
    Row("experiment-figure", EXPERIMENT, "exp/fig4/figure.png", _experiment_folder),
    Row("experiment-results", EXPERIMENT, "exp/fig4/results.csv", _experiment_folder),
    Row("experiment-summary", EXPERIMENT, "exp/fig4/summary.csv", _experiment_folder),
    Row("experiment-claims", ("experiment", "claims", "--out", "{tmp}/exp"), "exp/claims.md", _summaries),
]

OLD = b"an earlier output, not to be lost\n"


def _tree(root: Path) -> dict[str, tuple[str, int]]:
    return {
        str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _run(row: Row, run: Path, tmp: Path, *extra: str) -> int:
    argv = [a.format(run=run, tmp=tmp) for a in row.args] + list(extra)
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own errors
        return int(exc.code)


@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.id)
def test_an_existing_output_is_kept_without_force_and_replaced_with_it(row, finished_run, tmp_path, capsys):
    if row.setup is not None:
        row.setup(tmp_path, finished_run)
    target = tmp_path / row.target
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(OLD)
    before = _tree(tmp_path)
    capsys.readouterr()

    assert _run(row, finished_run, tmp_path) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert str(target) in err[0] and "already exists; pass --force to replace it" in err[0], err
    assert _tree(tmp_path) == before  # the output and everything beside it as they were

    assert _run(row, finished_run, tmp_path, "--force") == 0, capsys.readouterr().err
    assert target.read_bytes() != OLD  # replaced by this command's output
    leftovers = [p.name for p in target.parent.iterdir() if p.name.startswith(".")]
    assert leftovers == [], leftovers  # written through a temporary file that was renamed


def test_every_command_that_writes_a_file_takes_force():
    """A new command (or output) that writes a file has a row above and a --force flag."""
    from apex_pong.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in ("eval", "plot", "export", "experiment"):
        flags = {opt for action in sub.choices[name]._actions for opt in action.option_strings}
        assert "--force" in flags, name
    assert {r.args[0] for r in ROWS} == {"eval", "plot", "export", "experiment"}


def test_bench_startup_refuses_kept_run_directories_that_hold_files_before_it_measures(
    tmp_path, monkeypatch, capsys
):
    """`bench startup --keep DIR` writes DIR/round-<i>-seed-<s>/ (a training run each): one that
    holds files is refused before the floor is measured or a run starts, not after."""
    from apex_pong.bench import startup_bench

    monkeypatch.setattr(startup_bench, "measure_floor", lambda: pytest.fail("measured before the check"))
    (tmp_path / "round-1-seed-4").mkdir(parents=True)
    (tmp_path / "round-1-seed-4" / "episodes.csv").write_text(OLD.decode())
    before = _tree(tmp_path)
    assert main(["bench", "startup", "--keep", str(tmp_path), "--rounds", "2", "--seed", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "round-1-seed-4" in err[0] and "--keep" in err[0], err
    assert _tree(tmp_path) == before
