"""What the job kinds that train or run networks share: the device they run on, choosing the demonstrations, and
reporting through the job context."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from server.errors import InvalidInputError
from server.queue.context import JobContext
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
