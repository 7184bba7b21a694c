"""Soak: two Ape-X actors and the learner for a set time, every process of the run sampled.

Usage::

    python benchmarks/soak.py                      # 30 minutes, state observations
    python benchmarks/soak.py --minutes 10 --obs pixels --replay-capacity 10000

It starts ``apex-pong train --num-actors 2`` (a budget it never reaches) in a session of its own
and with a Ray temp dir of its own (``APEX_PONG_RAY_TEMP_DIR``), and every ``--interval``
seconds reads from /proc every process of the run: the driver and all its descendants (Ray's
GCS server, raylet, dashboard, dashboard and runtime-env agents, log monitor, autoscaler
monitor, the workers: ``ray::ApexActor``, ``ray::ApexLearner``, ``ray::ReplayShardActor``,
``ray::EvaluatorCore``, idle ones; the run's Ray watchdog), and any process left in the run's
session (an agent re-parented to init). For each it records the resident set size (``VmRSS``,
and its parts ``RssAnon``, ``RssFile``, ``RssShmem``), and from the run's ``metrics.csv`` the
env steps and the replay's size then.
After ``--minutes`` it stops the run with SIGINT (the clean stop: checkpoint and summary
written) and writes a JSON report and a plot.

Growth after warm-up, per process and of the total (the sum of every process's RSS at each
sample): the median RSS of the last 15% of the time over the median RSS of as long a window just
after the warm-up (the first ``--warmup`` fraction of the time; the replay should be full by
then: the report says when it was), minus one. Also the slope after warm-up (least squares, MiB
per hour) and the growth per million env steps. The soak passes when the total and every
process grew by at most ``--max-growth`` (5%); a process's growth of no more than
``--noise-mib`` (8 MiB) passes whatever its share (a 36 MiB raylet that gains 3 MiB has grown
8%, which is noise in MiB, not a trend that fills a machine), and the report names it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# How a process of the run is named in the report: the first rule its command line matches.
# Ray names its workers ``ray::<Class>`` (``ray::<Class>.<method>`` while one runs).
ROLES = (
    ("ray::ApexActor", "actor"),
    ("ray::ApexLearner", "learner"),
    ("ray::ReplayShardActor", "replay"),
    ("ray::EvaluatorCore", "evaluator"),
    ("ray::DashboardAgent", "dashboard-agent"),
    ("ray::RuntimeEnvAgent", "runtime-env-agent"),
    ("ray::IDLE", "idle-worker"),
    ("ray::", "worker"),
)
PARTS = ("anon", "file", "shmem")  # RssAnon, RssFile, RssShmem: the parts of VmRSS
GENERIC = ("worker", "idle-worker")  # a worker's role until it hosts one of the run's actors
SCRIPTS = (  # a part of one of the first arguments -> role
    ("gcs_server", "gcs"),
    ("raylet", "raylet"),
    ("dashboard/dashboard.py", "dashboard"),
    ("dashboard/agent.py", "dashboard-agent"),
    ("runtime_env/agent", "runtime-env-agent"),
    ("log_monitor.py", "log-monitor"),
    ("autoscaler/_private/monitor.py", "autoscaler-monitor"),
    ("ray_watchdog.py", "watchdog"),
)


def _stat(pid: int) -> tuple[int, int] | None:
    """(ppid, session id) of ``pid``, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = text[text.rindex(")") + 2 :].split()
    return int(rest[1]), int(rest[3])


def _memory(pid: int) -> dict[str, float] | None:
    """VmRSS and its parts (RssAnon, RssFile, RssShmem) of ``pid`` in MiB (None: gone, a zombie)."""
    fields = {"VmRSS:": "rss", "RssAnon:": "anon", "RssFile:": "file", "RssShmem:": "shmem"}
    out: dict[str, float] = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key = line.split(":", 1)[0] + ":"
            if key in fields:
                out[fields[key]] = int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return out if "rss" in out else None


