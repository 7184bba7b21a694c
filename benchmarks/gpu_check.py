#!/usr/bin/env python3
"""A short, prepared check of the learner on an NVIDIA GPU: one command, 9 minutes at most.

Run it on a machine with a GPU and a CUDA build of torch, from the repository's root:

    python3 benchmarks/gpu_check.py --out gpu-figures

Each step runs in a fresh process with a time limit of its own (9 minutes in all at most), and
every figure lands in one JSON file, ``OUT/gpu_check.json``, with each step's log beside it
(``OUT/STEP.log``): four files, nothing else (the run's own folder stays in a temporary folder).

1. ``machine``: the GPU's name, memory and compute capability; the torch, CUDA, Ray and Python
   versions; the CPU count.
2. ``learner``: the pixel learner's samples/s at ``--batch-sizes`` (512 by default) in fp32 and
   bf16, the bare PyTorch DQN step of the same network beside the library's update, interleaved
   in one process (``apex-pong bench learner --obs pixels --sweep``).
3. ``train``: a short Ape-X run on pixels with the learner on the GPU and its actors on the CPUs
   (``apex-pong train --algo noisy --obs pixels --num-actors N --device DEVICE``): env steps/s,
   learner updates/s, the learner's busy share, and where the learner trained (the summary's
   ``learner.device`` and ``learner.gpu_ids``).

``figures`` in the JSON file gathers the numbers to report. The script exits 0 when every step
ran (whatever its figures), 1 when a step failed or ran out of time (the others still run), 2 for
bad arguments.

A machine without some of the project's packages (a prepared image with torch but no Ray, say)
can take them as wheels: ``--site DIR`` unpacks every ``DIR/*.whl`` into a temporary folder and
puts it first on the steps' ``PYTHONPATH`` (nothing is installed). ``benchmarks/gpu_bundle.sh``
makes such a folder here for Python 3.12 on x86-64 Linux.

``--device cpu --quick`` runs the same three steps in about a minute on a CPU (tiny sizes: batch
8, a run of 1,000 env steps at one sample per insert): the tests run it that way.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

MACHINE_PROBE = r"""
import json, os, platform, sys
out = {"python": platform.python_version(), "cpus": os.cpu_count()}
try:
    import torch
    out["torch"] = torch.__version__
    out["cuda"] = torch.version.cuda
    out["cuda_available"] = torch.cuda.is_available()
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        out["gpu"] = p.name
        out["gpu_memory_gib"] = round(p.total_memory / 2**30, 1)
        out["capability"] = f"{p.major}.{p.minor}"
        out["bf16_supported"] = bool(torch.cuda.is_bf16_supported())
except Exception as exc:
    out["torch_error"] = f"{type(exc).__name__}: {exc}"
for name in ("ray", "gymnasium", "apex_pong"):
    try:
        module = __import__(name)
        out[name] = getattr(module, "__version__", "?")
    except Exception as exc:
        out[name + "_error"] = f"{type(exc).__name__}: {exc}"
