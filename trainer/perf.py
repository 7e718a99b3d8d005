"""Process-level settings that make CPU training faster: OpenMP's waiting (environment, before torch loads), the
allocator and the thread count (at run time). Imports torch only inside :func:`tune_process`, so the launcher can
apply :func:`openmp_defaults` before anything loads OpenMP."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from collections.abc import MutableMapping

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

OPENMP_DEFAULTS = {"OMP_WAIT_POLICY": "PASSIVE"}
"""What the ``prefstudy`` launcher puts in the environment when the user set no OpenMP waiting of their own.

libgomp's default lets a thread that waits for work spin (300,000 rounds) before it sleeps. On a machine whose cores
are busy with other work (a study's worker shares them with the renderer and the server) a spinning thread takes the
core from the thread it waits for: one float32 SAC update (3 x 256, batch 512, 2 threads) took about 640 ms with the
default against about 56 ms with PASSIVE (docs/benchmarks.md, "Threads on a busy machine"). It changes no result
(the thread count and each op's split of the work stay the same; a seeded run's metrics are byte-identical)."""

OPENMP_WAIT_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
"""The user's own OpenMP waiting: if either is set, :func:`openmp_defaults` leaves the environment alone."""


def openmp_defaults(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Put :data:`OPENMP_DEFAULTS` in ``environ`` (default: this process's environment, so children inherit it too)
    unless the user chose their OpenMP waiting (:data:`OPENMP_WAIT_VARIABLES`). Returns what was set. libgomp reads
    these once, when torch loads it, so this must run before the first ``import torch`` of the process."""
    env = os.environ if environ is None else environ
    if any(v in env for v in OPENMP_WAIT_VARIABLES):
        return {}
    env.update(OPENMP_DEFAULTS)
    return dict(OPENMP_DEFAULTS)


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
        import torch

        torch.set_num_threads(threads)
