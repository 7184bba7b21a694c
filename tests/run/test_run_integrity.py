"""A run's files are never lost, mixed or overwritten by a command that is refused, crashes or
runs beside another: every case is checked with the folder's checksums before and after.

The classes: a run in use by another process (its lock), a checkpoint that is not this run's
(another run's of the same shape, another network, another game), a ``config.toml`` that lost
settings or was edited, a spent budget, a folder or name the OS refuses. Each is one line on
stderr and exit status 2 from the CLI (a ``ValueError`` from the library), checked before any
file is touched.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from apex_pong.cli import main
from apex_pong.run.lock import LOCK_NAME, RunLock
from apex_pong.run.rundir import load_checkpoint, save_checkpoint

TINY = [
    "--env-steps", "400", "--envs", "4", "--points-to-win", "2", "--learning-starts", "64",
    "--batch-size", "16", "--replay-capacity", "2000", "--eval-episodes", "1", "--metrics-port", "0",
    "--checkpoint-interval", "200", "--no-progress", "--samples-per-insert", "4", "--hidden", "32,32",
    "--eval-interval", "0",
]  # fmt: skip


def checksums(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (the lock file's note aside: it names its last holder)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != LOCK_NAME:
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run_cli(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def error_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if "error" in ln]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Two finished tiny runs of the same shape (trained once for the module, then copied)."""
    root = tmp_path_factory.mktemp("runs")
    for name, seed in (("a", "0"), ("b", "1")):
        assert main(["train", "--run-dir", str(root / name), "--seed", seed, *TINY]) == 0
    return root / "a", root / "b"


@pytest.fixture
def run_a(two_runs, tmp_path):
    copy = tmp_path / "a"
    shutil.copytree(two_runs[0], copy)
    return copy


def _swap_in_other_checkpoint(run: Path, other: Path) -> None:
    shutil.copy(other / "checkpoint.pt", run / "checkpoint.pt")


def _edit_hidden(run: Path, other: Path) -> None:
    text = (run / "config.toml").read_text()
    (run / "config.toml").write_text(
        text.replace("hidden = [\n    32,\n    32,\n]", "hidden = [\n    64,\n]")
    )
    assert "64" in (run / "config.toml").read_text()


