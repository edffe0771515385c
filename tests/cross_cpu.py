"""Other CPUs' arithmetic on this machine, for the tests of what holds across CPUs.

Floating-point results depend on the CPU in their last bits: OpenBLAS picks its kernels
for the CPU it starts on (matrix products, Cholesky factors), and numpy dispatches its own
loops (``exp``, ``log``, sums) to the widest SIMD the CPU has. A fixture written on one
machine, or a store moved to another node, meets other last bits. Two switches reproduce
that on one machine, in a subprocess (they are read once, at start-up):

- ``OPENBLAS_CORETYPE`` forces another CPU family's BLAS kernels: ``Haswell`` (AVX2 and
  FMA) runs on every CPU the project has met; ``Prescott`` (SSE3) on any x86-64;
- ``NPY_DISABLE_CPU_FEATURES`` turns numpy's dispatched SIMD targets off, down to its
  baseline.

``other_cpus()`` names the settings this machine can run; each differs from the machine's
own arithmetic (an AVX-512 machine runs SkylakeX kernels by default, an AVX2 one Haswell:
Prescott differs from both). The project's promise across CPUs (docs/durability.md,
"Across CPUs") is tested under each.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

from student_worker.hardware import cpu_flags

__all__ = ["REPO", "other_cpus", "run_python"]

REPO = Path(__file__).resolve().parent.parent


def _numpy_dispatch_targets() -> str:
    from numpy._core import _multiarray_umath

    return " ".join(_multiarray_umath.__cpu_dispatch__)


def other_cpus() -> dict[str, dict[str, str]]:
    """Environment settings under which a subprocess computes as another CPU would.

    Empty off x86-64 Linux (the switches are OpenBLAS's x86 kernels and numpy's x86
    targets): the tests that use them skip there.
    """
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return {}
    settings = {
        # SSE3 BLAS and numpy's baseline loops: no FMA anywhere, unlike every CPU we run on.
        "prescott": {
            "OPENBLAS_CORETYPE": "Prescott",
            "NPY_DISABLE_CPU_FEATURES": _numpy_dispatch_targets(),
        },
    }
    if "avx2" in cpu_flags() and "avx512f" in cpu_flags():
        # An AVX-512 machine computing as the AVX2 machines do.
        settings["haswell"] = {"OPENBLAS_CORETYPE": "Haswell"}
    elif "avx2" in cpu_flags():
        # An AVX2 machine runs Haswell kernels already; Sandybridge's (AVX, no FMA) differ.
        settings["sandybridge"] = {"OPENBLAS_CORETYPE": "Sandybridge"}
    return settings


def run_python(code: str, env: dict[str, str], timeout: float = 300) -> str:
    """Run ``code`` in a fresh interpreter with ``env`` added; its stdout (raises with
    its stderr if it fails). One thread for BLAS and OpenMP, as every process here."""
    full_env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "PYTHONPATH": str(REPO),
        **env,
    }
    done = subprocess.run(
        [sys.executable, "-c", code],
        env=full_env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    if done.returncode != 0:
        raise AssertionError(f"subprocess under {env} failed:\n{done.stderr[-4000:]}")
    return done.stdout
