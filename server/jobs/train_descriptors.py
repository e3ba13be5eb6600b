"""`train_descriptors`: dense descriptors trained on recorded demonstrations, with quality metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field

from ml.descriptors.config import EXECUTION_FIELDS, DescriptorTrainingConfig
from server.db.models import Job
from server.errors import InvalidInputError
from server.jobs import preflight
from server.jobs.distributed_training import train_descriptors_on_ranks
from server.jobs.training_support import job_device, job_hooks, split_demonstrations
from server.queue.context import JobContext, checkpoint_folder, newest_checkpoint
from server.queue.kinds import JobKind, JobResult


class DescriptorResult(JobResult):
    """The trained descriptor model, its quality on the held-out episodes, and what it was trained on."""

    model_artifact_id: int
    model_path: str
    plot_artifact_id: int | None = None
    plot_path: str | None = None
    steps: int
    train_episodes: int
    held_out_episodes: int
    initialized_from: str = Field(description='"imagenet" or "random".')
    quality: dict[str, Any] | None = Field(
        description="Correspondence quality on held-out pairs (None: none held out)."
    )
    train_episode_ids: list[int]
    held_out_episode_ids: list[int]
    config: dict[str, Any] = Field(description="The config as trained, every preset value filled in.")


def checkpoint_to_resume(ctx: JobContext, cfg: DescriptorTrainingConfig) -> tuple[Path, Any] | None:
    """(file, state) of the checkpoint the job goes on from: its own newest, else `resume_job_id`'s newest (that
    job must have trained the same config, up to how it ran), else None (a fresh start)."""
    own = ctx.newest_checkpoint()
    if own is not None or cfg.resume_job_id is None:
        return own
    field = "config.resume_job_id"
    with ctx.db.read() as session:
        source = session.get(Job, cfg.resume_job_id)
        kind, stored = (source.kind, dict(source.config)) if source is not None else (None, {})
    if kind != "train_descriptors":
        raise InvalidInputError(field, f"job {cfg.resume_job_id} is {'not there' if kind is None else f'a {kind} job'}")
    theirs = DescriptorTrainingConfig.model_validate(stored).model_dump(exclude=set(EXECUTION_FIELDS))
    ours = cfg.model_dump(exclude=set(EXECUTION_FIELDS))
    differ = sorted(k for k in ours if ours[k] != theirs.get(k))
    if differ:
        raise InvalidInputError(field, f"job {cfg.resume_job_id} trained another run: {', '.join(differ)} differ")
    found = newest_checkpoint(checkpoint_folder(ctx.data_dir, cfg.resume_job_id), ctx.log)
    if found is None:
        raise InvalidInputError(field, f"job {cfg.resume_job_id} has no checkpoint to go on from")
    ctx.log(f"going on from job {cfg.resume_job_id}'s checkpoint {found[0].name}")
    return found


def run(config: DescriptorTrainingConfig, ctx: JobContext) -> DescriptorResult:
    """Train on the selected episodes minus the held-out ones (in this process, or over the config's processes
    under torchrun), register the model and the quality plot."""
    from ml.descriptors.training import train_descriptors

    cfg = config.resolve()
    device = job_device(ctx, cfg.device)
    train, held_out = split_demonstrations(ctx, cfg)
    preflight.before_train_descriptors(ctx, cfg, train)
    ctx.log(f"training on episodes {[i for i, _ in train]}, evaluating on {[i for i, _ in held_out]}")
    hooks = job_hooks(ctx, cfg.steps or 0, 0.95)
    train_paths, eval_paths = [p for _, p in train], [p for _, p in held_out]
    resume = checkpoint_to_resume(ctx, cfg)
    if cfg.world_size > 1:
        file = resume[0] if resume is not None else None
        resume = None  # the ranks read the file themselves: the state need not stay in this process
        result = train_descriptors_on_ranks(ctx, cfg, device, train_paths, eval_paths, hooks, file)
    else:
        state = resume[1] if resume is not None else None
        result = train_descriptors(cfg, train_paths, eval_paths, ctx.job_dir, state, hooks, device)
    lineage = {"train_episode_ids": [i for i, _ in train], "held_out_episode_ids": [i for i, _ in held_out]}
    result["model_artifact_id"] = ctx.add_artifact(
        "descriptor_model", Path(result["model_path"]), {"config": cfg.model_dump(mode="json"), **lineage}
    )
    if result.get("plot_path"):
        result["plot_artifact_id"] = ctx.add_artifact("plot", Path(result["plot_path"]), {"what": "correspondence"})
    return DescriptorResult(**result, **lineage, config=cfg.model_dump(mode="json"))


KIND = JobKind(
    "train_descriptors",
    DescriptorTrainingConfig,
    DescriptorResult,
    run,
    "Train dense descriptors on demonstrations (no extra data).",
)
