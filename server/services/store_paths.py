"""Where episodes live in the store: the one owner of store paths.

Every recorder (expert demonstrations, teleop, policy rollouts, episodes created through the API) asks here for
the path of a new episode, and every delete asks here which folder a row owns. A path is derived from the episode's
identity (task, where it came from, its index or a random key), never taken from a client, so a delete can only
ever remove one episode's own zarr group inside the episodes folder.

Layout, relative to the data folder:
    episodes/<task>/<group>/ep_<key>.zarr                     expert demonstrations (group: job_<id>, cli_<stamp>)
    episodes/<task>/teleop/ep_<stamp>_<key>.zarr               teleoperated demonstrations
    episodes/<task>/api/ep_<key>.zarr                          rows created through the API
    episodes/<task>/rollouts/evaluation_<id>/rollout_<i>.zarr  an evaluation's rollout recordings
"""

from __future__ import annotations

import re
import uuid
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath

from server.errors import InvalidInputError

EPISODES_DIR = "episodes"
STORE_SUFFIX = ".zarr"
# One path segment the server writes: no separators, no dots at the start (no `.`, `..` or hidden names).
_SEGMENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\- ]{0,99}$")
_TASK_SEGMENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\- ]{0,99}$")  # the task name pattern (schemas.tasks)


def _task_segment(task: str) -> str:
    if not _TASK_SEGMENT.match(task) or task.rstrip(". ") != task:
        raise InvalidInputError("task", f"{task!r} cannot name a folder (letters, digits, '_', '-', '.', ' ')")
    return task


def group_name(name: str, field: str = "prefix") -> str:
    """`name` checked as one folder name of the store (letters, digits, '_', '-', ' '; at most 100)."""
    if not _SEGMENT.match(name) or name.rstrip() != name:
        raise InvalidInputError(field, f"{name!r} must be one folder name: letters, digits, '_', '-' (at most 100)")
    return name


def expert_episode(task: str, group: str, index: int) -> str:
    """Episode `index` of a batch of expert demonstrations recorded under `group`."""
    return f"{EPISODES_DIR}/{_task_segment(task)}/{group_name(group)}/ep_{index:05d}{STORE_SUFFIX}"


def teleop_episode(task: str) -> str:
    """A new teleoperated demonstration (time-stamped, with a random key)."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return f"{EPISODES_DIR}/{_task_segment(task)}/teleop/ep_{stamp}_{uuid.uuid4().hex[:6]}{STORE_SUFFIX}"


def api_episode(task: str) -> str:
    """A new episode row created through the API."""
    return f"{EPISODES_DIR}/{_task_segment(task)}/api/ep_{uuid.uuid4().hex[:12]}{STORE_SUFFIX}"


def rollout_folder(task: str, evaluation_id: int) -> str:
    """The folder an evaluation's shards record their rollouts in; the evaluation owns everything inside."""
    return f"{EPISODES_DIR}/{_task_segment(task)}/rollouts/evaluation_{int(evaluation_id)}"


def rollout_episode(task: str, evaluation_id: int, index: int) -> str:
    """Rollout `index` of an evaluation."""
    return f"{rollout_folder(task, evaluation_id)}/rollout_{int(index):05d}{STORE_SUFFIX}"


def _unsafe(parts: tuple[str, ...]) -> bool:
    return any(p in ("", ".", "..") or p.startswith(".") or "\\" in p or "\x00" in p for p in parts)


def _inside_episodes(data_dir: Path, rel: PurePosixPath) -> Path | None:
    """`rel` resolved, when it stays at least three levels below `episodes/` once symbolic links are resolved."""
    root = (data_dir / EPISODES_DIR).resolve()
    folder = (data_dir / rel).resolve()
    if not folder.is_relative_to(root) or len(folder.relative_to(root).parts) < 3:
        return None
    return folder


def owned_store(data_dir: Path, store_path: str) -> Path | None:
    """The zarr group a row with `store_path` owns, or None when the path is not one this module makes (a row
    from before paths were derived, or one a client chose): then a delete removes the row and leaves the files.

    The group is a `*.zarr` folder at least three levels below `episodes/` and no `*.zarr` folder lies above it,
    so one episode's group never holds another's."""
    rel = PurePosixPath(store_path)
    parts = rel.parts
    if (
        rel.is_absolute()
        or len(parts) < 4
        or parts[0] != EPISODES_DIR
        or not parts[-1].endswith(STORE_SUFFIX)
        or any(p.endswith(STORE_SUFFIX) for p in parts[:-1])
        or _unsafe(parts)
    ):
        return None
    return _inside_episodes(data_dir, rel)


def owned_folder(data_dir: Path, folder: str) -> Path | None:
    """A folder of episodes this module names (`rollout_folder`), resolved; None if it is not one."""
    rel = PurePosixPath(folder)
    parts = rel.parts
    if (
        rel.is_absolute()
        or parts[:1] != (EPISODES_DIR,)
        or _unsafe(parts)
        or any(p.endswith(STORE_SUFFIX) for p in parts)
    ):
        return None
    return _inside_episodes(data_dir, rel)


def inside(store_path: str, folder: str) -> bool:
    """Whether `store_path` lies inside `folder` (both relative to the data folder, as this module writes them)."""
    return PurePosixPath(store_path).is_relative_to(PurePosixPath(folder)) and store_path != folder
