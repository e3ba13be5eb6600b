"""Pre-flight checks of the jobs that write or hold much: estimated bytes against the data folder's free space and
against the memory available, refused before anything is written, with an error naming the field and the limit.

The estimates count the big items only (camera images, descriptor maps, network activations, checkpoints) and
err on the large side; each check asks for a margin on top and leaves a reserve free for everything else.

A job too large for the machine's whole memory is refused at once (its config must change). One that fits the
machine but not the memory free now (held or claimed by other jobs) waits for it up to `MEMORY_WAIT_S`, answering
cancellation and shutdown (`wait_for_memory`), and is refused only when none came free in that time.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import select

from server.db.models import Episode
from server.errors import InvalidInputError
from server.queue import memory
from server.queue.context import JobContext

if TYPE_CHECKING:
    from ml.descriptors.config import DescriptorTrainingConfig
    from ml.policies.config import PolicyTrainingConfig
    from server.schemas.job_configs import GenerateDemosConfig
    from sim.scenario import Scenario

GiB = 1 << 30
DISK_MARGIN = 1.25  # ask for a quarter more than estimated
DISK_RESERVE_BYTES = 1 * GiB  # kept free for the database, logs and the other jobs
MEMORY_MARGIN = 1.5
MEMORY_RESERVE_BYTES = GiB // 2
MEMORY_WAIT_S = 30 * 60.0  # how long a job that fits the machine waits for memory other jobs hold
MEMORY_POLL_S = 15.0

# Recorded bytes per pixel and camera: rgb 3 + depth_mm 2 (+ label 2). zstd shrinks rendered frames 7.8x at
# 320 x 240 and 9.6x at 640 x 480 (reach_tr); assume 4x.
RECORDED_BYTES_PER_PIXEL = 5
LABEL_BYTES_PER_PIXEL = 2
RECORDED_COMPRESSION = 4.0
SMALL_FRAME_BYTES = 4096  # poses, actions, intrinsics, time of one frame
RENDER_BYTES_PER_PIXEL = 32  # a camera's RGBA, float depth and label buffers, and the copies recorded
LOADED_BYTES_PER_PIXEL = 8  # a frame held for training: rgb 3 + depth 4 (float) + mask 1
ACTIVATION_BYTES_PER_PIXEL = 2048  # forward + backward of a ResNet descriptor network, per input pixel
BACKBONE_PARAMETERS = {"resnet18": 11_700_000, "resnet34": 21_800_000}
CHECKPOINT_COPIES = 4  # checkpoints kept plus the one being written
DEFAULT_DESCRIPTOR = (16, 4)  # (D, stride) of the cpu preset, when the descriptor model's config is unknown


@dataclass(frozen=True)
class Estimate:
    """`nbytes` of `what`, sized mostly by the config field `field` (which the refusal names)."""

    field: str
    what: str
    nbytes: int


def free_disk_bytes(folder: Path) -> int:
    """Free bytes of the file system holding `folder` (or its nearest existing parent)."""
    path = folder.resolve()
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def _meminfo_bytes(name: str, pages: str) -> int:
    """`name` of /proc/meminfo in bytes (Linux), else the sysconf page count `pages` times the page size."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith(f"{name}:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf(pages) * os.sysconf("SC_PAGE_SIZE")


def available_memory_bytes() -> int:
    """Memory that can be allocated without swapping (Linux `MemAvailable`; free pages elsewhere)."""
    return _meminfo_bytes("MemAvailable", "SC_AVPHYS_PAGES")


def total_memory_bytes() -> int:
    """This machine's memory (Linux `MemTotal`)."""
    return _meminfo_bytes("MemTotal", "SC_PHYS_PAGES")


class MemoryBusy(InvalidInputError):
    """The estimates fit this machine's memory but not what is free now: waiting may help (`wait_for_memory`)."""


def human(nbytes: float) -> str:
    """1536 -> '1.5 KB', in powers of 1024."""
    for unit in ("bytes", "KB", "MB", "GB", "TB"):
        if abs(nbytes) < 1024 or unit == "TB":
            return f"{nbytes:.0f} {unit}" if unit == "bytes" else f"{nbytes:.1f} {unit}"
        nbytes /= 1024
    raise AssertionError("unreachable")


def _refuse(
    estimates: Sequence[Estimate],
    limit: int,
    place: str,
    margin: float,
    reserve: int,
    error: type[InvalidInputError] = InvalidInputError,
) -> None:
    total = sum(e.nbytes for e in estimates)
    if total * margin <= limit - reserve:
        return
    biggest = max(estimates, key=lambda e: e.nbytes)
    raise error(
        f"config.{biggest.field}",
        f"{biggest.what} needs about {human(biggest.nbytes)} ({human(total)} in all, {human(total * margin)} with "
        f"the {margin:g}x margin), but {place} has {human(limit)} and {human(reserve)} of it is kept free: "
        f"the limit is {human(max(0, limit - reserve) / margin)}; lower {biggest.field}",
    )


