"""`train_policy`: a behaviour-cloning policy on demonstrations, with its lineage stored beside the model."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import Field

from ml.policies.config import PolicyTrainingConfig
from server.errors import InvalidInputError
from server.jobs import preflight
from server.jobs.distributed_training import train_policy_on_ranks
from server.jobs.training_support import checkpoint_to_resume, job_device, job_hooks, split_demonstrations
from server.queue.context import JobContext
from server.queue.kinds import JobKind, JobResult
from server.services import artifacts as artifact_service

DESCRIPTOR_IMAGE_CACHE = Path("cache") / "descriptor_images"


def _descriptor_model(cfg: PolicyTrainingConfig, ctx: JobContext) -> tuple[int | None, Path | None]:
    dd = cfg.descriptor_keypoints
    if dd is None:
        return None, None
    field = "config.representation.descriptor_job_id"
    with ctx.db.read() as s:
        if dd.descriptor_job_id is not None:
            artifact, path = artifact_service.job_artifact(
                s, ctx.data_dir, dd.descriptor_job_id, "descriptor_model", field
            )
        else:
            artifact, path = artifact_service.newest_job_artifact(
                s, ctx.data_dir, "train_descriptors", cfg.task, "descriptor_model", field
            )
        return artifact.id, path


def _descriptor_set(set_id: int | None, ctx: JobContext, model_artifact_id: int | None) -> list[list[float]] | None:
    """The picked descriptor set `set_id`: a JSON artifact {"descriptors": [[...], ...]}, picked with the policy's model
    (descriptors mean nothing in another model's space)."""
    if set_id is None:
        return None
    field = "config.representation.descriptor_set_artifact_id"
    with ctx.db.read() as s:
        try:
            artifact = artifact_service.get(s, set_id)
            path = artifact_service.resolve_file(ctx.data_dir, artifact.path)
        except Exception:
            raise InvalidInputError(field, f"no descriptor set artifact {set_id}") from None
    try:
        descriptors = json.loads(path.read_text())["descriptors"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InvalidInputError(field, f"{artifact.path} is not a descriptor set: {e}") from None
    if not isinstance(descriptors, list) or not descriptors:
        raise InvalidInputError(field, f"{artifact.path} holds no descriptors")
    picked_with = (artifact.meta or {}).get("model_artifact_id")
    if picked_with is not None and model_artifact_id is not None and picked_with != model_artifact_id:
        raise InvalidInputError(
            field,
            f"the set was picked with descriptor model artifact {picked_with}, but the policy uses artifact "
            f"{model_artifact_id}: name that model's job as descriptor_job_id, or pick a set with this model",
        )
    return [[float(v) for v in row] for row in descriptors]


class PolicyResult(JobResult):
    """The trained policy, how its training went, and what it was trained on."""

    policy_artifact_id: int
    model_path: str
    method: str = Field(description='Representation and policy, e.g. "dd_2d/mlp".')
    steps: int
    train_frames: int
    held_out_frames: int
    final_loss: float | None = Field(description="Mean training loss of the last steps.")
    held_out_loss: float | None
    steps_per_second: float | None
    keypoint_tracking: dict[str, float] | None = Field(
        default=None,
        description="How well descriptor keypoints follow the object's ground truth: pixels (dd_2d), millimetres "
        "(dd_3d).",
    )
    train_episode_ids: list[int]
    held_out_episode_ids: list[int]
    descriptor_model_artifact_id: int | None = None
    descriptor_set_artifact_id: int | None = None
    descriptor_set: list[list[float]] | None = Field(default=None, description="The descriptors the keypoints use.")
    seed: int
    config: dict[str, Any] = Field(description="The config as trained, every preset value filled in.")


def run(config: PolicyTrainingConfig, ctx: JobContext) -> PolicyResult:
    """Train on the selected demonstrations minus the held-out ones (in this process, or over the config's
    processes under torchrun); register the policy with its lineage."""
    import numpy as np

    from ml.policies.training import train_policy

    cfg = config.resolve()
    device = job_device(ctx, cfg.device)
    train, held_out = split_demonstrations(ctx, cfg)
    descriptor_artifact_id, descriptor_path = _descriptor_model(cfg, ctx)
    preflight.before_train_policy(ctx, cfg, train + held_out, descriptor_artifact_id)
    set_id = cfg.descriptor_keypoints.descriptor_set_artifact_id if cfg.descriptor_keypoints is not None else None
    picked = _descriptor_set(set_id, ctx, descriptor_artifact_id)
    ctx.log(f"training {cfg.method} on episodes {[i for i, _ in train]}, held out {[i for i, _ in held_out]}")
    hooks = job_hooks(ctx, cfg.steps or 0, 0.98)
    train_paths, eval_paths = [p for _, p in train], [p for _, p in held_out]
    resume = checkpoint_to_resume(ctx, cfg, "train_policy")
    if cfg.world_size > 1:  # a representation trained on images (the config refuses the others)
        file = resume[0] if resume is not None else None  # the ranks read the file themselves
        resume = None
        result = train_policy_on_ranks(ctx, cfg, device, train_paths, eval_paths, hooks, file)
    else:
        result = train_policy(
            cfg,
            train_paths,
            eval_paths,
            ctx.job_dir,
            resume[1] if resume is not None else None,
            hooks,
            descriptor_model_path=descriptor_path,
            descriptor_set=None if picked is None else np.asarray(picked, np.float32),
            cache_dir=ctx.data_dir / DESCRIPTOR_IMAGE_CACHE,
            device=device,
        )
    lineage = {
        "train_episode_ids": [i for i, _ in train],
        "held_out_episode_ids": [i for i, _ in held_out],
        "descriptor_model_artifact_id": descriptor_artifact_id,
        "descriptor_set_artifact_id": set_id,
        "descriptor_set": result.pop("descriptor_set"),
        "seed": cfg.seed,
    }
    result["policy_artifact_id"] = ctx.add_artifact(
        "policy", Path(result["model_path"]), {"config": cfg.model_dump(mode="json"), "method": cfg.method, **lineage}
    )
    return PolicyResult(**result, **lineage, config=cfg.model_dump(mode="json"))


KIND = JobKind(
    "train_policy",
    PolicyTrainingConfig,
    PolicyResult,
    run,
    "Train a visuomotor policy (MLP or LSTM) on demonstrations.",
)
