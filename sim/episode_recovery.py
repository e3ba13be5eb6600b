"""Recovery of episodes whose writer crashed: truncate a ``.partial`` group to its whole frames and rename it.

Runs at app start-up (``server/startup.py``). A partial a live writer still holds is left alone
(``EpisodeBusyError``); one with no readable frame is renamed ``.corrupt``, never deleted.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import zarr

from sim.atomic_io import TMP_SUFFIX, fsync_dir
from sim.episode_format import (
    CORRUPT_SUFFIX,
    LOCK_NAME,
    PARTIAL_SUFFIX,
    EpisodeBusyError,
    EpisodeFormatError,
    fsync_tree,
    open_group,
    physical_specs,
    take_writer_lock,
)


@dataclass(frozen=True)
class RecoveryResult:
    """What ``recover_partial`` did with one ``.partial`` group."""

    partial_path: Path
    path: Path  # the final episode when recovered, the ``.corrupt`` folder otherwise
    frame_count: int
    status: Literal["recovered", "unrecoverable"]
    reason: str


def find_partials(root: str | os.PathLike[str]) -> list[Path]:
    """All ``*.partial`` folders under ``root``, sorted (does not descend into episode groups)."""
    found: list[Path] = []
    for folder, dirs, files in os.walk(root):
        if "zarr.json" in files:
            dirs.clear()
            continue
        for name in dirs:
            if name.endswith(PARTIAL_SUFFIX):
                found.append(Path(folder) / name)
        dirs[:] = [d for d in dirs if not d.endswith(PARTIAL_SUFFIX)]
    return sorted(found)


class _Unrecoverable(Exception):
    pass


def _unique_corrupt_path(partial: Path) -> Path:
    stem = partial.name.removesuffix(PARTIAL_SUFFIX)
    candidate = partial.with_name(stem + CORRUPT_SUFFIX)
    k = 1
    while candidate.exists():
        candidate = partial.with_name(f"{stem}.{k}{CORRUPT_SUFFIX}")
        k += 1
    return candidate


def _remove_stray_temps(root: Path) -> None:
    for folder, _dirs, files in os.walk(root):
        for name in files:
            if name.startswith(".") and name.endswith(TMP_SUFFIX):
                os.unlink(os.path.join(folder, name))


def _repair(partial: Path) -> tuple[int, str]:
    """Truncate a partial group to its last whole committed frame; returns (frame_count, what was done)."""
    try:
        group, attrs, specs = open_group(partial, writable=True)
    except EpisodeFormatError as e:
        raise _Unrecoverable(str(e)) from e
    frame_count = int(attrs.get("frame_count", 0))
    if frame_count <= 0 or not specs:
        raise _Unrecoverable("no committed frames")
    arrays: dict[str, zarr.Array] = {}
    for key, spec in physical_specs(attrs, specs).items():
        try:
            array = group[key]
        except Exception as e:
            raise _Unrecoverable(f"array {key!r} unreadable: {type(e).__name__}: {e}") from e
        if not isinstance(array, zarr.Array) or array.shape[1:] != spec.shape or array.dtype != spec.dtype:
            raise _Unrecoverable(f"array {key!r} does not match the episode's array spec")
        arrays[key] = array
    readable = min([frame_count, *(a.shape[0] for a in arrays.values())])
    while readable > 0:  # writes are atomic, so this steps back only on damage from outside the writer
        try:
            for array in arrays.values():
                array[readable - 1]
            break
        except Exception:
            readable -= 1
    if readable == 0:
        raise _Unrecoverable("no readable frames")
    for array in arrays.values():
        array.resize((readable, *array.shape[1:]))
    # complete stays true only if finalize had reached its commit and only the rename was missing.
    complete = bool(attrs.get("complete")) and readable == frame_count
    group.update_attributes({"frame_count": readable, "complete": complete, "recovered": True})
    if complete:
        return readable, "finalized before the crash, only the rename was missing"
    if readable < frame_count:
        return readable, f"truncated to {readable} readable of {frame_count} committed frames"
    return readable, f"truncated to {readable} committed frames"


def recover_partial(partial_path: str | os.PathLike[str]) -> RecoveryResult:
    """Turn a ``.partial`` left by a crashed writer into an episode truncated to its last whole frame.

    The recovered episode is renamed to the final name with attrs ``complete: false, recovered: true``. If no
    frame can be read, the folder is renamed to ``.corrupt`` (data is never deleted) and the status is
    ``"unrecoverable"``. Raises EpisodeBusyError if a live writer still holds the partial.
    """
    partial = Path(partial_path)
    if not partial.name.endswith(PARTIAL_SUFFIX):
        raise ValueError(f"{partial} is not a {PARTIAL_SUFFIX} folder")
    if not partial.is_dir():
        raise FileNotFoundError(f"no partial episode at {partial}")
    final = partial.with_name(partial.name.removesuffix(PARTIAL_SUFFIX))
    status: Literal["recovered", "unrecoverable"]
    with contextlib.closing(take_writer_lock(partial)):
        try:
            if final.exists():
                raise _Unrecoverable(f"{final} already exists; the partial is kept beside it")
            frame_count, reason = _repair(partial)
        except _Unrecoverable as e:
            target, status, frame_count, reason = _unique_corrupt_path(partial), "unrecoverable", 0, str(e)
        else:
            _remove_stray_temps(partial)
            target, status = final, "recovered"
        fsync_tree(partial)
        os.rename(partial, target)
        (target / LOCK_NAME).unlink(missing_ok=True)
    fsync_dir(target.parent)
    return RecoveryResult(partial, target, frame_count, status, reason)


def recover_partials(root: str | os.PathLike[str]) -> list[RecoveryResult]:
    """Recover every ``.partial`` under ``root`` that no live writer holds (start-up of the app)."""
    results = []
    for partial in find_partials(root):
        with contextlib.suppress(EpisodeBusyError):
            results.append(recover_partial(partial))
    return results
