"""Deliberate thread-pool sizes for every process the project starts.

On a small, shared machine, BLAS/OpenMP pools that default to one thread per core
oversubscribe the CPUs: scikit-learn's GMM fits ran 40x slower here when two processes
each spawned a full pool. Entry points (CLI commands, benchmarks, Ray actors, tests) call
:func:`limit_threads` once, before any heavy numerical work; library code never does.
"""

from __future__ import annotations

import os
import threading

from threadpoolctl import threadpool_limits

__all__ = ["limit_threads", "name_os_thread"]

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


def name_os_thread() -> None:
    """Give the calling thread its Python name at the OS level too (Linux; elsewhere, or
    if the kernel refuses, nothing happens).

    Python 3.11 leaves every thread named after the process, so ``top -H``, ``py-spy`` and
    ``/proc/PID/task/*/comm`` could not tell the server's event loop from its store writer;
    ``benchmarks/service_load/ab_cpu.py`` reads the names to split the CPU per thread. The
    kernel keeps the first 15 bytes.
    """
    comm = f"/proc/self/task/{threading.get_native_id()}/comm"
    try:
        with open(comm, "wb") as file:
            file.write(threading.current_thread().name.encode()[:15])
    except OSError:  # not Linux, or /proc not mounted: the name is only a convenience
        pass
