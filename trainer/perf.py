"""Process-level settings that make CPU training faster: OpenMP's waiting (environment, before torch loads), the
allocator and the thread count (at run time), and the split of an update's work between one thread and all
(:func:`products_in_parallel`). Imports torch only inside functions, so the launcher can apply
:func:`openmp_defaults` before anything loads OpenMP."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import threading
from collections.abc import Callable, Iterator, MutableMapping
from typing import Any, TypeVar

T = TypeVar("T")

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


# ---- one thread for an update's element-wise work, all threads for its large products
#
# With OMP_WAIT_POLICY=PASSIVE (above) every OpenMP parallel region pays for waking its threads, and torch opens one
# for any op of 32,768 elements or more: a bfloat16 SAC update (3 x 256, batch 512) opened 110, most of them
# for ReLUs, masks, casts, bias sums and the optimiser steps, each of which took longer on two threads than on one
# (2-core AMD EPYC, PASSIVE: ReLU of 2 x 512 x 256 bfloat16 72 against 41 us, its mask 98 against 56, a cast of
# 2 x 256 x 256 weights 74-79 against 16-21, fused Adam over both critics 497 against 199). Inside
# :func:`products_in_parallel` torch runs on one thread, and only what :func:`in_parallel` runs (trainer/nets.py: the
# update's large products) gets the caller's thread count back. torch.set_num_threads sets OpenMP's count for the
# calling thread (well under a microsecond here) and torch's default for threads that start using torch meanwhile.
# So a thread whose first torch op runs while another is inside an update keeps one thread for life, and MKL's
# count is process-wide: nothing in the trainer runs torch work beside an update (the asking and heartbeat threads
# do numpy and HTTP, rendering runs in other processes); code that does must not share a process with an update.


class _Split(threading.local):
    threads = 0
    """Inside products_in_parallel(): the thread count the products run with; 0 outside."""


_split = _Split()


@contextlib.contextmanager
def products_in_parallel() -> Iterator[None]:
    """Run the body on one torch thread, except what it runs through :func:`in_parallel`, which gets the thread
    count in force at entry. Nothing changes where that count is 1 or inside another such block; the count is
    restored on exit, also on an error."""
    import torch

    threads = torch.get_num_threads()
    if threads <= 1 or _split.threads:
        yield
        return
    _split.threads = threads
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        _split.threads = 0


def in_parallel(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` with all the threads of the enclosing :func:`products_in_parallel` (a plain call outside one)."""
    threads = _split.threads
    if not threads:
        return fn(*args)
    import torch

    torch.set_num_threads(threads)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(1)
