"""Soak: two Ape-X actors and the learner for a set time, each process's resident memory sampled.

Usage::

    python benchmarks/soak.py                      # 30 minutes, state observations
    python benchmarks/soak.py --minutes 10 --obs pixels --plot benchmarks/img/soak-pixels.png

It starts ``apex-pong train --num-actors 2`` (a budget it never reaches), reads every process of
the run from /proc every ``--interval`` seconds (the driver, the learner, the replay shard, the
two actors: Ray names its workers ``ray::<Class>``) and records its resident set size
(``VmRSS``). After ``--minutes`` it stops the run with SIGINT (the clean stop: checkpoint and
summary written) and writes a JSON report and a plot.

Growth after warm-up, per process: the median RSS of the last 10% of the samples over the
median RSS of the samples just after the warm-up (the first ``--warmup`` fraction of the time,
by then the replay is full), minus one. The soak passes when every process grew by at most
``--max-growth`` (5%).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROLES = (("ray::ApexActor", "actor"), ("ray::ApexLearner", "learner"), ("ray::ReplayShardActor", "replay"))


def _children() -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                text = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            ppid = int(text[text.rindex(")") + 2 :].split()[1])
            out.setdefault(ppid, []).append(int(entry))
    return out


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _role(pid: int, driver: int) -> str | None:
    if pid == driver:
        return "driver"
    try:
        title = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
    except OSError:
        return None
    for prefix, role in ROLES:
        if title.startswith(prefix):
            return role
    return None


def sample(driver: int) -> dict[int, tuple[str, float]]:
    """pid -> (role, RSS MB) of the run's processes now."""
    children = _children()
    out: dict[int, tuple[str, float]] = {}
    todo = [driver]
    seen: set[int] = set()
    while todo:
        pid = todo.pop()
        if pid in seen:
            continue
        seen.add(pid)
        todo.extend(children.get(pid, ()))
        role = _role(pid, driver)
        rss = _rss_mb(pid)
        if role is not None and rss is not None:
            out[pid] = (role, rss)
    return out


def growth(series: list[tuple[float, float]], warmup_s: float, total_s: float) -> dict[str, float] | None:
    """Median RSS just after warm-up, at the end, and the relative growth between them."""
    after = [mb for t, mb in series if warmup_s <= t <= warmup_s + max(60.0, 0.05 * total_s)]
    end = [mb for t, mb in series if t >= 0.9 * total_s]
    if not after or not end:
        return None
    base, last = statistics.median(after), statistics.median(end)
    return {"after_warmup_mb": base, "end_mb": last, "growth": last / base - 1.0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--obs", choices=["state", "pixels"], default="state")
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between samples")
    parser.add_argument("--warmup", type=float, default=0.25, help="fraction of the time that is warm-up")
    parser.add_argument("--max-growth", type=float, default=0.05)
    parser.add_argument("--replay-capacity", type=int, default=50_000)
    parser.add_argument(
        "--out", default=None, help="JSON report (default benchmarks/results/soak-<obs>.json)"
    )
    parser.add_argument("--plot", default=None, help="PNG plot (default benchmarks/img/soak-<obs>.png)")
    args = parser.parse_args(argv)
    here = Path(__file__).resolve().parent
    out = Path(args.out or here / "results" / f"soak-{args.obs}.json")
    plot = Path(args.plot or here / "img" / f"soak-{args.obs}.png")
    total_s = args.minutes * 60.0
    run_dir = Path(tempfile.mkdtemp(prefix="apex-soak-")) / "run"
    cmd = [
        sys.executable, "-m", "apex_pong.cli", "train", "--num-actors", "2", "--obs", args.obs,
        "--algo", "dqn", "--env-steps", str(10**12), "--replay-capacity", str(args.replay_capacity),
        "--learning-starts", "2000", "--eval-episodes", "0", "--eval-interval", "0",
        "--checkpoint-interval", "500000", "--metrics-port", "0", "--no-progress",
        "--run-dir", str(run_dir),
    ]  # fmt: skip
    err_path = run_dir.parent / "train.err"
    with err_path.open("wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
    series: dict[int, list[tuple[float, float]]] = {}
    roles: dict[int, str] = {}
    t0 = time.monotonic()
    try:
        while (now := time.monotonic() - t0) < total_s:
            if proc.poll() is not None:
                print(err_path.read_text()[-3000:], file=sys.stderr)
                return 1
            for pid, (role, mb) in sample(proc.pid).items():
                roles[pid] = role
                series.setdefault(pid, []).append((now, mb))
            time.sleep(args.interval)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(300)
            except subprocess.TimeoutExpired:
                proc.kill()
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    warmup_s = args.warmup * total_s
    processes = {}
    counts: dict[str, int] = {}
    for pid in sorted(series, key=lambda p: (roles[p], p)):
        role = roles[pid]
        counts[role] = counts.get(role, 0) + 1
        label = f"{role}-{counts[role] - 1}" if role == "actor" else role
        if label in processes:  # a restarted process: keep the longest-lived one's label
            label = f"{label}-pid{pid}"
        processes[label] = {
            "pid": pid,
            "samples": series[pid],
            **(growth(series[pid], warmup_s, total_s) or {}),
        }
    worst = max((p.get("growth", 0.0) for p in processes.values()), default=0.0)
    report = {
        "benchmark": "soak",
        "obs": args.obs,
        "minutes": args.minutes,
        "interval_s": args.interval,
        "warmup_s": warmup_s,
        "max_growth": args.max_growth,
        "replay_capacity": args.replay_capacity,
        "env_steps": summary.get("env_steps"),
        "learner_updates": summary.get("learner_updates"),
        "replay_size": (summary.get("shards") or {}).get("0", {}).get("size"),
        "worst_growth": worst,
        "passed": bool(processes) and worst <= args.max_growth,
        "processes": processes,
        "machine": {"cpus": os.cpu_count()},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    _plot(report, plot)
    for label, p in processes.items():
        before, after, g = (p.get(k, float("nan")) for k in ("after_warmup_mb", "end_mb", "growth"))
        print(f"{label:10s} {before:8.1f} MB -> {after:8.1f} MB  growth {g * 100:+.2f}%")
    verdict = "passed" if report["passed"] else "FAILED"
    print(f"{verdict}: worst growth {worst * 100:+.2f}% (limit {args.max_growth:.0%}); {out}")
    return 0 if report["passed"] else 1


def _plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, p in report["processes"].items():
        t = [s[0] / 60 for s in p["samples"]]
        ax.plot(t, [s[1] for s in p["samples"]], label=label)
    ax.axvline(report["warmup_s"] / 60, color="grey", ls="--", lw=1, label="end of warm-up")
    ax.set_xlabel("minutes")
    ax.set_ylabel("resident memory (MB)")
    ax.set_title(f"soak: 2 actors + learner, {report['obs']} observations, {report['minutes']:g} min")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
