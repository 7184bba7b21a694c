"""A run's greedy policy as one ONNX or TorchScript file, plus its contract (``apex-pong export``).

The exported graph is the plain network of :func:`apex_pong.policy.greedy.greedy_network` (noisy
layers on their mean weights) followed by the argmax: input ``obs`` (a batch, any size), outputs
``action`` (int64, ``[batch]``) and ``q_values`` (float32, ``[batch, 3]``). Beside ``FILE`` goes
``FILE.json``: the observation contract (:mod:`apex_pong.policy.contract`: obs type, shape,
dtype, scaling, frame stack, action meanings, the agent's paddle) and the export's provenance.
Both files are written to temporary files and renamed; an existing ``FILE`` or ``FILE.json``
needs ``force``.

ONNX goes through ``torch.onnx.export(..., dynamo=True)`` (needs the ``onnx`` and ``onnxscript``
packages: ``pip install "apex-pong[export]"``); run it with onnxruntime. TorchScript is a
``torch.jit.trace`` of the same module, loaded with ``torch.jit.load``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import torch

from apex_pong.policy.contract import FORMATS
from apex_pong.run.outputs import atomic_output, check_writable_output

__all__ = ["GreedyModule", "export_policy", "export_policy_module"]


class GreedyModule(torch.nn.Module):
    """``obs -> (action, q_values)``: the greedy policy as one module (what is exported)."""

    def __init__(self, network: torch.nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.network(obs)
        return q.argmax(dim=1), q


def _example(policy: Any, batch: int = 2) -> torch.Tensor:
    dtype = torch.uint8 if policy.obs_type == "pixels" else torch.float32
    return torch.zeros((batch, *policy.obs_shape), dtype=dtype)


@contextlib.contextmanager
def _quiet_exporter():
    """The exporters' advice and progress lines are not for this command's users."""
    names = ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")
    loggers = [logging.getLogger(name) for name in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _write_onnx(module: GreedyModule, example: torch.Tensor, path: Path) -> None:
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError:
        raise ValueError(
            "--format onnx needs the onnx and onnxscript packages; allowed: pip install 'apex-pong[export]'"
            ", or --format torchscript"
        ) from None
    batch = torch.export.Dim("batch", min=1)
    with _quiet_exporter():
        program = torch.onnx.export(
            module,
            (example,),
            input_names=["obs"],
            output_names=["action", "q_values"],
            dynamic_shapes={"obs": {0: batch}},
            dynamo=True,
            external_data=False,
            verbose=False,
        )
        program.save(str(path), external_data=False)


def _write_torchscript(module: GreedyModule, example: torch.Tensor, path: Path) -> None:
    with _quiet_exporter():
        traced = torch.jit.trace(module, (example,), check_inputs=[(example[:1],)])
    traced.save(str(path))


def export_policy_module(module: GreedyModule, policy: Any, out: Path, fmt: str, force: bool = True) -> None:
    """Write ``module`` (a :class:`GreedyModule` of ``policy``'s network) as ``fmt`` to ``out``
    through a temporary file and a rename (``force=False``: a file that appeared at ``out``
    meanwhile is kept, ValueError)."""
    with atomic_output(out, force, "--out") as tmp, torch.no_grad():
        if fmt == "onnx":
            _write_onnx(module, _example(policy), tmp)
        else:
            _write_torchscript(module, _example(policy), tmp)


def export_policy(checkpoint: str | Path, out: str | Path, fmt: str, force: bool = False) -> dict[str, Any]:
    """Write the greedy policy of ``checkpoint`` to ``out`` (and its contract to ``out.json``).

    Returns the contract. Bad input (format, a missing or foreign checkpoint, an existing ``out``
    without ``force``, a missing output folder) raises ValueError before anything is written.
    """
    from apex_pong.config.constants import package_version
    from apex_pong.policy.greedy import load_policy

    if fmt not in FORMATS:
        raise ValueError(f"format={fmt!r} is not allowed; allowed: {', '.join(FORMATS)}")
    out = Path(out)
    contract_path = out.with_name(out.name + ".json")
    if not out.parent.is_dir():
        raise ValueError(f"--out={str(out)!r}: folder {str(out.parent)!r} does not exist")
    # Both files, before the checkpoint is read: an existing one is kept without --force.
    check_writable_output(out, force, "--out")
    check_writable_output(contract_path, force, "--out", what="its contract")
    policy = load_policy(checkpoint, device="cpu")
    module = GreedyModule(policy.network).eval()
    module.requires_grad_(False)  # an inference graph: outputs need no autograd history
    contract = {
        **policy.contract,
        "format": fmt,
        "file": out.name,
        "exported_from": str(checkpoint),
        "apex_pong_version": package_version(),
        "torch_version": torch.__version__,
    }
    export_policy_module(module, policy, out, fmt, force=force)
    with atomic_output(contract_path, force, "--out") as tmp:
        tmp.write_text(json.dumps(contract, indent=2, sort_keys=True) + "\n")
    return contract
