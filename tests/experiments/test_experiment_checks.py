"""`apex-pong experiment` checks every run before it starts Ray or writes experiment.json: each
run's settings, its actors against the CPUs (apex_pong.api.check_actors), the memory of the runs
that train at once (apex_pong.run.resources.check_memory), the files of the runs it reuses (a
corrupt checkpoint, a summary or settings file the OS will not read); an error inside a run is one
line, not a traceback. All fast: no run trains, no Ray starts."""

from __future__ import annotations

import json
import os
import threading

import pytest

from apex_pong.cli import main
from apex_pong.experiments import executor, runner
from apex_pong.experiments.planner import make_experiment
from apex_pong.run import resources

GiB = 1 << 30


@pytest.fixture(autouse=True)
def no_ray_no_training(monkeypatch):
    """Starting Ray or training fails the test: every refusal here comes first."""
    from apex_pong.apex import session

    monkeypatch.setattr(session, "start_ray", lambda *a, **k: pytest.fail("Ray was started"))
    monkeypatch.setattr(executor, "run_sequential_in_parallel", lambda *a, **k: pytest.fail("runs trained"))


def _code(argv) -> int:
    result: list[object] = []

    def target():  # in a thread: a read that blocks (a FIFO) fails the test instead of hanging it
        try:
            result.append(main(argv))
        except SystemExit as exc:
            result.append(exc.code)
        except BaseException as exc:  # the test reports it
            result.append(exc)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(20)
    assert not t.is_alive(), f"apex-pong {' '.join(argv)} did not answer within 20 s"
    (code,) = result
    assert isinstance(code, int), code
    return code


def one_line(capsys, argv, match, code=2):
    assert _code(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert "Traceback" not in err[0]
    return err[0]


def _tree(root):
    return sorted(
        (str(p.relative_to(root)), p.stat().st_mtime_ns if p.is_file() else 0) for p in root.rglob("*")
    )


def test_more_actors_than_a_local_ray_runs_is_refused_before_anything(tmp_path, capsys):
    too_many = 2 * (os.cpu_count() or 1) + 1
    out = tmp_path / "exp"
    argv = ["experiment", "scaling", "--out", str(out), "--budget", "smoke", "--seeds", "1",
            "--num-actors", f"1,{too_many}"]  # fmt: skip
    one_line(capsys, argv, f"num_actors={too_many} is out of range on this machine")
    assert not out.exists()
    with pytest.raises(ValueError, match=f"num_actors={too_many}"):
        make_experiment("scaling", out, "smoke", actor_counts=(1, too_many), algos=("noisy-apex",)).validate()


def test_a_folder_of_finished_runs_is_not_checked_against_the_machine(tmp_path, monkeypatch):
    """Only runs that will train need the CPUs and the memory: a finished one is skipped."""
    monkeypatch.setattr(resources, "available_memory", lambda: (1, "test"))
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=1, algos=("dqn",))
    (spec,) = exp.plan()
    _write_run(spec)
    exp.validate()  # no memory needed: nothing trains
    (spec.path / "summary.json").unlink()
    with pytest.raises(ValueError, match="out of range on this machine"):
        exp.validate()


@pytest.mark.parametrize("jobs, refused", [(1, False), (2, True)])
def test_memory_counts_the_sequential_runs_that_train_at_once(tmp_path, monkeypatch, capsys, jobs, refused):
    from apex_pong.config import config_from_dict

    big = {"replay_capacity": 50_000}  # the replay, not the processes, decides what fits
    exp = make_experiment("fig4", tmp_path / "exp", "smoke", seeds=2, algos=("dqn",), obs="pixels", extra=big)
    one = resources.estimate_memory(config_from_dict(exp.plan()[0].overrides))["total"]
    monkeypatch.setattr(resources, "available_memory", lambda: (int(1.5 * one), "test"))
    monkeypatch.setattr(runner, "run_experiment", lambda exp: {"folder": str(exp.folder)})
    argv = ["experiment", "fig4", "--out", str(tmp_path / "exp"), "--budget", "smoke", "--seeds", "2",
            "--algos", "dqn", "--obs", "pixels", "--jobs", str(jobs),
            "--set", "replay_capacity=50000"]  # fmt: skip
    if refused:
        line = one_line(capsys, argv, "2 runs at once need about")
        assert "available (test); allowed: replay_capacity <= " in line and "--jobs" in line
    else:
        assert _code(argv) == 0
    assert not (tmp_path / "exp").exists()


