"""Memory a finished job freed, handed back to the machine.

glibc keeps freed heap memory inside the process: once a large buffer has been freed, its dynamic mmap threshold
rises and later buffers of a few hundred kilobytes (camera frames, descriptor maps) come from the heap, where a
few survivors scattered through it pin the rest. A worker that trained descriptors on 200 episodes stayed at
gigabytes resident after the job, which the next job's memory preflight on another worker counted as taken.
`malloc_trim(0)` gives those pages back; where the C library has no such call this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import os
from collections.abc import Callable


def resident_bytes() -> int:
    """This process's resident set (Linux `/proc/self/statm`), 0 where there is none."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc
        return None


def release_freed_memory() -> None:
    """Collect what only cycles still hold, then return the free heap pages to the machine."""
    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
