"""`train_descriptors`: dense descriptors trained on recorded demonstrations, with quality metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field

from ml.descriptors.config import DescriptorTrainingConfig
from server.jobs import preflight
from server.jobs.distributed_training import train_descriptors_on_ranks
from server.jobs.training_support import checkpoint_to_resume, job_device, job_hooks, split_demonstrations
from server.queue.context import JobContext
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
    resume = checkpoint_to_resume(ctx, cfg, "train_descriptors")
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
