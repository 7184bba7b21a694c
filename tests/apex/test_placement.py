"""CPU placement: the plan's table, and pinning every thread of a process (in a child process)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from apex_pong.apex.placement import cpu_plan


@pytest.mark.parametrize(
    "cpus, threads, expected",
    [
        ([0, 1], 1, {"learner_reserved": [1], "others": [0]}),
        ([0, 1, 2, 3], 2, {"learner_reserved": [2, 3], "others": [0, 1]}),
        ([0, 1, 2, 3], 9, {"learner_reserved": [1, 2, 3], "others": [0]}),  # one is always left
        ([4, 6, 2], 1, {"learner_reserved": [6], "others": [2, 4]}),
    ],
)
@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_plan_table(cpus, threads, expected):
    assert cpu_plan("auto", threads, local=True, cpus=cpus) == expected


def test_nothing_is_pinned_off_a_local_multicore_run():
    assert cpu_plan("off", 1, local=True, cpus=[0, 1]) is None
    assert cpu_plan("auto", 1, local=False, cpus=[0, 1]) is None  # a cluster's nodes are not ours
    assert cpu_plan("auto", 1, local=True, cpus=[3]) is None  # one CPU: nothing to keep apart


@pytest.mark.parametrize(
    ("mode", "threads", "match"), [("always", 1, "pin_cpus='always'"), ("auto", 0, "learner_threads=0")]
)
def test_bad_plan_arguments(mode, threads, match):
    with pytest.raises(ValueError, match=match):
        cpu_plan(mode, threads)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_pinning_moves_every_thread_and_later_ones():
    code = textwrap.dedent(
        """
        import os, threading, time
        from apex_pong.apex.placement import pin_this_process
        stop = threading.Event()
        early = threading.Thread(target=stop.wait, daemon=True)
        early.start()                      # exists before pinning (like Ray's own threads)
        cpu = min(os.sched_getaffinity(0))
        assert pin_this_process([cpu])
        late = threading.Thread(target=stop.wait, daemon=True)
        late.start()                       # started after: inherits the set
        sets = {tid: os.sched_getaffinity(int(tid)) for tid in os.listdir("/proc/self/task")}
        stop.set()
        print(len(sets), all(s == {cpu} for s in sets.values()))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    count, all_pinned = out.stdout.split()
    assert int(count) >= 3 and all_pinned == "True"


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_cpus_the_machine_lacks_change_nothing():
    code = textwrap.dedent(
        """
        import os
        from apex_pong.apex.placement import pin_this_process
        before = os.sched_getaffinity(0)
        print(pin_this_process([4095]), os.sched_getaffinity(0) == before)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True"]
