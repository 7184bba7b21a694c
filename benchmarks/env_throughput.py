"""Environment throughput benchmark: refractive Pong vs ALE Pong, same run.

    python benchmarks/env_throughput.py [--seconds 2] [--no-ale] [--json]

A thin wrapper around ``apex_pong.bench.env_bench.main`` (also ``apex-pong bench env --json``).
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from apex_pong.bench.env_bench import main
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from apex_pong.bench.env_bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
