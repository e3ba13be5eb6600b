"""Atomic file writes: a reader sees the old file or the new one, never a torn one.

Each write goes to a temporary file in the target's folder (``.<name>.<random>.tmp``), is optionally fsynced,
and is moved onto the target with ``os.replace``; with ``fsync=True`` the folder is fsynced too, so the new
name survives a power cut. Without fsync the write is still atomic against a crash of the writing process
(the page cache outlives it), which is what per-chunk writes of the episode store rely on.
"""

from __future__ import annotations

import codecs
import contextlib
import json
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

TMP_SUFFIX = ".tmp"


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush a folder's entries (new, renamed, removed names) to disk."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _create_temp(target: Path) -> tuple[int, Path]:
    """Create a new, empty temporary file next to ``target`` (mode 0o666 minus the umask)."""
    while True:
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}{TMP_SUFFIX}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        return fd, tmp


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike[str],
    mode: str = "wb",
    *,
    fsync: bool = True,
    encoding: str | None = None,
) -> Iterator[IO[Any]]:
    """Open a file for writing that replaces ``path`` atomically when the ``with`` block ends without error.

    Args:
        mode: ``"wb"`` (bytes) or ``"w"`` (text, ``encoding`` defaults to UTF-8).
        fsync: flush the file and its folder to disk before returning.

    If the block raises, the temporary file is removed and ``path`` is left as it was.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open supports mode 'wb' or 'w', got {mode!r}")
    if mode == "w":
        encoding = codecs.lookup(encoding or "utf-8").name  # fails before a temp file exists
    target = Path(path)
    fd, tmp = _create_temp(target)
    try:
        if mode == "w":
            f: IO[Any] = os.fdopen(fd, "w", encoding=encoding)
        else:
            f = os.fdopen(fd, "wb")
        with f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if fsync:
        fsync_dir(target.parent)


def atomic_write_bytes(
    path: str | os.PathLike[str], data: bytes | bytearray | memoryview, *, fsync: bool = True
) -> None:
    """Replace ``path`` with ``data`` atomically (temp file in the same folder, then ``os.replace``)."""
    with atomic_open(path, "wb", fsync=fsync) as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8", fsync: bool = True) -> None:
    """Replace ``path`` with ``text`` atomically."""
    atomic_write_bytes(path, text.encode(encoding), fsync=fsync)


def atomic_write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2, fsync: bool = True) -> None:
    """Replace ``path`` with ``obj`` as JSON atomically (serialized before anything is written)."""
    atomic_write_text(path, json.dumps(obj, indent=indent) + "\n", fsync=fsync)