def role_of(argv: list[str], is_driver: bool = False) -> str:
    """The report's name for a process with command line ``argv``."""
    if is_driver:
        return "driver"
    title = argv[0] if argv else ""
    for prefix, role in ROLES:
        if title.startswith(prefix):
            return role
    for part, role in SCRIPTS:
        if any(part in arg for arg in argv[:4]):
            return role
    return "other:" + (os.path.basename(title) or "?")


def _argv(pid: int) -> list[str] | None:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def run_processes(driver: int) -> set[int]:
    """The driver, its descendants, and every process in the driver's session (the soak starts
    the driver as a session leader, so its session id is its pid; Ray's processes inherit it and
    keep it when they are re-parented)."""
    children: dict[int, list[int]] = {}
    session: set[int] = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            st = _stat(int(entry))
            if st is not None:
                children.setdefault(st[0], []).append(int(entry))
                if st[1] == driver:
                    session.add(int(entry))
    found: set[int] = set()
    todo = [driver, *session]
    while todo:
        pid = todo.pop()
        if pid not in found:
            found.add(pid)
            todo.extend(children.get(pid, ()))
    found.discard(os.getpid())
    return found


def sample(driver: int) -> dict[int, tuple[str, dict[str, float], list[str]]]:
    """pid -> (role, memory in MiB, command line) of the run's processes now."""
    out: dict[int, tuple[str, dict[str, float], list[str]]] = {}
    for pid in run_processes(driver):
        argv = _argv(pid)
        mem = _memory(pid)
        if argv is not None and mem is not None and (argv or pid == driver):
            out[pid] = (role_of(argv, pid == driver), mem, argv)
    return out


def _generic(role: str) -> bool:
    return role in GENERIC or role.startswith("other:")


def growth(series: list[tuple[float, float]], warmup_s: float, total_s: float) -> dict[str, float] | None:
    """Median RSS just after warm-up, at the end, the relative growth between them and the slope
    after warm-up (MiB per hour, least squares).

    Both medians are taken over windows of the same width, 15% of the soak (at least a minute):
    a pixel actor's RSS swings by tens of MiB over a few minutes as the allocator takes and gives
    back chunk buffers, and a short window caught at a trough after warm-up and a crest at the end
    reads that swing as growth. A window longer than the swing takes its middle at both ends, so
    only a trend (a leak) moves the ratio."""
    width = max(60.0, 0.15 * total_s)
    after = [mb for t, mb in series if warmup_s <= t <= warmup_s + width]
    end = [mb for t, mb in series if t >= total_s - width]
    if not after or not end:
        return None
    base, last = statistics.median(after), statistics.median(end)
    out = {"after_warmup_mb": base, "end_mb": last, "growth": last / base - 1.0 if base > 0 else 0.0}
    tail = [(t, mb) for t, mb in series if t >= warmup_s]
    if len(tail) >= 3 and tail[-1][0] > tail[0][0]:
        out["mib_per_hour"] = (
            statistics.linear_regression([t for t, _ in tail], [mb for _, mb in tail])[0] * 3600
        )
    return out


def _steps_at(steps: list[tuple[float, int]], t: float) -> int | None:
    """The run's env steps at time ``t`` (the last metrics row read by then)."""
    before = [s for at, s in steps if at <= t]
    return before[-1] if before else None


