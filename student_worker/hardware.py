"""What this machine computes natively: the CPU model, its bf16 matrix units, a CUDA device.

bfloat16 pays only where the hardware has bf16 matrix units: Intel AMX (``amx_bf16``) or
AVX512-BF16 (``avx512_bf16``) on the CPU, tensor cores on a GPU. Elsewhere PyTorch
emulates bf16 products through fp32 conversions, and a SAC step is 2-3x *slower* than in
fp32 (measured on an AVX-512 machine without bf16: 56 ms against 27 ms). Benchmarks print
:func:`describe` beside every result because the machines we measure on differ, and code
that picks a precision asks :func:`bf16_is_native`.

Reads ``/proc/cpuinfo`` (Linux); elsewhere the CPU model comes from :mod:`platform` and no
bf16 unit is assumed. No side effects; torch is imported only to look at a CUDA device.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

__all__ = [
    "BF16_CPU_FLAGS",
    "bf16_is_native",
    "cpu_flags",
    "cpu_model",
    "describe",
    "other_cpu_notice",
]

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
"""``/proc/cpuinfo`` flags of CPU units that multiply bf16 matrices natively."""

_CPUINFO = Path("/proc/cpuinfo")


def _cpuinfo_field(name: str) -> str:
    try:
        text = _CPUINFO.read_text()
    except OSError:
        return ""
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == name:
            return value.strip()
    return ""


@functools.cache
def cpu_model() -> str:
    """The CPU's model name, e.g. ``"Intel(R) Xeon(R) Platinum 8488C"``."""
    return _cpuinfo_field("model name") or platform.processor() or platform.machine()


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (``avx2``, ``avx512f``, ``amx_bf16``...); empty off Linux."""
    return frozenset(_cpuinfo_field("flags").split())


def bf16_is_native(device: str = "cpu") -> bool:
    """Whether bf16 matrix products run on native units of ``device``.

    ``"cpu"``: AMX-BF16 or AVX512-BF16 is present. ``"cuda..."``: the device supports
    bf16 (compute capability 8.0 or later: tensor cores with bf16).
    """
    if device.startswith("cuda"):
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return any(flag in cpu_flags() for flag in BF16_CPU_FLAGS)


def describe(device: str = "cpu") -> str:
    """One line for benchmark output: the model, its vector/matrix features, bf16 or not."""
    if device.startswith("cuda"):
        import torch

        name = torch.cuda.get_device_name(device) if torch.cuda.is_available() else "no CUDA"
        native = "native bf16" if bf16_is_native(device) else "no native bf16"
        return f"{name} ({native})"
    shown = [f for f in ("avx2", "avx512f", *BF16_CPU_FLAGS, "amx_tile") if f in cpu_flags()]
    native = "native bf16" if bf16_is_native("cpu") else "no native bf16"
    return f"{cpu_model()} ({', '.join(shown) or 'no AVX flags'}; {native})"


def other_cpu_notice(recorded: object, current: str) -> str:
    """What a resume on another kind of CPU means, or ``""`` on the same kind.

    ``recorded`` is the :func:`describe` line a run folder kept from its last attempt
    (``worker.json``). Resumed on the same kind of machine a run continues bit for bit;
    on another its floating-point sums differ in the last bits (BLAS and SIMD kernels, and
    bf16 where one CPU has native units and the other not), so it continues correctly but
    not bit for bit (docs/durability.md, "Across CPUs").
    """
    if not isinstance(recorded, str) or not recorded or recorded == current:
        return ""
    return (
        f"resuming a run last run on another kind of CPU ({recorded}; now {current}): it "
        "continues correctly (nothing lost, nothing counted twice) but not bit for bit, "
        "so its results can differ from an uninterrupted run's"
    )
