"""What the job kinds that train or run networks share: the device they run on, choosing the demonstrations, and
reporting through the job context."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from ml.launch_fields import EXECUTION_FIELDS
from server.db.models import Job
from server.errors import InvalidInputError
from server.queue.context import JobContext, checkpoint_folder, newest_checkpoint
from server.services.episode_sets import demo_episode_ids, select_episodes

if TYPE_CHECKING:  # ml.training_loop imports torch; listing the job kinds must not
    import torch

    from ml.training_loop import TrainingHooks

Episodes = list[tuple[int, Path]]


def job_device(ctx: JobContext, requested: str | None) -> torch.device:
    """The device a job runs its networks on: the config's `device`, else the worker's setting (VMC_DEVICE);
    one this machine lacks fails the job before any work, naming it (`config.device`). Recorded on the job's row."""
    from ml.device import DeviceUnavailableError, resolve

    spec = requested or ctx.device_setting
    try:
        device = resolve(spec)
    except DeviceUnavailableError as exc:
        where = "config.device" if requested else "VMC_DEVICE"
        raise InvalidInputError(where, str(exc)) from None
    ctx.record_device(device)
    return device


def split_demonstrations(ctx: JobContext, config: Any) -> tuple[Episodes, Episodes]:
    """(train, held out) of the demonstrations a training config selects; the held-out ones come last."""
    ids = demo_episode_ids(ctx.db, config.demos_job_id, config.episode_ids)
    chosen = select_episodes(ctx.db, ctx.data_dir, config.task, config.split, ids, config.max_episodes)
    held = int(config.held_out_episodes)
    if len(chosen) <= held:
        raise InvalidInputError(
            "config.episode_ids",
            f"{len(chosen)} usable demonstrations of {config.task!r}/{config.split}; "
            f"need more than the {held} held out",
        )
    return (chosen[:-held], chosen[-held:]) if held else (chosen, [])


def job_hooks(ctx: JobContext, steps: int, share: float) -> TrainingHooks:
    """Training hooks that report progress (up to `share`), metrics, checkpoints, stops and logs to the job."""
    from ml.training_loop import TrainingHooks

    def on_metrics(step: int, metrics: dict[str, float]) -> None:
        if "loss" in metrics:
            ctx.progress(share * metrics["progress"], f"step {step + 1}/{steps}, loss {metrics['loss']:.4f}")
        elif "ae_loss" in metrics:  # the AE baseline's pre-training, before the policy's steps
            ctx.progress(share * metrics["progress"], f"autoencoder step {step + 1}, loss {metrics['ae_loss']:.4f}")
        for name, value in metrics.items():
            if name != "progress":
                ctx.metric(step, name, value)

    def save_state(step: int, state: dict[str, Any]) -> None:
        ctx.save_checkpoint(step, state)

    return TrainingHooks(
        on_metrics=on_metrics,
        save_state=save_state,
        check=lambda checkpoint: ctx.check(checkpoint=checkpoint),
        log=ctx.log,
    )


def checkpoint_to_resume(ctx: JobContext, cfg: BaseModel, kind: str) -> tuple[Path, Any] | None:
    """(file, state) of the checkpoint a training job goes on from: its own newest, else its config's
    `resume_job_id`'s newest (a `kind` job that trained the same config, up to how it ran: `EXECUTION_FIELDS`),
    else None (a fresh start)."""
    own = ctx.newest_checkpoint()
    source_id = getattr(cfg, "resume_job_id", None)
    if own is not None or source_id is None:
        return own
    field = "config.resume_job_id"
    with ctx.db.read() as session:
        source = session.get(Job, source_id)
        found_kind, stored = (source.kind, dict(source.config)) if source is not None else (None, {})
    if found_kind != kind:
        what = "not there" if found_kind is None else f"a {found_kind} job"
        raise InvalidInputError(field, f"job {source_id} is {what}")
    theirs = type(cfg).model_validate(stored).model_dump(exclude=set(EXECUTION_FIELDS))
    ours = cfg.model_dump(exclude=set(EXECUTION_FIELDS))
    differ = sorted(k for k in ours if ours[k] != theirs.get(k))
    if differ:
        raise InvalidInputError(field, f"job {source_id} trained another run: {', '.join(differ)} differ")
    found = newest_checkpoint(checkpoint_folder(ctx.data_dir, source_id), ctx.log)
    if found is None:
        raise InvalidInputError(field, f"job {source_id} has no checkpoint to go on from")
    ctx.log(f"going on from job {source_id}'s checkpoint {found[0].name}")
    return found
