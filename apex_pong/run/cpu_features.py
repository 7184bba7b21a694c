"""Whether this machine's CPU runs bf16 arithmetic in hardware, without importing torch.

``--precision bf16`` on the CPU goes through oneDNN, which has bf16 kernels only for CPUs with
AVX-512 (the ``avx512_core`` set: F, BW, VL, DQ; ``avx512_bf16`` and AMX make them faster) on
x86-64, and with the ``bf16`` extension on AArch64. Elsewhere PyTorch converts every bf16 tensor
to fp32 and back around each operation: on the 2-core AVX2 VM of ``benchmarks/README.md`` the
pixel learner's update at batch 64 ran at 0.12x its fp32 speed. :func:`native_bf16` tells the
run's checks (``apex_pong.api.check_precision``) when to warn.

It reads ``/proc/cpuinfo`` (Linux); elsewhere it answers None (unknown) and nobody is warned.
It agrees with ``torch.ops.mkldnn._is_mkldnn_bf16_supported()`` on the machines it was checked on
(``tests/test_cpu_features.py``), without that call's 1-3 s torch import in front of a run.
"""

from __future__ import annotations

import platform
from pathlib import Path

__all__ = ["cpu_flags", "native_bf16"]

CPUINFO = Path("/proc/cpuinfo")

# oneDNN's bf16 kernels on x86-64 need at least the avx512_core set (its ``mayiuse(avx512_core)``).
X86_AVX512_CORE = frozenset({"avx512f", "avx512bw", "avx512vl", "avx512dq"})
X86_BF16 = frozenset({"avx512_bf16", "amx_bf16"})
# platform.machine() names of the architectures whose flags are read.
X86_MACHINES = ("x86_64", "amd64", "i686", "i386")
ARM_MACHINES = ("aarch64", "arm64")


def cpu_flags(text: str | None = None) -> frozenset[str] | None:
    """The feature flags of the first CPU in ``/proc/cpuinfo`` (x86 ``flags``, ARM ``Features``),
    or of ``text`` in that format; None when there is no such file or line."""
    if text is None:
        try:
            text = CPUINFO.read_text(errors="replace")
        except OSError:
            return None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip().lower() in ("flags", "features"):
            return frozenset(value.split())
    return None


def native_bf16(text: str | None = None, machine: str | None = None) -> bool | None:
    """True when the CPU has bf16 kernels in oneDNN (see the module doc), False when it has not,
    None when this cannot be told (no ``/proc/cpuinfo``, another architecture).

    ``text`` and ``machine`` (``platform.machine()``) stand in for this machine's, for tests."""
    flags = cpu_flags(text)
    if flags is None:
        return None
    arch = (machine if machine is not None else platform.machine()).lower()
    if arch in X86_MACHINES:
        return bool(flags & X86_BF16) or flags >= X86_AVX512_CORE
    if arch in ARM_MACHINES:
        return "bf16" in flags
    return None
