"""The operating system's refusals are bad input too: `apex-pong train --config X` and
`apex-pong train --resume RUN` whose config.toml is a folder, a device, a FIFO, a huge or endless
file, not UTF-8 or unreadable end with one line on stderr and exit status 2, within seconds, with
nothing on disk changed (no run directory made, the run's files as they were)."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from apex_pong.cli import main


def _sparse(path: Path, size: int) -> None:
    with open(path, "wb") as fh:
        fh.truncate(size)


def _make(kind: str, path: Path) -> str:
    """Make ``path`` the bad thing ``kind``; returns the path to pass."""
    if kind == "folder":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind in ("dev-zero", "dev-urandom"):
        path.symlink_to("/dev/zero" if kind == "dev-zero" else "/dev/urandom")
    elif kind == "huge":
        _sparse(path, 3 << 30)
    elif kind == "not-utf8":
        path.write_bytes(b"lr = 0.001\n# \xe9t\xe9\n")
    elif kind == "unreadable":
        path.write_text("lr = 0.001\n")
    else:
        raise AssertionError(kind)
    return str(path)


KINDS = {
    "folder": "is a folder",
    "fifo": "is a FIFO",
    "dev-zero": "is a character device",
    "dev-urandom": "is a character device",
    "huge": "is 3221225472 bytes; allowed: at most 1 MiB",
    "not-utf8": "is not UTF-8 text (byte 0xe9 at offset 13)",
    "unreadable": "cannot be read (Permission denied)",
}


def _refuse_open_of(monkeypatch, target: str) -> None:
    """``target`` cannot be opened, as for a user without read permission (these tests may run
    as root, whom a mode of 000 does not stop)."""
    real_open = os.open

    def fake_open(path, *args, **kwargs):
        if os.fspath(path) == target:
            raise PermissionError(13, "Permission denied", target)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", fake_open)


def _tree(root: Path) -> dict[str, tuple[str, int]]:
    """Every entry under ``root``: a regular file's checksum and mtime, other kinds by name."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink() or not path.is_file() or path.stat().st_size > 1 << 20:
            out[rel] = ("other", 0)
        else:
            out[rel] = (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns)
    return out


def _main_within(argv: list[str], seconds: float = 20.0) -> int:
    """``main(argv)`` in a thread: a reader that blocks (a FIFO) fails the test, not hangs it."""
    result: list[object] = []

    def target():
        try:
            result.append(main(argv))
        except SystemExit as exc:
            result.append(exc.code)
        except BaseException as exc:  # the test reports it
            result.append(exc)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"apex-pong {' '.join(argv)} did not answer within {seconds} s"
    (code,) = result
    assert isinstance(code, int), code
    return code


@pytest.mark.parametrize("kind", KINDS)
def test_train_config_that_is_not_a_small_readable_text_file(kind, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # a run would go to ./runs/
    bad = _make(kind, tmp_path / "my.toml")
    if kind == "unreadable":
        _refuse_open_of(monkeypatch, bad)
    before = _tree(tmp_path)
    assert _main_within(["train", "--config", bad, "--metrics-port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"config file {bad!r} {KINDS[kind]}" in err[0], err
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "huge", "not-utf8", "unreadable"])
def test_resume_of_a_run_whose_config_toml_is_not_a_text_file(
    kind, finished_run, tmp_path, monkeypatch, capsys
):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    (run / "config.toml").unlink()
    bad = _make(kind, run / "config.toml")
    if kind == "unreadable":
        _refuse_open_of(monkeypatch, bad)
    before = _tree(tmp_path)
    assert _main_within(["train", "--resume", str(run), "--env-steps", "800"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"config file {bad!r} {KINDS[kind]}" in err[0], err
    assert _tree(tmp_path) == before


def test_a_fifo_as_config_is_refused_by_the_real_command_within_seconds(tmp_path):
    fifo = _make("fifo", tmp_path / "pipe.toml")
    proc = subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", "train", "--config", fifo],
        capture_output=True, text=True, timeout=60, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "is a FIFO" in lines[0] and "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe.toml"]
