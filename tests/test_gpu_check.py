"""The prepared GPU check (``benchmarks/gpu_check.py``) and its wheel bundle (``gpu_bundle.py``).

No GPU here: the check runs end to end on the CPU in its quick mode (the same three steps, tiny
sizes), and the wheel handling is checked on small wheels made by the tests.
"""

from __future__ import annotations

import importlib.util
import json
import os
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _wheel(path: Path, members: dict[str, tuple[str, int]]) -> Path:
    """A zip like a wheel: member name -> (text, unix mode)."""
    with zipfile.ZipFile(path, "w") as z:
        for name, (text, mode) in members.items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (stat.S_IFREG | mode) << 16
            z.writestr(info, text)
    return path


def test_wheels_unpack_onto_the_path_with_their_modes(tmp_path):
    check = _load("gpu_check")
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    _wheel(
        wheels / "fakepkg-1.0-py3-none-any.whl",
        {
            "fakepkg/__init__.py": ("VALUE = 42\n", 0o644),
            "fakepkg/bin/server": ("#!/bin/sh\necho served\n", 0o755),
            "../escape.py": ("X = 1\n", 0o644),  # zipfile drops the '..': it stays inside
        },
    )
    site = tmp_path / "site"
    assert check.unpack_wheels(wheels, site) == ["fakepkg-1.0-py3-none-any.whl"]
    assert os.access(site / "fakepkg" / "bin" / "server", os.X_OK)
    assert not os.access(site / "fakepkg" / "__init__.py", os.X_OK)
    assert not (tmp_path / "escape.py").exists() and (site / "escape.py").exists()
    out = subprocess.run(
        [sys.executable, "-c", "import fakepkg; print(fakepkg.VALUE)"],
        env={**os.environ, "PYTHONPATH": str(site)}, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout.strip() == "42"
    served = subprocess.run([str(site / "fakepkg" / "bin" / "server")], capture_output=True, text=True)
    assert served.stdout == "served\n"


def test_the_ray_wheel_loses_only_the_parts_a_python_run_never_loads(tmp_path):
    bundle = _load("gpu_bundle")
    wheel = _wheel(
        tmp_path / "ray-9.9-cp312-cp312-manylinux2014_x86_64.whl",
        {
            "ray/__init__.py": ("", 0o644),
            "ray/core/src/ray/raylet/raylet": ("binary" * 1000, 0o755),
            "ray/jars/ray_dist.jar": ("x" * 50_000, 0o644),
            "ray/rllib/__init__.py": ("", 0o644),
            "ray/tune/__init__.py": ("", 0o644),
            "ray/util/__init__.py": ("", 0o644),
            "ray-9.9.dist-info/RECORD": ("", 0o644),
        },
    )
    before, after = bundle.strip_wheel(wheel)
    assert after < before
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        raylet = z.getinfo("ray/core/src/ray/raylet/raylet")
        assert (raylet.external_attr >> 16) & 0o777 == 0o755
    kept = {"ray/__init__.py", "ray/core/src/ray/raylet/raylet", "ray/util/__init__.py"}
    assert names == {*kept, "ray-9.9.dist-info/RECORD"}
    assert not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--num-actors", "0"], "--num-actors 0 is out of range"),
        (["--env-steps", "0"], "--env-steps 0 is out of range"),
        (["--device", "tpu"], "--device 'tpu' is invalid"),
        (["--batch-sizes", "a,b"], "--batch-sizes 'a,b' is invalid"),
        (["--site", "/nonexistent/wheels"], "is not a folder"),
    ],
)
def test_bad_arguments_get_one_line_and_exit_2(tmp_path, args, message):
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), "--out", str(tmp_path / "o"), *args],
        capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 2
    assert message in proc.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
@pytest.mark.integration
def test_the_check_runs_its_three_steps_and_reports_their_figures(tmp_path):
    """The quick mode on the CPU: the machine probe, the pixel learner in fp32 and bf16 (bare
    and real) and a two-actor Ape-X pixel run, each a real process; one JSON file and the logs."""
    out = tmp_path / "figures"
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), "--device", "cpu", "--quick",
         "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = sorted(p.name for p in out.iterdir())
    assert files == ["gpu_check.json", "learner.log", "machine.log", "train.log"]
    report = json.loads((out / "gpu_check.json").read_text())
    assert json.loads(proc.stdout) == report["figures"]
    machine = report["steps"]["machine"]["result"]
    import ray
    import torch

    assert machine["torch"] == torch.__version__ and machine["ray"] == ray.__version__
    assert machine["cuda_available"] is False and "gpu" not in machine
    figures = report["figures"]
    assert figures["learner_device"] == "cpu"
    row = figures["batch_8"]
    for key in ("bare_fp32", "real_fp32", "bare_bf16", "real_bf16"):
        assert row[key] > 0, key
    assert row["bf16_over_fp32_real"] == pytest.approx(row["real_bf16"] / row["real_fp32"], rel=0.02)
    train = figures["train"]
    assert train["env_steps"] == 1000 and train["learner_updates"] > 0 and train["error"] is None
    assert train["learner_trained_on"] == "cpu" and train["gpu_ids"] == []
    assert 0 < train["busy_fraction"] <= 1
    assert report["steps"]["train"]["result"]["num_actors"] == 2
