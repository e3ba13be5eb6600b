"""`train_descriptors`: dense descriptors trained on recorded demonstrations, with quality metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ml.descriptors.config import DescriptorTrainingConfig
from server.jobs import preflight
from server.jobs.training_support import job_hooks, split_demonstrations
from server.queue.context import JobContext
from server.queue.registry import register


@register("train_descriptors", DescriptorTrainingConfig, "Train dense descriptors on demonstrations (no extra data).")
def run(config: DescriptorTrainingConfig, ctx: JobContext) -> dict[str, Any]:
    """Train on the selected episodes minus the held-out ones, register the model and the quality plot."""
    from ml.descriptors.training import train_descriptors

    cfg = config.resolve()
    train, held_out = split_demonstrations(ctx, cfg)
    preflight.before_train_descriptors(ctx, cfg, train)
    ctx.log(f"training on episodes {[i for i, _ in train]}, evaluating on {[i for i, _ in held_out]}")
    hooks = job_hooks(ctx, cfg.steps or 0, 0.95)
    result = train_descriptors(
        cfg, [p for _, p in train], [p for _, p in held_out], ctx.job_dir, ctx.load_checkpoint(), hooks
    )
    lineage = {"train_episode_ids": [i for i, _ in train], "held_out_episode_ids": [i for i, _ in held_out]}
    result["model_artifact_id"] = ctx.add_artifact(
        "descriptor_model", Path(result["model_path"]), {"config": cfg.model_dump(mode="json"), **lineage}
    )
    if result.get("plot_path"):
        result["plot_artifact_id"] = ctx.add_artifact("plot", Path(result["plot_path"]), {"what": "correspondence"})
    result.update(lineage)
    result["config"] = cfg.model_dump(mode="json")
    return result
