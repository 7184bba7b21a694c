"""The `apex-pong export` command's arguments and its entry point, apart from :mod:`apex_pong.policy.export`.

Building the command line (``apex-pong --help``, a bad argument's one-line error) must not import
torch; :func:`run` imports the exporter, and with it torch, when the command runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from apex_pong.policy.contract import FORMATS

__all__ = ["EXAMPLES", "add_parser", "run"]

EXAMPLES = """examples:
  apex-pong export --checkpoint runs/mine --format onnx --out policy.onnx
  apex-pong export --checkpoint runs/mine/checkpoint.pt --format torchscript --out policy.pt
  python -c "import onnxruntime as ort, numpy as np; s = ort.InferenceSession('policy.onnx'); \\
      print(s.run(['action'], {'obs': np.zeros((1, 6), np.float32)}))\""""


def add_parser(subparsers: Any, formatter_class: Any = None) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "export",
        help="write a run's greedy policy as ONNX or TorchScript, with its observation contract",
        description="Write the greedy policy of a checkpoint (noisy nets on their mean weights) as one "
        "file, and FILE.json with the observation contract.",
        epilog=EXAMPLES,
        **({"formatter_class": formatter_class} if formatter_class else {}),
    )
    parser.add_argument(
        "--checkpoint", required=True, metavar="RUN", help="a run directory or its checkpoint.pt"
    )
    parser.add_argument("--format", required=True, choices=FORMATS, help="file format")
    parser.add_argument(
        "--out", required=True, metavar="FILE", help="the file to write (FILE.json beside it)"
    )
    parser.add_argument("--force", action="store_true", help="replace FILE and FILE.json if they exist")
    parser.add_argument("--json", action="store_true", help="print the contract as JSON")
    return parser


def run(args: argparse.Namespace) -> int:
    """The command; ValueError is the caller's one-line error (exit 2)."""
    from apex_pong.policy.export import export_policy

    contract = export_policy(args.checkpoint, args.out, args.format, force=args.force)
    if args.json:
        print(json.dumps(contract, sort_keys=True))
    else:
        size = Path(args.out).stat().st_size
        print(
            f"apex-pong: wrote {args.out} ({args.format}, {size / 1024:.0f} KiB; {contract['obs_type']} "
            f"observations {contract['input_shape']} {contract['dtype']}) and {args.out}.json (its contract)"
        )
    return 0