def _last_metrics_row(path: Path) -> dict[str, str] | None:
    """The last complete row of the run's metrics.csv (env_steps, replay_size, ...)."""
    try:
        with path.open("rb") as fh:
            header = fh.readline().decode().strip().split(",")
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            lines = fh.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines[:-1] if lines and not lines[-1] else lines):
        cells = line.split(",")
        if len(cells) == len(header) and cells[0].isdigit():
            return dict(zip(header, cells))
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--obs", choices=["state", "pixels"], default="state")
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between samples")
    parser.add_argument("--warmup", type=float, default=0.25, help="fraction of the time that is warm-up")
    parser.add_argument("--max-growth", type=float, default=0.05)
    parser.add_argument(
        "--noise-mib",
        type=float,
        default=8.0,
        help="a process that grew by at most this many MiB passes whatever its share (default 8)",
    )
    parser.add_argument(
        "--replay-capacity", type=int, default=None,
        help="replay capacity in transitions (default 50,000 for state, 10,000 for pixels: full "
        "within the warm-up on 2 cores)",
    )  # fmt: skip
    parser.add_argument("--learning-starts", type=int, default=2000)
    parser.add_argument(
        "--out", default=None, help="JSON report (default benchmarks/results/soak-<obs>.json)"
    )
    parser.add_argument("--plot", default=None, help="PNG plot (default benchmarks/img/soak-<obs>.png)")
    parser.add_argument(
        "--train-arg", action="append", default=[], metavar="ARG",
        help="one more argument for apex-pong train (repeat it; e.g. --train-arg=--envs=4)",
    )  # fmt: skip
    parser.add_argument(
        "--replot",
        metavar="JSON",
        help="only draw an earlier report's plot (--plot; default img/<its name>.png)",
    )
    parser.add_argument(
        "--report-from", metavar="JSON",
        help="judge an earlier report's samples again with this --warmup and --max-growth (to --out)",
    )  # fmt: skip
    parser.add_argument(
        "--keep", action="store_true", help="keep the run's directory and Ray's logs (printed at the end)"
    )
    args = parser.parse_args(argv)
    here = Path(__file__).resolve().parent
    if args.replot:
        report = json.loads(Path(args.replot).read_text())
        _plot(report, Path(args.plot or here / "img" / (Path(args.replot).stem + ".png")))
        return 0
    if args.report_from:  # the same samples, judged with this --warmup and --max-growth
        report = json.loads(Path(args.report_from).read_text())
        report.update(
            warmup_s=args.warmup * float(report["minutes"]) * 60.0,
            max_growth=args.max_growth,
            noise_mib=args.noise_mib,
        )
        report["reanalysed_from"] = args.report_from
        report["command_reanalysis"] = " ".join(["python", "benchmarks/soak.py", *(argv or sys.argv[1:])])
        out = Path(args.out or args.report_from)
        return _finish(analyse(report), out, Path(args.plot or here / "img" / (out.stem + ".png")))
    if args.replay_capacity is None:
        args.replay_capacity = 50_000 if args.obs == "state" else 10_000
    out = Path(args.out or here / "results" / f"soak-{args.obs}.json")
    plot = Path(args.plot or here / "img" / f"soak-{args.obs}.png")
    total_s = args.minutes * 60.0
    work = Path(tempfile.mkdtemp(prefix="apex-soak-"))
    run_dir = work / "run"
    ray_dir = tempfile.mkdtemp(prefix="apex-soak-ray-", dir="/tmp")  # short: Ray's socket paths
    cmd = [
        sys.executable, "-m", "apex_pong.cli", "train", "--num-actors", "2", "--obs", args.obs,
        "--algo", "dqn", "--env-steps", str(10**12), "--replay-capacity", str(args.replay_capacity),
        "--learning-starts", str(args.learning_starts), "--eval-episodes", "0", "--eval-interval", "0",
        "--checkpoint-interval", "500000", "--metrics-port", "0", "--no-progress",
        "--run-dir", str(run_dir), *args.train_arg,
    ]  # fmt: skip
    env = {**os.environ, "APEX_PONG_RAY_TEMP_DIR": ray_dir}
    err_path = work / "train.err"
    with err_path.open("wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env, start_new_session=True)
    series: dict[int, list[tuple[float, float]]] = {}
    parts: dict[str, dict[int, list[tuple[float, float]]]] = {part: {} for part in PARTS}
    roles: dict[int, str] = {}
    titles: dict[int, str] = {}  # pid -> its command line when its role was last set
    totals: list[tuple[float, float]] = []
    steps: list[tuple[float, int]] = []
    replay_full_s: float | None = None
    t0 = time.monotonic()
    try:
        while (now := time.monotonic() - t0) < total_s:
            if proc.poll() is not None:
                print(err_path.read_text()[-3000:], file=sys.stderr)
                return 1
            seen = sample(proc.pid)
            for pid, (role, mem, args_) in seen.items():
                if pid in roles and _generic(role) and not _generic(roles[pid]):
                    role = roles[pid]  # an actor's worker keeps its role
                if pid not in roles or roles[pid] != role:
                    titles[pid] = " ".join(args_)[:160]
                roles[pid] = role
                series.setdefault(pid, []).append((now, mem["rss"]))
                for part in PARTS:
                    parts[part].setdefault(pid, []).append((now, mem.get(part, 0.0)))
            totals.append((now, sum(mem["rss"] for _, mem, _ in seen.values())))
            row = _last_metrics_row(run_dir / "metrics.csv")
            if row is not None:
                steps.append((now, int(row["env_steps"])))
                size = row.get("replay_size") or ""
                if replay_full_s is None and size.isdigit() and int(size) >= args.replay_capacity:
                    replay_full_s = now
            time.sleep(max(0.0, args.interval - (time.monotonic() - t0 - now)))
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(300)
            except subprocess.TimeoutExpired:
                proc.kill()
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    if args.keep:
        print(f"kept: {work} (the run), {ray_dir} (Ray's session and logs)", file=sys.stderr)
    else:
        shutil.rmtree(work, ignore_errors=True)
        shutil.rmtree(ray_dir, ignore_errors=True)
    processes = {}
    counts: dict[str, int] = {}
    for pid in sorted(series, key=lambda p: (roles[p], series[p][0][0], p)):
        role = roles[pid]
        counts[role] = counts.get(role, 0) + 1
        label = f"{role}-{counts[role] - 1}" if role in ("actor", *GENERIC) else role
        if label in processes:  # a restarted process
            label = f"{label}-pid{pid}"
        processes[label] = {
            "pid": pid, "command": titles.get(pid), "samples": series[pid],
            **{f"{part}_samples": parts[part][pid] for part in PARTS},
        }  # fmt: skip
    report = {
        "benchmark": "soak",
        "command": " ".join(["python", "benchmarks/soak.py", *(argv if argv is not None else sys.argv[1:])]),
        "obs": args.obs,
        "minutes": args.minutes,
        "interval_s": args.interval,
        "warmup_s": args.warmup * total_s,
        "max_growth": args.max_growth,
        "noise_mib": args.noise_mib,
        "replay_capacity": args.replay_capacity,
        "replay_full_s": replay_full_s,
        "env_steps": summary.get("env_steps"),
        "learner_updates": summary.get("learner_updates"),
        "replay_size": (summary.get("shards") or {}).get("0", {}).get("size"),
        "total": {"samples": totals},
        "processes": processes,
        "env_steps_samples": steps,
        "machine": {"cpus": os.cpu_count(), "loadavg_end": list(os.getloadavg())},
    }
    return _finish(analyse(report), out, plot)


def analyse(report: dict) -> dict:
    """(Re)compute the report's figures from its samples, its ``warmup_s`` and ``max_growth``:
    each process's and the total's growth and slope, the env steps at both ends, the verdict."""
    warmup_s, total_s = float(report["warmup_s"]), float(report["minutes"]) * 60.0
    for p in report["processes"].values():
        for key in ("after_warmup_mb", "end_mb", "growth", "mib_per_hour"):
            p.pop(key, None)
        p.update(growth(p["samples"], warmup_s, total_s) or {})
        for part in PARTS:  # where the resident memory is: anonymous, file-backed, shared
            p.pop(f"{part}_after_warmup_mb", None)
            p.pop(f"{part}_end_mb", None)
            g = growth(p[f"{part}_samples"], warmup_s, total_s) if p.get(f"{part}_samples") else None
            if g is not None:
                p[f"{part}_after_warmup_mb"], p[f"{part}_end_mb"] = g["after_warmup_mb"], g["end_mb"]
    totals = report["total"]["samples"]
    total = growth(totals, warmup_s, total_s) or {}
    steps = report.get("env_steps_samples") or []
    s_after, s_end = _steps_at(steps, warmup_s), _steps_at(steps, total_s)
    if total and s_after is not None and s_end is not None and s_end > s_after:
        mib = total["end_mb"] - total["after_warmup_mb"]
        total["mib_per_million_env_steps"] = mib / (s_end - s_after) * 1e6
    processes = report["processes"]
    noise, limit = float(report.get("noise_mib", 0.0)), float(report["max_growth"])
    over = [k for k, p in processes.items() if p.get("growth", 0.0) > limit]
    small = sorted(
        k for k in over if processes[k].get("end_mb", 0.0) - processes[k].get("after_warmup_mb", 0.0) <= noise
    )
    judged = [("total", total.get("growth", 0.0))] + [(k, p.get("growth", 0.0)) for k, p in processes.items()]
    worst_label, worst = max(judged, key=lambda kv: kv[1])
    failing = [k for k in over if k not in small] + (["total"] if total.get("growth", 0.0) > limit else [])
    report.update(
        env_steps_after_warmup=s_after,
        env_steps_at_end=s_end,
        worst_growth=worst,
        worst=worst_label,
        within_noise=small,
        failing=failing,
        passed=bool(processes) and bool(total) and not failing,
        total={**total, "samples": totals},
    )
    return report


def _finish(report: dict, out: Path, plot: Path) -> int:
    """Write the report and its plot, print the table and the verdict; 0 when it passed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    _plot(report, plot)
    print(f"{'process':20s} {'after warm-up':>14s} {'end':>12s} {'growth':>8s} {'MiB/h':>8s}")
    for label, p in [*report["processes"].items(), ("TOTAL", report["total"])]:
        before, after, g, slope = (
            p.get(k, float("nan")) for k in ("after_warmup_mb", "end_mb", "growth", "mib_per_hour")
        )
        print(f"{label:20s} {before:10.1f} MiB {after:8.1f} MiB {g * 100:+7.2f}% {slope:+8.1f}")
    full, warmup_s = report.get("replay_full_s"), report["warmup_s"]
    if full is None or full > warmup_s:
        print(f"warning: the replay was not full by the end of the warm-up ({full})", file=sys.stderr)
    verdict = "passed" if report["passed"] else "FAILED"
    worst, limit = report["worst_growth"], float(report["max_growth"])
    if report.get("within_noise"):
        print(f"over {limit:.0%} but within {report['noise_mib']:g} MiB: {', '.join(report['within_noise'])}")
    print(f"{verdict}: worst growth {worst * 100:+.2f}% ({report['worst']}; limit {limit:.0%}); {out}")
    return 0 if report["passed"] else 1


def _plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axt) = plt.subplots(1, 2, figsize=(12, 4.8), gridspec_kw={"width_ratios": [3, 2]})
    colors = plt.get_cmap("tab20").colors
    for i, (label, p) in enumerate(report["processes"].items()):
        t = [s[0] / 60 for s in p["samples"]]
        if max((s[1] for s in p["samples"]), default=0) >= 20:  # the watchdog and such: not drawn
            ax.plot(t, [s[1] for s in p["samples"]], label=label, lw=1, color=colors[i % len(colors)])
    # The total from the second minute on (Ray's start and the replay's filling are the ramp).
    tot = [s for s in report["total"]["samples"] if s[0] >= 60]
    axt.plot([s[0] / 60 for s in tot], [s[1] for s in tot], color="black", lw=1.2)
    for a in (ax, axt):
        a.axvline(report["warmup_s"] / 60, color="grey", ls="--", lw=1, label="end of warm-up")
        a.set_xlabel("minutes")
    ax.set_ylabel("resident memory (MiB)")
    axt.set_ylabel("total resident memory of the run (MiB, from minute 1)")
    g = report["total"].get("growth")
    axt.set_title("total" + (f": {g * 100:+.1f}% after warm-up" if g is not None else ""), fontsize=10)
    ax.set_title(
        f"soak: 2 actors + learner, {report['obs']}, replay {report['replay_capacity']:,}, "
        f"{report['minutes']:g} min", fontsize=10,
    )  # fmt: skip
    ax.legend(fontsize=7, ncol=3, loc="center")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
