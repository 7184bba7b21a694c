"""A run's greedy policy as one ONNX or TorchScript file, plus its contract (``apex-pong export``).

The exported graph is the plain network of :func:`apex_pong.policy.greedy.greedy_network` (noisy
layers on their mean weights) followed by the argmax: input ``obs`` (a batch, any size), outputs
``action`` (int64, ``[batch]``) and ``q_values`` (float32, ``[batch, 3]``). A recurrent (r2d2)
policy also takes its LSTM state, inputs ``h`` and ``c`` (float32 ``[batch, H]``, zeros at a
game's start), and returns the next one, ``h_next`` and ``c_next``. Beside ``FILE`` goes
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
import inspect
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import torch

from apex_pong.policy.contract import FORMATS
from apex_pong.run.outputs import atomic_output, check_writable_output

__all__ = ["GreedyModule", "RecurrentGreedyModule", "export_policy", "export_policy_module", "policy_module"]


class GreedyModule(torch.nn.Module):
    """``obs -> (action, q_values)``: the greedy policy as one module (what is exported)."""

    def __init__(self, network: torch.nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.network(obs)
        return q.argmax(dim=1), q


class RecurrentGreedyModule(torch.nn.Module):
    """``(obs, h, c) -> (action, q_values, h_next, c_next)``: a recurrent (r2d2) greedy policy's
    step as one module; the caller feeds zeros at a game's start and each step's state back."""

    def __init__(self, network: torch.nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(
        self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        # RecurrentQNetwork.step's layers, without its shape checks and reshapes by Python ints
        # (a trace would fix the batch size): one step of torso, LSTM and head.
        net = self.network
        x = net.scale(obs)
        feats = net.torso(net.encoder(x) if net.pixels else x)
        out, (h_next, c_next) = net.lstm(feats.unsqueeze(0), (h.unsqueeze(0), c.unsqueeze(0)))
        q = net.head(out.squeeze(0))
        return q.argmax(dim=1), q, h_next.squeeze(0), c_next.squeeze(0)


def policy_module(policy: Any) -> torch.nn.Module:
    """The exported module of ``policy``'s network: :class:`GreedyModule`, or
    :class:`RecurrentGreedyModule` for a recurrent policy (eval mode, no autograd)."""
    cls = RecurrentGreedyModule if policy.recurrent else GreedyModule
    module = cls(policy.network).eval()
    module.requires_grad_(False)  # an inference graph: outputs need no autograd history
    return module


def _example(policy: Any, batch: int = 2) -> tuple[torch.Tensor, ...]:
    dtype = torch.uint8 if policy.obs_type == "pixels" else torch.float32
    obs = torch.zeros((batch, *policy.obs_shape), dtype=dtype)
    if not getattr(policy, "recurrent", False):
        return (obs,)
    state = torch.zeros((batch, policy.state_size))
    return obs, state, state.clone()


def _names(example: tuple[torch.Tensor, ...]) -> tuple[list[str], list[str]]:
    if len(example) == 1:
        return ["obs"], ["action", "q_values"]
    return ["obs", "h", "c"], ["action", "q_values", "h_next", "c_next"]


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


def _write_onnx(module: torch.nn.Module, example: tuple[torch.Tensor, ...], path: Path) -> None:
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError:
        raise ValueError(
            "--format onnx needs the onnx and onnxscript packages; allowed: pip install 'apex-pong[export]'"
            ", or --format torchscript"
        ) from None
    batch = torch.export.Dim("batch", min=1)
    inputs, outputs = _names(example)
    params = list(inspect.signature(module.forward).parameters)
    with _quiet_exporter():
        program = torch.onnx.export(
            module,
            example,
            input_names=inputs,
            output_names=outputs,
            dynamic_shapes={name: {0: batch} for name in params},
            dynamo=True,
            external_data=False,
            verbose=False,
        )
        program.save(str(path), external_data=False)


def _write_torchscript(module: torch.nn.Module, example: tuple[torch.Tensor, ...], path: Path) -> None:
    with _quiet_exporter():
        traced = torch.jit.trace(module, example, check_inputs=[tuple(x[:1] for x in example)])
    traced.save(str(path))


def export_policy_module(
    module: torch.nn.Module, policy: Any, out: Path, fmt: str, force: bool = True
) -> None:
    """Write ``module`` (:func:`policy_module` of ``policy``) as ``fmt`` to ``out``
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
    module = policy_module(policy)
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
