"""Deliberate thread-pool sizes for every process the project starts.

On a small, shared machine, BLAS/OpenMP pools that default to one thread per core
oversubscribe the CPUs: scikit-learn's GMM fits ran 40x slower here when two processes
each spawned a full pool. Entry points (CLI commands, benchmarks, Ray actors, tests) call
:func:`limit_threads` once, before any heavy numerical work; library code never does.
"""

from __future__ import annotations

import os

from threadpoolctl import threadpool_limits

__all__ = ["limit_threads"]

_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def limit_threads(num_threads: int = 1, include_torch: bool = True) -> None:
    """Cap numpy/scipy/scikit-learn BLAS + OpenMP pools and torch at ``num_threads``.

    Also exports the usual environment variables so that child processes started
    afterwards (multiprocessing, Ray workers) inherit the same limit. Processes that never
    use torch (the teacher service) pass ``include_torch=False`` to skip its ~2 s import.
    """
    if num_threads < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    for name in _ENV_VARS:
        os.environ[name] = str(num_threads)
    threadpool_limits(limits=num_threads)
    if not include_torch:
        return
    try:
        import torch
    except ImportError:  # torch is a dependency, but the teachers never need it
        return
    torch.set_num_threads(num_threads)
    if torch.get_num_interop_threads() != num_threads:
        try:
            torch.set_num_interop_threads(num_threads)
        except RuntimeError:
            # Can only be set once per process, before any parallel work.
            pass