def require_disk(data_dir: Path, estimates: Sequence[Estimate]) -> None:
    """Refuse (InvalidInputError naming the biggest estimate's field) when the estimates do not fit on disk."""
    if estimates:
        _refuse(estimates, free_disk_bytes(data_dir), f"the data folder {data_dir}", DISK_MARGIN, DISK_RESERVE_BYTES)


def require_memory(estimates: Sequence[Estimate]) -> None:
    """Refuse when the estimates do not fit this machine's memory (InvalidInputError), or fit it but not what is
    free now less what starting jobs claimed (`MemoryBusy`); else claim them (`server.queue.memory`)."""
    if estimates:
        total = total_memory_bytes()
        _refuse(estimates, total, "this machine's memory", MEMORY_MARGIN, MEMORY_RESERVE_BYTES)
        with memory.claims_locked():  # two jobs starting together must not both count the same free memory
            claimed = memory.others_unallocated_bytes()
            starting = f", {human(claimed)} of it claimed by jobs starting" if claimed else ""
            place = f"the memory free now ({human(total)} in all, the rest held by other work{starting})"
            free = available_memory_bytes() - claimed
            _refuse(estimates, free, place, MEMORY_MARGIN, MEMORY_RESERVE_BYTES, MemoryBusy)
            memory.claim(sum(e.nbytes for e in estimates))


def wait_for_memory(ctx: JobContext, check: Callable[[], None]) -> None:
    """Run `check`; while it finds memory busy, wait (answering `ctx.check()`) and run it again, up to
    `MEMORY_WAIT_S`; then refuse with its last answer."""
    deadline = time.monotonic() + MEMORY_WAIT_S
    logged = False
    while True:
        try:
            check()
            if logged:
                ctx.log("memory came free: starting")
            return
        except MemoryBusy as busy:
            if time.monotonic() >= deadline:
                raise InvalidInputError(
                    busy.field, f"{busy.message} (waited {MEMORY_WAIT_S / 60:g} minutes for it)"
                ) from None
            if not logged:
                ctx.log(f"waiting for memory: {busy.message}")
                ctx.progress(0.0, "waiting for memory other jobs hold")
                logged = True
        pause_until = min(deadline, time.monotonic() + MEMORY_POLL_S)
        while time.monotonic() < pause_until:
            ctx.check()
            time.sleep(min(0.5, max(0.0, pause_until - time.monotonic())))


def recorded_frame_bytes(cameras: Sequence[tuple[int, int]], labels: bool) -> int:
    """Bytes on disk of one recorded frame with `cameras` (width, height) each."""
    per_pixel = RECORDED_BYTES_PER_PIXEL + (LABEL_BYTES_PER_PIXEL if labels else 0)
    return SMALL_FRAME_BYTES + math.ceil(sum(w * h for w, h in cameras) * per_pixel / RECORDED_COMPRESSION)


def episode_frames(scenario: Scenario, extra_s: float = 0.0) -> int:
    """The most frames an episode of the scenario's task records (its time limit plus `extra_s`, at the rate)."""
    return math.ceil((scenario.task.time_limit_s + extra_s) * scenario.controller.control_rate_hz) + 1


# ---- generate_demos


def check_generate_demos(config: GenerateDemosConfig, task_config: dict[str, Any], data_dir: Path) -> None:
    """Room on disk for every episode and memory for the cameras, at the task's time limit and the resolution."""
    from sim.scenario import Scenario

    scenario = Scenario.model_validate({"task": task_config, "render": config.render})
    if config.resolution is not None:
        scenario = scenario.with_resolution(*config.resolution)
    cameras = [(c.width, c.height) for c in scenario.cameras] if config.render else []
    frames = episode_frames(scenario, config.hold_after_done_s)
    per_episode = frames * recorded_frame_bytes(cameras, scenario.render_labels)
    size = "x".join(map(str, cameras[0])) if cameras else "no images"
    # One episode that alone does not fit is the resolution's fault; many that do not fit, the count's.
    alone_fits = per_episode * DISK_MARGIN <= free_disk_bytes(data_dir) - DISK_RESERVE_BYTES
    field = "episodes" if alone_fits or not cameras else "resolution"
    what = f"{config.episodes} episodes of up to {frames} frames ({len(cameras)} cameras, {size})"
    require_disk(data_dir, [Estimate(field, what, config.episodes * per_episode)])
    render = sum(w * h for w, h in cameras) * RENDER_BYTES_PER_PIXEL
    require_memory([Estimate("resolution", f"rendering {len(cameras)} cameras at {size}", render)])