def _cut_at_a_table(run: Path, other: Path) -> None:
    """config.toml cut where a [table] begins (a disk full mid-write by another tool)."""
    text = (run / "config.toml").read_text()
    cut = text.index("\n[", len(text) // 3)
    (run / "config.toml").write_text(text[: cut + 1])


def _points_in_config(run: Path, other: Path) -> None:
    text = (run / "config.toml").read_text()
    (run / "config.toml").write_text(text.replace("points_to_win = 2", "points_to_win = 5"))


def _old_checkpoint_of_another_run(run: Path, other: Path) -> None:
    """Another run's checkpoint rewritten without an identity (as an older version wrote it)."""
    payload = load_checkpoint(other)
    payload.pop("identity")
    payload.pop("format")
    save_checkpoint(run / "checkpoint.pt", payload)


CASES = {
    "another run's checkpoint of the same shape": (_swap_in_other_checkpoint, [], "belongs to run"),
    "a checkpoint without its run's identity": (_old_checkpoint_of_another_run, [], "names no run"),
    "config.toml's network edited": (_edit_hidden, [], "hidden"),
    "config.toml cut at a table boundary": (_cut_at_a_table, [], "lacks"),
    "config.toml's game edited": (_points_in_config, [], "points_to_win"),
    "the game changed by a flag": (None, ["--points-to-win", "3"], "points_to_win"),
    "the network changed by a flag": (None, ["--hidden", "16"], "hidden"),
    "the budget already spent": (None, ["--env-steps", "400"], "already at its budget"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_refused_resume_changes_nothing(case, run_a, two_runs, capsys):
    change, flags, expected = CASES[case]
    if change is not None:
        change(run_a, two_runs[1])
    before = checksums(run_a)
    code, _out, err = run_cli(capsys, "train", "--resume", str(run_a), "--env-steps", "800", *flags)
    assert code == 2, err
    lines = error_lines(err)
    assert len(lines) == 1 and expected in lines[0], err
    assert "Traceback" not in err
    assert checksums(run_a) == before


def test_a_resume_of_a_run_in_use_is_refused_naming_the_process(run_a, capsys):
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from apex_pong.run.lock import RunLock
            RunLock({str(run_a)!r}).acquire()
            print("held", flush=True)
            time.sleep(60)
        """)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        before = checksums(run_a)
        code, _, err = run_cli(capsys, "train", "--resume", str(run_a), "--env-steps", "800")
        assert code == 2
        lines = error_lines(err)
        assert len(lines) == 1 and f"in use by process {holder.pid}" in lines[0], err
        assert checksums(run_a) == before
        # Readers are not held back by the lock.
        code, _out, err = run_cli(capsys, "eval", "--checkpoint", str(run_a), "--episodes", "1", "--json")
        assert code == 0, err
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # The kernel released the killed holder's lock: the run resumes.
    code, _, err = run_cli(capsys, "train", "--resume", str(run_a), "--env-steps", "800")
    assert code == 0, err
    assert load_checkpoint(run_a)["counters"]["env_steps"] >= 800


def test_two_processes_never_train_one_new_run_directory(tmp_path, capsys):
    """A run directory made by one process and locked: a second ``train`` into it is refused
    (it is not empty), and a second into a folder whose lock is held (its files not yet
    written) is refused too, without removing the folder."""
    target = tmp_path / "new"
    target.mkdir()
    lock = RunLock(target)
    lock.acquire()
    try:
        code, _, err = run_cli(capsys, "train", "--run-dir", str(target), *TINY)
        assert code == 2 and "in use by process" in err, err
        assert target.is_dir() and [p.name for p in target.iterdir()] == [LOCK_NAME]
    finally:
        lock.release()


def test_library_refusals_are_value_errors_naming_the_value(run_a):
    from apex_pong.api import plan_run

    with pytest.raises(ValueError, match="points_to_win=3"):
        plan_run(resume=run_a, overrides={"env_steps": 800, "points_to_win": 3})


def test_a_checkpoint_names_its_run_and_settings(run_a):
    payload = load_checkpoint(run_a)
    toml = (run_a / "config.toml").read_text()
    ident = payload["identity"]
    assert ident["run_id"] and f'id = "{ident["run_id"]}"' in toml
    assert len(ident["settings_hash"]) == 16


# ---------------------------------------------------------------- the OS's refusals
def test_a_name_too_long_for_the_file_system_is_refused_before_anything_is_made(tmp_path, capsys):
    target = tmp_path / "deep" / ("x" * 300)
    code, _, err = run_cli(capsys, "train", "--run-dir", str(target), *TINY)
    assert code == 2 and len(error_lines(err)) == 1 and "bytes" in err, err
    assert not (tmp_path / "deep").exists()


@pytest.fixture
def read_only_folder(tmp_path):
    """A folder this process cannot write: a read-only tmpfs as root (root ignores mode bits),
    mode 0555 otherwise."""
    folder = tmp_path / "ro"
    folder.mkdir()
    mounted = False
    if os.geteuid() == 0:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(folder)],
                              capture_output=True)  # fmt: skip
        mounted = done.returncode == 0
    if not mounted:
        folder.chmod(0o555)
    yield folder
    if mounted:
        subprocess.run(["umount", "-l", str(folder)], check=False)
    else:
        folder.chmod(0o755)


def test_a_read_only_folder_is_refused_in_one_line(read_only_folder, capsys):
    if os.geteuid() == 0 and not os.path.ismount(read_only_folder):
        pytest.skip("root without a read-only mount: mode bits do not stop root")
    code, _, err = run_cli(capsys, "train", "--run-dir", str(read_only_folder / "run"), *TINY)
    assert code == 2 and len(error_lines(err)) == 1, err
    assert "Traceback" not in err
    assert list(read_only_folder.iterdir()) == []


# ---------------------------------------------------------------- how a run ends
def test_a_run_whose_checkpoint_fails_ends_failed_with_its_last_good_checkpoint(
    tmp_path, monkeypatch, capsys
):
    """A periodic checkpoint that cannot be written (a full disk): the run ends, exit 1 and one
    line; summary.json says failed and why; the checkpoint on disk is the last good one."""
    from apex_pong.run import lifecycle

    real = lifecycle.save_checkpoint
    calls = []

    def second_fails(path, payload):
        calls.append(payload["counters"]["env_steps"])
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))
        real(path, payload)

    monkeypatch.setattr(lifecycle, "save_checkpoint", second_fails)
    run = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "--run-dir", str(run), *TINY)
    assert code == 1, err
    lines = error_lines(err)
    assert len(lines) == 1 and "No space left" in lines[0], err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "failed" and "No space left" in summary["error"]
    assert load_checkpoint(run)["counters"]["env_steps"] == calls[0]


def test_every_way_a_run_ends_leaves_a_summary_with_its_status(tmp_path, capsys):
    run = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "--run-dir", str(run), *TINY)
    assert code == 0, err
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"


def test_the_lock_is_released_when_the_run_ends(tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(capsys, "train", "--run-dir", str(run), *TINY)[0] == 0
    lock = RunLock(run)
    lock.acquire()  # not held by anyone any more
    lock.release()
    note = json.loads((run / LOCK_NAME).read_text())
    assert note["pid"] == os.getpid()


def test_a_killed_run_can_be_resumed_at_once(tmp_path):
    """SIGKILL leaves no stale lock: the kernel dropped it with the process."""
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "apex_pong.cli", "train", "--run-dir", str(run), *TINY[2:],
         "--env-steps", "100000000"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "checkpoint.pt").exists():
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        time.sleep(0.2)
    time.sleep(0.5)
    proc.kill()
    proc.wait()
    done = load_checkpoint(run)["counters"]["env_steps"]
    out = subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", "train", "--resume", str(run),
         "--env-steps", str(done + 400)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]


def test_a_run_of_a_version_without_identities_resumes_and_gets_one(run_a, capsys):
    payload = load_checkpoint(run_a)
    payload.pop("identity")
    payload.pop("format")
    save_checkpoint(run_a / "checkpoint.pt", payload)
    text = (run_a / "config.toml").read_text()
    (run_a / "config.toml").write_text(text[: text.index("[identity]")])
    code, _, err = run_cli(capsys, "train", "--resume", str(run_a), "--env-steps", "600")
    assert code == 0, err
    ident = load_checkpoint(run_a)["identity"]
    assert ident["run_id"] and f'id = "{ident["run_id"]}"' in (run_a / "config.toml").read_text()
    code, _, err = run_cli(capsys, "train", "--resume", str(run_a), "--env-steps", "800")
    assert code == 0, err


def test_an_experiment_never_removes_a_run_another_process_is_training(tmp_path):
    """A run cut off before its first checkpoint is trained again from the start by a later
    experiment invocation, which removes its folder first: never while another process holds it."""
    from apex_pong.experiments.executor import ExperimentFailed, execute
    from apex_pong.experiments.runspec import RunSpec

    run = tmp_path / "dqn__seed0"
    run.mkdir()
    (run / "config.toml").write_text("")
    (run / "episodes.csv").write_text("episode\n")  # files, no checkpoint: "stale"
    spec = RunSpec("dqn", 0, 0, run, {"run_dir": str(run), "env_steps": 400}, label="DQN")
    before = checksums(run)
    # Another process trains it (flock is per open file, so this holds it even in one process).
    with RunLock(run), pytest.raises(ExperimentFailed, match="in use by process"):
        execute(spec, lambda line: None)
    assert checksums(run) == before


def test_the_lock_file_never_holds_a_password():
    from apex_pong.run.lock import shown_command

    argv = [
        "apex-pong",
        "train",
        "--redis-url",
        "redis://:hunter2@127.0.0.1:6379/0",
        "--redis-url=redis://u:pw@h/1",
    ]
    shown = " ".join(shown_command(argv))
    assert "hunter2" not in shown and ":pw@" not in shown
    assert "127.0.0.1:6379/0" in shown and "--redis-url=" in shown