def test_a_run_that_needs_more_memory_than_the_machine_has_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(resources, "available_memory", lambda: (GiB // 2, "test"))
    out = tmp_path / "exp"
    argv = ["experiment", "fig5", "--out", str(out), "--budget", "short", "--seeds", "1",
            "--algos", "dqn-apex", "--obs", "pixels", "--jobs", "1"]  # fmt: skip
    one_line(capsys, argv, "replay_capacity=100000 is out of range on this machine: the run needs about")
    assert not out.exists()


def _write_run(spec, checkpoint: bytes | None = None, finished: bool = True):
    from apex_pong.config import config_from_dict, dump_toml

    spec.path.mkdir(parents=True)
    (spec.path / "config.toml").write_text(dump_toml(config_from_dict(spec.overrides)))
    (spec.path / "episodes.csv").write_text("episode,actor,reward\n")
    if finished:
        summary = {"interrupted": False, "error": None, "env_steps": spec.env_steps, "episodes": 3}
    else:
        summary = {"interrupted": True, "error": None, "env_steps": 10, "episodes": 0}
    (spec.path / "summary.json").write_text(json.dumps(summary))
    if checkpoint is not None:
        (spec.path / "checkpoint.pt").write_bytes(checkpoint)


ARGV = ["--budget", "smoke", "--seeds", "1", "--algos", "dqn", "--jobs", "1"]


def test_a_cut_off_run_whose_checkpoint_is_corrupt_is_refused_in_one_line(tmp_path, capsys):
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=1, algos=("dqn",))
    (spec,) = exp.plan()
    _write_run(spec, checkpoint=b"PK\x03\x04 not a whole checkpoint", finished=False)
    before = _tree(tmp_path)
    line = one_line(capsys, ["experiment", "fig4", "--out", str(tmp_path), *ARGV], "cannot be reused")
    assert "checkpoint.pt" in line and "corrupt" in line and "remove that run to train it again" in line
    assert _tree(tmp_path) == before  # no experiment.json, the run as it was


def test_fig7_refuses_a_finished_run_whose_checkpoint_its_tables_need(tmp_path):
    """fig7 fine-tunes from the pretraining run's weights and scores both runs' checkpoints."""
    exp = make_experiment("fig7", tmp_path, "smoke", seeds=1, algos=("dqn",))
    pre, _ = exp.plan()
    _write_run(pre, checkpoint=b"garbage")
    with pytest.raises(ValueError, match=r"pretrain.*cannot be reused: checkpoint .* is corrupt"):
        exp.validate()
    (pre.path / "checkpoint.pt").unlink()  # finished, but no weights to fine-tune from
    with pytest.raises(ValueError, match=r"cannot be reused: checkpoint .* does not exist"):
        exp.validate()


@pytest.mark.parametrize("name", ["summary.json", "config.toml", "experiment.json"])
def test_files_of_a_reused_folder_that_the_os_will_not_read_are_one_line(tmp_path, capsys, name):
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=1, algos=("dqn",))
    (spec,) = exp.plan()
    _write_run(spec)
    (exp.folder / "experiment.json").write_text(json.dumps({"identity": exp.identity()}))
    target = (exp.folder if name == "experiment.json" else spec.path) / name
    target.unlink()
    os.mkfifo(target)  # opening it for reading would wait for a writer forever
    before = _tree(tmp_path)
    one_line(capsys, ["experiment", "fig4", "--out", str(tmp_path), *ARGV], "is a FIFO")
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    "error",
    [ValueError("checkpoint 'x' is corrupt\nsecond line"), OSError(28, "No space left on device", "x.csv"),
     RuntimeError("an error of a library\nwith a long\ntraceback text")],
    ids=["value", "os", "runtime"],
)  # fmt: skip
def test_an_error_inside_a_run_is_one_line_and_the_status_says_failed(tmp_path, monkeypatch, capsys, error):
    def fail(spec, log):
        raise error

    monkeypatch.setattr(executor, "execute", fail)
    line = one_line(capsys, ["experiment", "fig4", "--out", str(tmp_path), *ARGV], "error:", code=1)
    assert "dqn__seed0" in line and (getattr(error, "strerror", None) or str(error).splitlines()[0]) in line
    info = json.loads((tmp_path / "fig4" / "experiment.json").read_text())
    assert info["status"] == "failed"
