"""Keep freed heap memory mapped, so that large temporaries are not page-faulted anew.

A SAC gradient step at the paper's sizes allocates and frees tens of MB of activations
and gradients (tensors of 1000 x 400 floats per critic). glibc's malloc returns such
blocks to the kernel (``mmap``/``munmap`` above its threshold, heap trimming below it),
and the next step faults every page back in: about 2000 minor page faults per step here,
2-3 ms of a 17 ms bf16 step. Raising the mmap and trim thresholds keeps those pages in
the process. It is a process-wide setting, so, like
:func:`teacher_service.threads.limit_threads`, entry points call it, libraries do not.
Blocks above 32 MB (the replay buffer) are still mmapped, so they still cost memory only
as they fill.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["retain_freed_heap"]

# <malloc.h> parameter numbers.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's upper limit on 64-bit systems


def retain_freed_heap(trim_threshold_bytes: int = 512 * 1024 * 1024) -> bool:
    """Set glibc's mmap threshold to 32 MB and its trim threshold to ``trim_threshold_bytes``.

    Returns whether the settings were applied (False off glibc, e.g. macOS or musl).
    """
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX) == 1
    return bool(mallopt(_M_TRIM_THRESHOLD, trim_threshold_bytes) == 1 and ok)