# ---- train_descriptors and train_policy


def frame_counts(ctx: JobContext, episode_ids: Sequence[int]) -> int:
    """The frames of the episodes `episode_ids` together (from their rows)."""
    if not episode_ids:
        return 0
    with ctx.db.read() as s:
        counts = s.scalars(select(Episode.frame_count).where(Episode.id.in_(list(episode_ids)))).all()
    return int(sum(counts))


def recorded_cameras(path: Path) -> dict[str, tuple[int, int]]:
    """(width, height) of each camera an episode recorded, by name, in the episode's order."""
    from sim.episode_reader import EpisodeReader

    cameras = EpisodeReader(path).attrs.get("cameras") or {}
    return {str(name): (int(c["width"]), int(c["height"])) for name, c in cameras.items()}


def check_train_descriptors(
    cfg: DescriptorTrainingConfig, frames: int, cameras: int, data_dir: Path, checkpoints: int = CHECKPOINT_COPIES
) -> None:
    """Memory for `frames` x `cameras` views held at image_size, a step's activations at crop_size and its
    matches x non-matches (each of this machine's nproc_per_node processes holds them all), and disk for the
    checkpoints of a resolved config."""
    assert cfg.image_size is not None and cfg.crop_size is not None and cfg.matches_per_pair is not None
    (w, h), (cw, ch) = cfg.image_size, cfg.crop_size
    d = cfg.descriptor_dim or 3
    views = frames * cameras
    n = cfg.nproc_per_node
    each = f" in each of {n} processes" if n > 1 else ""
    require_memory(
        [
            Estimate("image_size", f"{views} views held at {w}x{h}{each}", n * views * w * h * LOADED_BYTES_PER_PIXEL),
            Estimate("crop_size", f"a training step at {cw}x{ch}{each}", n * 2 * cw * ch * ACTIVATION_BYTES_PER_PIXEL),
            Estimate(
                "non_matches_per_match",
                f"{cfg.matches_per_pair} matches x {cfg.non_matches_per_match} non-matches per step{each}",
                n * cfg.matches_per_pair * cfg.non_matches_per_match * 2 * (2 * 4 * d + 16),
            ),
        ]
    )
    parameters = BACKBONE_PARAMETERS.get(cfg.backbone or "resnet34", BACKBONE_PARAMETERS["resnet34"])
    # Weights and the optimizer's two moments per checkpoint, plus the model itself.
    require_disk(data_dir, [Estimate("backbone", "checkpoints", (3 * checkpoints + 1) * 4 * parameters)])


def descriptor_shape(meta: dict[str, Any] | None) -> tuple[int, int]:
    """(D, stride) of a descriptor model from its artifact's stored config."""
    config = (meta or {}).get("config") or {}
    d, stride = DEFAULT_DESCRIPTOR
    return int(config.get("descriptor_dim") or d), int(config.get("output_stride") or stride)


