"""A worker's memory: what a finished job freed, handed back to the machine, and what a starting job has claimed of
the machine's memory but not yet allocated.

glibc keeps freed heap memory inside the process: once a large buffer has been freed, its dynamic mmap threshold
rises and later buffers of a few hundred kilobytes (camera frames, descriptor maps) come from the heap, where a
few survivors scattered through it pin the rest. A worker that trained descriptors on 200 episodes stayed at
gigabytes resident after the job, which the next job's memory preflight on another worker counted as taken.
`malloc_trim(0)` gives those pages back; where the C library has no such call it does nothing.

Claims: a job's memory preflight compares its estimate with the memory free now, but a job that passed a moment
before has not allocated yet, and two trainings started together both passed and then did not fit. Each process
that passes records a claim (its estimate and its resident size then) in a folder of this machine's temporary
directory (not the data folder, which machines may share); the others count what a claim has not yet taken (the
estimate less the claimant's growth since) as taken. A claim ends with its job, when its process is gone, or after
`CLAIM_TTL_S` (a job allocates what it claimed within minutes of its preflight; an older claim is spent or wrong).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import fcntl
import functools
import gc
import json
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from sim.atomic_io import atomic_write_json

CLAIMS_DIR = Path(tempfile.gettempdir()) / "vmc-memory-claims"
CLAIM_TTL_S = 15 * 60.0


def resident_bytes(pid: int | None = None) -> int:
    """The resident set of process `pid` (this one by default; Linux `/proc/<pid>/statm`), 0 where there is none."""
    try:
        with open(f"/proc/{pid or 'self'}/statm", encoding="ascii") as f:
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


def _started(pid: int) -> str | None:
    """When process `pid` started (field 22 of /proc/<pid>/stat), None when it is gone: a pid used again later
    is another process."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


@contextlib.contextmanager
def claims_locked() -> Iterator[None]:
    """This machine's claims, for one process at a time (check and claim together)."""
    try:
        CLAIMS_DIR.mkdir(mode=0o777, exist_ok=True)
        lock = open(CLAIMS_DIR / ".lock", "a")  # noqa: SIM115 (held for the block)
    except OSError:  # no temporary directory to write: claims are not kept
        yield
        return
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _claim_path(pid: int) -> Path:
    return CLAIMS_DIR / f"{pid}.json"


def claim(nbytes: int) -> None:
    """Record that this process is about to allocate `nbytes` (replacing its earlier claim)."""
    pid = os.getpid()
    record = {
        "pid": pid,
        "started": _started(pid),
        "nbytes": int(nbytes),
        "resident": resident_bytes(),
        "at": time.time(),
    }
    with contextlib.suppress(OSError):
        CLAIMS_DIR.mkdir(mode=0o777, exist_ok=True)
        atomic_write_json(_claim_path(pid), record, indent=None, fsync=False)  # never read half-written


def release_claim() -> None:
    """This process's job has ended: its claim goes."""
    with contextlib.suppress(OSError):
        _claim_path(os.getpid()).unlink(missing_ok=True)


def others_unallocated_bytes() -> int:
    """What the other processes' claims have not yet taken: each claim less its process's growth since; claims
    older than `CLAIM_TTL_S` do not count, those of processes that are gone are removed."""
    total = 0
    for path in CLAIMS_DIR.glob("*.json") if CLAIMS_DIR.is_dir() else ():
        try:
            record = json.loads(path.read_text())
            pid, nbytes, resident = int(record["pid"]), int(record["nbytes"]), int(record["resident"])
            at = float(record["at"])
        except (OSError, ValueError, KeyError, TypeError):  # not a claim this code wrote: it counts for nothing
            with contextlib.suppress(OSError):
                path.unlink()
            continue
        if pid == os.getpid():
            continue
        if _started(pid) != record.get("started"):  # gone (or its pid taken by another): removed, expired or not
            with contextlib.suppress(OSError):
                path.unlink()
            continue
        if time.time() - at > CLAIM_TTL_S:
            continue
        total += max(0, nbytes - max(0, resident_bytes(pid) - resident))
    return total