print(json.dumps(out))
"""


def unpack_wheels(folder: Path, into: Path) -> list[str]:
    """Unpack every ``folder/*.whl`` into ``into`` (file modes kept: Ray's binaries must stay
    executable); returns the wheels' names. ``zipfile`` drops absolute paths and ``..``."""
    names = []
    for wheel in sorted(folder.glob("*.whl")):
        with zipfile.ZipFile(wheel) as archive:
            for info in archive.infolist():
                path = Path(archive.extract(info, into))
                mode = (info.external_attr >> 16) & 0o777
                if mode and not info.is_dir():
                    path.chmod(mode)
        names.append(wheel.name)
    return names


def _last_json(text: str) -> Any:
    """The JSON object a step printed (its last line that parses), or None."""
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return None


def run_step(
    name: str, cmd: list[str], timeout_s: float, env: dict[str, str], out: Path, cwd: str
) -> dict[str, Any]:
    """Run one step in ``cwd``; its stderr goes to ``out/NAME.log``, the JSON it printed is the
    step's ``result``."""
    t0 = time.perf_counter()
    shown = "a probe of the machine" if cmd[1] == "-c" else " ".join(cmd[1:])
    print(f"gpu_check: {name}: {shown}", file=sys.stderr, flush=True)
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=cwd, check=False
        )
        rc, stdout, stderr, timed_out = proc.returncode, proc.stdout, proc.stderr, False
    except subprocess.TimeoutExpired as exc:
        rc, timed_out = None, True
        stdout = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        stderr = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
    seconds = round(time.perf_counter() - t0, 1)
    (out / f"{name}.log").write_text(stderr)
    result = _last_json(stdout)
    step = {"rc": rc, "timed_out": timed_out, "seconds": seconds, "result": result}
    if rc != 0:
        step["stderr_tail"] = stderr[-2000:]
    state = "timed out" if timed_out else f"rc {rc}"
    print(f"gpu_check: {name}: {state} after {seconds} s", file=sys.stderr, flush=True)
    return step


def figures(steps: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The numbers to report, from the steps' own JSON."""
    out: dict[str, Any] = {}
    machine = steps.get("machine", {}).get("result") or {}
    out["gpu"] = machine.get("gpu")
    out["torch"] = machine.get("torch")
    sweep = steps.get("learner", {}).get("result") or {}
    out["learner_device"] = sweep.get("device")
    for size, row in (sweep.get("batches") or {}).items():
        out[f"batch_{size}"] = {
            key: row.get(key)
            for key in (
                "bare_fp32", "real_fp32", "bare_bf16", "real_bf16", "bf16_over_fp32_real",
                "bf16_over_fp32_bare", "real_over_bare_fp32", "real_over_bare_bf16",
            )
        }  # fmt: skip
    summary = steps.get("train", {}).get("result") or {}
    learner = summary.get("learner") or {}
    if summary:
        wall = summary.get("wall_time_s") or 0.0
        out["train"] = {
            "env_steps": summary.get("env_steps"),
            "learner_updates": summary.get("learner_updates"),
            "wall_time_s": wall,
            "env_steps_per_s": summary.get("env_steps_per_s"),
            "updates_per_s_of_wall": (summary.get("learner_updates") or 0) / wall if wall else None,
            "busy_fraction": learner.get("busy_fraction"),
            "busy_fraction_after_fill": learner.get("busy_fraction_after_fill"),
            "learner_trained_on": learner.get("device"),
            "gpu_ids": learner.get("gpu_ids"),
            "greedy_mean_reward": (summary.get("eval") or {}).get("mean_reward"),
            "error": summary.get("error"),
        }
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gpu_check.py", description=__doc__.split("\n\n")[0], allow_abbrev=False
    )
    parser.add_argument("--out", default="gpu-check", help="folder for the figures (made if missing)")
    parser.add_argument("--device", default="cuda", help="the learner's device: cuda, cuda:N or cpu")
    parser.add_argument("--site", default=None, help="a folder of wheels to unpack onto PYTHONPATH")
    parser.add_argument("--batch-sizes", default="512", help="pixel learner batch sizes (comma list)")
    parser.add_argument("--num-actors", type=int, default=2, help="actors of the Ape-X run (>= 1)")
    parser.add_argument("--env-steps", type=int, default=30_000, help="env steps of the Ape-X run (>= 1)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: the script's own test on a CPU")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.num_actors < 1:
        parser.error(f"--num-actors {args.num_actors} is out of range; allowed: >= 1")
    if args.env_steps < 1:
        parser.error(f"--env-steps {args.env_steps} is out of range; allowed: >= 1")
    if args.device != "cpu" and not args.device.startswith("cuda"):
        parser.error(f"--device {args.device!r} is invalid; allowed: cuda, cuda:N or cpu")
    try:
        sizes = [int(s) for s in args.batch_sizes.split(",") if s.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        parser.error(f"--batch-sizes {args.batch_sizes!r} is invalid; allowed: comma-separated ints >= 1")
    site = Path(args.site).resolve() if args.site else None
    if site is not None and not site.is_dir():
        parser.error(f"--site {args.site!r} is not a folder")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    paths = [str(REPO)]
    wheels: list[str] = []
    scratch = tempfile.mkdtemp(prefix="apexgpu-")  # short: Ray's socket paths must stay short
    if site is not None:
        unpacked = Path(scratch) / "site"
        wheels = unpack_wheels(site, unpacked)
        paths.insert(0, str(unpacked))
    env["PYTHONPATH"] = os.pathsep.join([*paths, *filter(None, [os.environ.get("PYTHONPATH")])])
    env["APEX_PONG_RAY_TEMP_DIR"] = str(Path(scratch) / "ray")
    py = sys.executable
    cli = [py, "-m", "apex_pong.cli"]
    if args.quick:
        sizes = [8]
        sweep = ["--seconds", "0.3", "--rounds", "1"]
        train = [
            "--env-steps", str(min(args.env_steps, 1000)), "--learning-starts", "250", "--batch-size", "16",
            "--replay-capacity", "2000", "--points-to-win", "2", "--envs", "4",
            # One sample per insert: some 750 pixel updates at 16 took about 2 of this mode's 3
            # minutes on a loaded 2-core CPU; at 1 the learner still trains (~50 updates).
            "--samples-per-insert", "1",
        ]  # fmt: skip
    else:
        sweep = ["--seconds", "3", "--rounds", "3"]
        train = ["--env-steps", str(args.env_steps)]

    limits = {"machine": 60, "learner": 200, "train": 280}  # seconds: 9 minutes in all at most
    steps: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    steps["machine"] = run_step("machine", [py, "-c", MACHINE_PROBE], limits["machine"], env, out, scratch)
    steps["learner"] = run_step(
        "learner",
        [*cli, "bench", "learner", "--obs", "pixels", "--sweep", "--batch-sizes", ",".join(map(str, sizes)),
         "--device", args.device, *sweep, "--json"],
        limits["learner"], env, out, scratch,
    )  # fmt: skip
    steps["train"] = run_step(
        "train",
        [*cli, "train", "--algo", "noisy", "--obs", "pixels", "--num-actors", str(args.num_actors),
         "--device", args.device, *train, "--eval-episodes", "1", "--eval-interval", "0",
         "--checkpoint-interval", "1000000", "--metrics-port", "0", "--no-progress",
         "--run-dir", str(Path(scratch) / "run"), "--json"],
        limits["train"], env, out, scratch,
    )  # fmt: skip
    report = {
        "check": "gpu",
        "device": args.device,
        "quick": bool(args.quick),
        "wheels": wheels,
        "seconds": round(time.perf_counter() - t0, 1),
        "figures": figures(steps),
        "steps": steps,
    }
    (out / "gpu_check.json").write_text(json.dumps(report, indent=1))
    shutil.rmtree(scratch, ignore_errors=True)
    print(json.dumps(report["figures"], indent=1))
    return 0 if all(s["rc"] == 0 for s in steps.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