def check_train_policy(
    cfg: PolicyTrainingConfig,
    frames: int,
    recorded: tuple[int, int],
    data_dir: Path,
    descriptor: tuple[int, int] = DEFAULT_DESCRIPTOR,
) -> None:
    """Memory for the frames held (images at image_size or as `recorded`, descriptor maps), an image batch of
    batch_size x sequence_length, and disk for the cached descriptor maps, of a resolved config."""
    rep = cfg.representation
    if not rep.uses_camera_images:
        return  # ground-truth points: no images
    w, h = rep.resize_images_to or recorded
    views = frames * rep.camera_views
    # ae / e2e resize their images; otherwise the frames are held as recorded and fewer episodes is the way down
    sized_by = "representation.image_size" if rep.image_trained else "max_episodes"
    held = [Estimate(sized_by, f"{views} views held at {w}x{h}", views * w * h * LOADED_BYTES_PER_PIXEL)]
    dd = cfg.descriptor_keypoints
    if dd is not None and dd.frozen_descriptors:
        d, stride = descriptor
        per_view = {
            "coarse": 4 * d * (w // stride) * (h // stride),
            "coarse_x2": 4 * d * (2 * w // stride) * (2 * h // stride),
            "image": 2 * d * w * h,  # float16
        }[dd.descriptor_resolution]
        maps = Estimate(
            "representation.descriptor_resolution",
            f"{views} descriptor maps ({dd.descriptor_resolution})",
            views * per_view,
        )
        held.append(maps)
        require_disk(data_dir, [maps])
    if rep.image_trained or (rep.needs_descriptors and not rep.frozen_descriptors):
        assert cfg.batch_size is not None
        length = cfg.sequence_length if cfg.policy == "lstm" else 1
        images = cfg.batch_size * length
        field = "sequence_length" if cfg.policy == "lstm" else "batch_size"
        what = f"a batch of {cfg.batch_size} x {length} images at {w}x{h}"
        held.append(Estimate(field, what, images * w * h * ACTIVATION_BYTES_PER_PIXEL))
    require_memory(held)


# ---- evaluate


def check_evaluate(
    data_dir: Path, rollouts: int, task: str, policy_config: dict[str, Any], recorded: tuple[int, int] | None
) -> None:
    """Disk for `rollouts` recorded rollouts of the paper task `task`, at the policy's camera size; `policy_config`
    is the policy's stored training config (nested or, from older policies, flat)."""
    from pydantic import ValidationError

    from ml.policies.config import PolicyTrainingConfig
    from sim.scenario import scenario_for_task

    try:
        scenario = scenario_for_task(task)
        rep = PolicyTrainingConfig.model_validate(policy_config).representation
    except (ValueError, ValidationError):
        return  # the evaluation itself reports an unknown task or a policy it cannot read
    size = rep.resize_images_to or recorded or (640, 480)
    cameras = [(int(size[0]), int(size[1]))] * rep.camera_views
    frames = episode_frames(scenario)
    per_rollout = frames * recorded_frame_bytes(cameras, labels=False)
    what = f"{rollouts} recorded rollouts of up to {frames} frames"
    require_disk(data_dir, [Estimate("rollouts", what, rollouts * per_rollout)])


# ---- what the handlers call first


def before_generate_demos(ctx: JobContext, config: GenerateDemosConfig) -> None:
    """`check_generate_demos` with the task's stored config."""
    from server.services import tasks as task_service

    with ctx.db.read() as s:
        try:
            task_config = dict(task_service.get_by_name(s, config.task).config)
        except Exception:
            return  # the job itself reports the missing task
    wait_for_memory(ctx, lambda: check_generate_demos(config, task_config, ctx.data_dir))


def _first_camera(path: Path, camera: str | None) -> tuple[int, int] | None:
    """(width, height) of `camera` (default: the first) as the episode at `path` recorded it, if it did."""
    try:
        cameras = recorded_cameras(path)
    except Exception:
        return None  # unreadable here: the job's own loading reports it
    if camera is None:
        return next(iter(cameras.values()), None)
    return cameras.get(camera)


def before_train_descriptors(ctx: JobContext, cfg: DescriptorTrainingConfig, train: Sequence[tuple[int, Path]]) -> None:
    """`check_train_descriptors` for the chosen training episodes."""
    cameras = len(recorded_cameras(train[0][1])) if train else 0
    frames = frame_counts(ctx, [i for i, _ in train])
    wait_for_memory(ctx, lambda: check_train_descriptors(cfg, frames, cameras, ctx.data_dir))


def before_train_policy(
    ctx: JobContext,
    cfg: PolicyTrainingConfig,
    episodes: Sequence[tuple[int, Path]],
    descriptor_artifact_id: int | None,
) -> None:
    """`check_train_policy` for the chosen episodes (training and held out) and the descriptor model."""
    from server.db.models import Artifact

    recorded = _first_camera(episodes[0][1], cfg.camera) if episodes else None
    if recorded is None and cfg.representation.resize_images_to is None:
        return  # nothing recorded to size by: the job's own loading reports it
    meta = None
    if descriptor_artifact_id is not None:
        with ctx.db.read() as s:
            artifact = s.get(Artifact, descriptor_artifact_id)
            meta = None if artifact is None else dict(artifact.meta)
    frames = frame_counts(ctx, [i for i, _ in episodes])
    shape = descriptor_shape(meta)
    wait_for_memory(ctx, lambda: check_train_policy(cfg, frames, recorded or (0, 0), ctx.data_dir, shape))


def before_evaluate(ctx: JobContext, rollouts: int, task: str, policy_meta: dict[str, Any]) -> None:
    """`check_evaluate` at the camera size of the policy's first training episode."""
    policy_config = dict(policy_meta.get("config") or {})
    recorded = None
    first = next(iter(policy_meta.get("train_episode_ids") or []), None)
    if first is not None:
        with ctx.db.read() as s:
            episode = s.get(Episode, int(first))
            store_path = None if episode is None else episode.store_path
        if store_path is not None:
            recorded = _first_camera(ctx.data_dir / store_path, policy_config.get("camera"))
    check_evaluate(ctx.data_dir, rollouts, task, policy_config, recorded)
