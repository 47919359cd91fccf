"""Training processes keep the memory they free, instead of faulting it in again every step.

torch on CPU allocates through the C library's malloc, and glibc serves a
block over its mmap threshold (128 KiB, raised up to 32 MiB as blocks are
freed) from fresh pages, returns it to the kernel when freed, and trims the
heap's free top likewise. A training step allocates and frees its large
activations and gradients every time, so every step faults them all in again
page by page, each page zeroed by the kernel: 167,000-238,000 faults and
0.36-0.62 s of system time in a 1.1-1.8 s PEPNet step (one process, 16
windows, 1 thread), 11,000-19,000 faults and about 8% of a PEPNet-tiny step.
Serving every block from the heap and never trimming it removes them: the
process keeps its peak footprint (1.9 GB against 1.7 GB there) and reuses it.
This is what jemalloc or tcmalloc would give under LD_PRELOAD, here with
glibc's own settings (mallopt(3)), so nothing needs installing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's <malloc.h>


@functools.cache
def keep_freed_memory() -> bool:
    """Turn off glibc's mmap'ed blocks and heap trimming in this process; False where the C library
    is not glibc (nothing changes there)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    # mallopt returns 1 on success; its value is an int: the trim threshold at most 2 GiB
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, 2**31 - 1))
