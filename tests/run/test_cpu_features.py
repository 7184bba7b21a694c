"""bf16 detection from /proc/cpuinfo, and the run's warning for bf16 on a CPU without it."""

from __future__ import annotations

import platform

import pytest

from apex_pong.cli import main
from apex_pong.run import cpu_features
from apex_pong.run.cpu_features import cpu_flags, native_bf16

AVX2 = "processor\t: 0\nvendor_id\t: AuthenticAMD\nflags\t\t: fpu sse2 avx avx2 fma\nbugs\t\t: x\n"
AVX512 = "flags\t: fpu avx2 avx512f avx512dq avx512bw avx512vl\n"
AVX512_PARTIAL = "flags\t: fpu avx2 avx512f avx512dq\n"
AMX = "flags\t: fpu avx2 amx_bf16 amx_tile\n"
ARM_BF16 = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n"
ARM_OLD = "processor\t: 0\nFeatures\t: fp asimd crc32\n"


@pytest.mark.parametrize(
    ("text", "machine", "expected"),
    [
        (AVX2, "x86_64", False),
        (AVX512, "x86_64", True),
        (AVX512_PARTIAL, "x86_64", False),
        (AMX, "x86_64", True),
        (ARM_BF16, "aarch64", True),
        (ARM_OLD, "aarch64", False),
        (AVX2, "riscv64", None),
        ("processor\t: 0\n", "x86_64", None),
    ],
)
def test_native_bf16_reads_the_cpu_flags(text, machine, expected):
    assert native_bf16(text, machine) is expected


def test_flags_of_the_first_cpu():
    assert cpu_flags(AVX2) == frozenset({"fpu", "sse2", "avx", "avx2", "fma"})
    assert cpu_flags("") is None


def test_no_cpuinfo_is_unknown(monkeypatch, tmp_path):
    monkeypatch.setattr(cpu_features, "CPUINFO", tmp_path / "absent")
    assert cpu_flags() is None
    assert native_bf16() is None


def test_this_machine_agrees_with_torch():
    import torch

    ours = native_bf16()
    if ours is None:  # unknown only without /proc/cpuinfo's flags or off x86 and ARM
        known = (*cpu_features.X86_MACHINES, *cpu_features.ARM_MACHINES)
        assert cpu_flags() is None or platform.machine().lower() not in known
        return
    assert ours is bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


TINY = [
    "--env-steps", "300", "--envs", "2", "--points-to-win", "2", "--learning-starts", "64",
    "--batch-size", "16", "--replay-capacity", "1000", "--eval-episodes", "0", "--eval-interval", "0",
    "--metrics-port", "0", "--no-progress", "--samples-per-insert", "4", "--hidden", "16,16",
]  # fmt: skip


def _train(tmp_path, capsys, *flags):
    assert main(["train", "--run-dir", str(tmp_path / "run"), *TINY, *flags]) == 0
    return capsys.readouterr().err


@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_bf16_on_a_cpu_without_it_warns_once(tmp_path, capsys, monkeypatch, device):
    import torch

    if device == "auto" and torch.cuda.is_available():
        pytest.fail("this test expects no GPU: device=auto must resolve to the CPU here")
    monkeypatch.setattr(cpu_features, "native_bf16", lambda *a, **k: False)
    err = _train(tmp_path, capsys, "--precision", "bf16", "--device", device)
    lines = [ln for ln in err.splitlines() if "precision=bf16" in ln]
    assert len(lines) == 1, err
    assert lines[0].startswith("apex-pong: warning: ")
    assert "--precision fp32" in lines[0]


@pytest.mark.parametrize(("precision", "native"), [("fp32", False), ("bf16", True), ("bf16", None)])
def test_no_warning_where_bf16_is_fine_or_unknown(tmp_path, capsys, monkeypatch, precision, native):
    monkeypatch.setattr(cpu_features, "native_bf16", lambda *a, **k: native)
    err = _train(tmp_path, capsys, "--precision", precision, "--device", "cpu")
    assert "precision=bf16" not in err
