#!/usr/bin/env python3
"""Wheels for ``benchmarks/gpu_check.py`` on a GPU machine that has torch but not the rest.

A prepared GPU image often holds Python, a CUDA build of torch, numpy and the common libraries,
and nothing can be installed there from the network. This downloads here, with pip, the wheels
of what apex-pong needs beyond such an image (Ray, gymnasium, tensorboardX, tomli-w, redis and
their small dependencies) into one folder, at the versions installed here, for the target's
Python and platform (default: CPython 3.12 on x86-64 Linux):

    python3 benchmarks/gpu_bundle.py --dest .gpu
    # there, from the repository's root:
    python3 benchmarks/gpu_check.py --site .gpu --out gpu-figures

Ray's wheel (about 81 MB) is rewritten without the parts a Python Ape-X run never loads: its
Java workers' jars (32 MB) and the libraries RLlib, Ray Data, Serve, Train, Tune and LLM, which
leaves about 43 MB. ``gpu_check.py --site`` unpacks the wheels onto ``PYTHONPATH``; nothing is
installed with pip there, so the wheels' records are not checked against what was taken out.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import zipfile
from importlib import metadata
from pathlib import Path

# What apex-pong imports that a torch image may lack, and what those need beyond such an image.
PACKAGES = (
    "ray", "gymnasium", "farama-notifications", "tensorboardX", "tomli-w", "redis",
    "jsonschema", "jsonschema-specifications", "referencing", "rpds-py",
)  # fmt: skip
# Parts of Ray's wheel that `import ray`, a local Ray and its Python workers never load.
RAY_UNUSED = ("ray/jars/", "ray/rllib/", "ray/data/", "ray/serve/", "ray/train/", "ray/tune/", "ray/llm/")
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64", "manylinux1_x86_64")


def strip_wheel(wheel: Path, drop: tuple[str, ...] = RAY_UNUSED) -> tuple[int, int]:
    """Rewrite ``wheel`` without the members under ``drop`` (their modes kept for the rest);
    returns (bytes before, bytes after). Written to a temporary file, then renamed."""
    before = wheel.stat().st_size
    tmp = wheel.with_name(wheel.name + ".part")
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if info.filename.startswith(drop):
                continue
            dst.writestr(info, src.read(info), compress_type=zipfile.ZIP_DEFLATED)
    tmp.replace(wheel)
    return before, wheel.stat().st_size


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gpu_bundle.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--dest", default=".gpu", help="folder for the wheels (made if missing)")
    parser.add_argument("--python-version", default="3.12", help="the GPU machine's Python, e.g. 3.12")
    args = parser.parse_args(argv)
    dest = Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    pins = []
    for name in PACKAGES:
        try:
            pins.append(f"{name}=={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            print(f"gpu_bundle: {name} is not installed here; install apex-pong first", file=sys.stderr)
            return 2
    cmd = [
        sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
        "--python-version", args.python_version, "--implementation", "cp",
        *[arg for p in PLATFORMS for arg in ("--platform", p)], "-d", str(dest), *pins,
    ]  # fmt: skip
    if subprocess.run(cmd, check=False).returncode != 0:
        print("gpu_bundle: pip could not download the wheels above", file=sys.stderr)
        return 1
    for wheel in dest.glob("ray-*.whl"):
        before, after = strip_wheel(wheel)
        print(f"gpu_bundle: {wheel.name}: {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB", file=sys.stderr)
    wheels = list(dest.glob("*.whl"))
    total = sum(w.stat().st_size for w in wheels)
    print(f"gpu_bundle: {len(wheels)} wheels, {total / 1e6:.1f} MB in {dest}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
