"""A checkpoint write that fails part way: the run directory sits on a tiny tmpfs that the test
fills up after the first checkpoints, so the next checkpoint hits ENOSPC in the middle of its
write. The previous checkpoint stays loadable, no temporary file is left behind, and the run
ends (exit status 1) with one line saying why.

Mounting needs root (CAP_SYS_ADMIN). Where the mount is refused, the same failure part way is
made with a file size limit on the trainer instead (``prlimit RLIMIT_FSIZE``: EFBIG at the
limit; Python ignores SIGXFSZ), so the test runs everywhere and never skips.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
from pathlib import Path

import pytest

from apex_pong.run.rundir import load_checkpoint

pytestmark = pytest.mark.integration


@pytest.fixture
def small_disk(tmp_path: Path):
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], capture_output=True)
    yield mount if done.returncode == 0 else None
    if done.returncode == 0:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_checkpoint_write_failing_part_way_keeps_the_previous_one(small_disk, start_train, faults, tmp_path):
    run_dir = (small_disk or tmp_path) / "run"
    train = start_train(
        *faults.flags(num_actors=0, env_steps=10_000_000, checkpoint_interval=2000, run_dir=run_dir)
    )
    c = faults.wait_for(
        lambda: (train.proc.poll() is not None and pytest.fail(train.stderr()[-3000:]))
        or ((c := faults.checkpoint_counters(run_dir)) and c["env_steps"] >= 2000 and c),
        300, "a checkpoint",
    )  # fmt: skip
    size = (run_dir / "checkpoint.pt").stat().st_size
    assert size > 16_384  # room below it for episodes.csv rows, not for a checkpoint
    if small_disk is not None:  # fill the disk, leaving half a checkpoint free
        st = os.statvfs(small_disk)
        with open(small_disk / "filler", "wb") as fh:
            fh.write(b"\0" * max(0, st.f_bavail * st.f_frsize - size // 2))
    else:  # every file of the trainer may grow to the checkpoint's half
        csv_size = (run_dir / "episodes.csv").stat().st_size
        limit = max(size // 2, csv_size + 8192)
        resource.prlimit(train.pid, resource.RLIMIT_FSIZE, (limit, limit))
    rc = train.wait()
    err = train.stderr()
    assert rc == 1, err[-3000:]
    lines = [ln for ln in err.splitlines() if ln.startswith(("apex-pong: error", "apex-pong train: error"))]
    assert len(lines) == 1 and "checkpoint.pt" in lines[0], err[-3000:]
    assert "Traceback" not in err
    assert ("No space left" if small_disk is not None else "too large") in lines[0]
    payload = load_checkpoint(run_dir)  # the previous checkpoint, whole
    assert payload["counters"]["env_steps"] >= c["env_steps"]
    assert not [p.name for p in run_dir.iterdir() if p.name.endswith(".tmp")]
    # The run says how it ended: failed, and why (the failed checkpoint's temporary file was
    # removed, which leaves room for the summary).
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "failed" and "checkpoint.pt" in summary["error"], summary
