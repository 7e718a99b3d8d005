"""Process-level settings that make CPU training faster."""

from __future__ import annotations

import ctypes
import ctypes.util

import torch

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def tune_process(threads: int = 0) -> None:
    """Keep freed memory in the heap and set torch's thread count (0 = all cores).

    glibc returns large freed blocks to the OS (munmap / trim) on every SAC update, which costs about a fifth of
    an update on a CPU (docs/benchmarks.md). Raising the mmap threshold to its maximum (32 MiB on 64-bit) and the trim
    threshold to 1 GiB keeps those blocks for reuse; the same effect as MALLOC_MMAP_THRESHOLD_ and
    MALLOC_TRIM_THRESHOLD_ in the environment, applied at run time. No-op where libc has no mallopt.
    """
    name = ctypes.util.find_library("c")
    if name:
        try:
            libc = ctypes.CDLL(name)
            libc.mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024)
            libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
        except (OSError, AttributeError):
            pass
    if threads > 0:
        torch.set_num_threads(threads)
