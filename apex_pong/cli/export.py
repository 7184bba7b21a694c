"""`apex-pong export`: a run's greedy policy as one ONNX or TorchScript file, with its contract
(:func:`apex_pong.policy.export.export_policy`).

Building the command line (``apex-pong --help``, a bad argument's one-line error) imports no
torch: the exporter, and with it torch, is imported when the command runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from apex_pong.cli.common import CliError, add_command
from apex_pong.policy.contract import FORMATS

EXAMPLES = """examples:
  apex-pong export --checkpoint runs/mine --format onnx --out policy.onnx
  apex-pong export --checkpoint runs/mine/checkpoint.pt --format torchscript --out policy.pt
  python -c "import onnxruntime as ort, numpy as np; s = ort.InferenceSession('policy.onnx'); \\
      print(s.run(['action'], {'obs': np.zeros((1, 6), np.float32)}))\""""


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = add_command(
        subparsers,
        "export",
        run,
        help="write a run's greedy policy as ONNX or TorchScript, with its observation contract",
        description="Write the greedy policy of a checkpoint (noisy nets on their mean weights) as one "
        "file, and FILE.json with the observation contract.",
        epilog=EXAMPLES,
    )
    p.add_argument("--checkpoint", required=True, metavar="RUN", help="a run directory or its checkpoint.pt")
    p.add_argument("--format", required=True, choices=FORMATS, help="file format")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to write (FILE.json beside it)")
    p.add_argument("--force", action="store_true", help="replace FILE and FILE.json if they exist")
    p.add_argument("--json", action="store_true", help="print the contract as JSON (default: a short text)")
    return p


def run(args: argparse.Namespace) -> int:
    from apex_pong.policy.export import export_policy

    try:
        contract = export_policy(args.checkpoint, args.out, args.format, force=args.force)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps(contract, sort_keys=True))
    else:
        size = Path(args.out).stat().st_size
        print(
            f"apex-pong: wrote {args.out} ({args.format}, {size / 1024:.0f} KiB; {contract['obs_type']} "
            f"observations {contract['input_shape']} {contract['dtype']}) and {args.out}.json (its contract)"
        )
    return 0
