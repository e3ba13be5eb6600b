"""`train_descriptors`: dense descriptors trained on recorded demonstrations, with quality metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ml.descriptor_config import DescriptorTrainingConfig
from server.errors import InvalidInputError
from server.queue.context import JobContext
from server.queue.registry import register
from server.services.episode_sets import demo_episode_ids, select_episodes


@register("train_descriptors", DescriptorTrainingConfig, "Train dense descriptors on demonstrations (no extra data).")
def run(config: DescriptorTrainingConfig, ctx: JobContext) -> dict[str, Any]:
    """Train on the selected episodes minus the held-out ones, register the model and the quality plot."""
    from ml.descriptor_training import TrainingHooks, train_descriptors

    cfg = config.resolve()
    ids = demo_episode_ids(ctx.db, cfg.demos_job_id, cfg.episode_ids)
    chosen = select_episodes(ctx.db, ctx.data_dir, cfg.task, cfg.split, ids, cfg.max_episodes)
    if len(chosen) <= cfg.held_out_episodes:
        raise InvalidInputError(
            "config.episode_ids",
            f"{len(chosen)} usable episodes of {cfg.task!r}/{cfg.split}; need more than the "
            f"{cfg.held_out_episodes} held out for evaluation",
        )
    train = chosen[: -cfg.held_out_episodes]
    held_out = chosen[-cfg.held_out_episodes :]
    ctx.log(f"training on episodes {[i for i, _ in train]}, evaluating on {[i for i, _ in held_out]}")

    def on_metrics(step: int, metrics: dict[str, float]) -> None:
        ctx.progress(0.95 * metrics["progress"], f"step {step + 1}/{cfg.steps}, loss {metrics['loss']:.4f}")
        for name, value in metrics.items():
            if name != "progress":
                ctx.metric(step, name, value)

    def save_state(step: int, state: dict[str, Any]) -> None:
        ctx.save_checkpoint(step, state)

    hooks = TrainingHooks(
        on_metrics=on_metrics,
        save_state=save_state,
        check=lambda checkpoint: ctx.check(checkpoint=checkpoint),
        log=ctx.log,
    )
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
