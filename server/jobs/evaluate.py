"""Closed-loop evaluation as jobs: `evaluate` fans out into `evaluate_rollouts` shards and a summary job.

`evaluate` creates the evaluation row and queues one shard job per worker (each rolls out every `shards`-th test
configuration) and a `summarize_evaluation` job that depends on all of them. Shards write one rollout row as each
rollout ends, so a shard restarted after its worker died skips the rollouts already done. An `evaluate` job run
again (its worker died after it created the evaluation) takes up the evaluation that carries its id, and the shard
jobs it queued for it, instead of starting a second one.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator
from sqlalchemy import select

from ml.device import DeviceSpec
from server.db.models import Evaluation, Job, JobDependency
from server.errors import InvalidInputError
from server.jobs import preflight
from server.jobs.training_support import job_device
from server.queue.context import JobContext
from server.queue.kinds import JobKind, JobResult, renders
from server.schemas.common import DbId
from server.schemas.job_configs import MAX_SHARDS, EvaluateConfig
from server.services import policy_evaluations as evals

if TYPE_CHECKING:
    import torch


class RolloutShardConfig(BaseModel):
    """Shard `shard` of `shards` of an evaluation's rollouts."""

    model_config = ConfigDict(extra="forbid")

    evaluation_id: DbId
    shard: int = Field(default=0, ge=0, lt=MAX_SHARDS)
    shards: int = Field(default=1, ge=1, le=MAX_SHARDS)
    device: DeviceSpec | None = Field(default=None, description="The evaluation's device (what the shard needs).")

    @model_validator(mode="after")
    def _shard_in_range(self) -> RolloutShardConfig:
        if self.shard >= self.shards:
            raise ValueError(f"shard {self.shard} is not one of the {self.shards} shards (0..{self.shards - 1})")
        return self


class SummaryConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    evaluation_id: DbId


def _policy_artifact(config: EvaluateConfig, ctx: JobContext) -> tuple[int, Path, dict[str, Any]]:
    with ctx.db.read() as s:
        return evals.policy_artifact(s, ctx.data_dir, config.policy_artifact_id, config.policy_job_id)


def _check_precision(path: Path, precision: Literal["bfloat16", "int8"], device: torch.device) -> None:
    """Refuse a precision the policy cannot run (int8 without its int8 descriptor network) before any shard runs."""
    from ml.policies.runtime import PolicyFileError, load_policy

    try:
        load_policy(path, device, precision)
    except PolicyFileError as exc:
        raise InvalidInputError("config.precision", str(exc)) from exc


class EvaluateResult(JobResult):
    """The evaluation and the jobs queued to run it; its outcome is the summary job's result."""

    evaluation_id: int
    shard_job_ids: list[int]
    summary_job_id: int


class ShardResult(JobResult):
    evaluation_id: int
    rollouts: int = Field(description="Rollouts this attempt ran.")
    skipped: int = Field(description="Rollouts of the shard already done (by an earlier attempt).")


def run_evaluate(config: EvaluateConfig, ctx: JobContext) -> EvaluateResult:
    """Create the evaluation and queue its shard jobs and summary job."""
    device = job_device(ctx, config.device)  # refused here, before any shard, when this machine lacks it
    artifact_id, path, meta = _policy_artifact(config, ctx)
    if config.precision != "float32":
        _check_precision(path, config.precision, device)
    policy_config = dict(meta.get("config", {}))
    task = config.task or str(policy_config.get("task", ""))
    if config.record:
        preflight.before_evaluate(ctx, config.rollouts, task, meta)
    shards = min(config.shards or max(1, ctx.workers), config.rollouts)
    resolved = config.model_copy(update={"task": task, "shards": shards, "policy_artifact_id": artifact_id})
    method = evals.method_name(meta, config.method, config.precision)
    own = _own_evaluation(ctx)
    if own is None:
        evaluation_id = evals.create_evaluation(ctx.db, ctx.job_id, task, method, artifact_id, resolved, meta)
    else:
        evaluation_id, shards = own  # the shards split the rollouts as the evaluation recorded it
        ctx.log(f"taking up evaluation {evaluation_id}, created by an earlier attempt")
    queued = _queued_jobs(ctx)
    if queued is None:
        queued = _queue_shards(ctx, evaluation_id, shards, config.device)
    shard_ids, summary_id = queued
    ctx.log(f"evaluation {evaluation_id}: {config.rollouts} rollouts in {len(shard_ids)} shard job(s) {shard_ids}")
    return EvaluateResult(evaluation_id=evaluation_id, shard_job_ids=shard_ids, summary_job_id=summary_id)


def _own_evaluation(ctx: JobContext) -> tuple[int, int] | None:
    """The evaluation an earlier attempt of this job created, if any, and its number of shards."""
    with ctx.db.read() as s:
        evaluation = s.scalars(
            select(Evaluation).where(Evaluation.job_id == ctx.job_id).order_by(Evaluation.id).limit(1)
        ).first()
        return None if evaluation is None else (evaluation.id, int(evaluation.config["shards"]))


def _queued_jobs(ctx: JobContext) -> tuple[list[int], int] | None:
    """The shard jobs and summary job an earlier attempt of this job queued (all or none: one transaction)."""
    with ctx.db.read() as s:
        shard_ids = list(
            s.scalars(
                select(Job.id)
                .join(JobDependency, JobDependency.job_id == Job.id)
                .where(JobDependency.parent_id == ctx.job_id, Job.kind == "evaluate_rollouts")
                .order_by(Job.id)
            )
        )
        if not shard_ids:
            return None
        summary_id = s.scalar(
            select(Job.id)
            .join(JobDependency, JobDependency.job_id == Job.id)
            .where(JobDependency.parent_id == shard_ids[0], Job.kind == "summarize_evaluation")
            .order_by(Job.id)
            .limit(1)
        )
    return (shard_ids, summary_id) if summary_id is not None else None


def _queue_shards(ctx: JobContext, evaluation_id: int, shards: int, device: str | None) -> tuple[list[int], int]:
    """Queue the shard jobs (after this one) and the summary job (after them), in one transaction; a shard carries
    the evaluation's device, so that it needs a GPU worker when the evaluation asked for one."""
    with ctx.queue_jobs() as submit:
        shard_ids = [
            submit(
                "evaluate_rollouts",
                {"evaluation_id": evaluation_id, "shard": i, "shards": shards, "device": device},
                [ctx.job_id],
            )
            for i in range(shards)
        ]
        return shard_ids, submit("summarize_evaluation", {"evaluation_id": evaluation_id}, shard_ids)


def run_shard(config: RolloutShardConfig, ctx: JobContext) -> ShardResult:
    """Roll out this shard's configurations that have no rollout row yet."""
    from ml.evaluation.rollouts import RolloutRecord, run_rollouts

    plan = evals.shard_plan(ctx.db, ctx.data_dir, config.evaluation_id, config.shard, config.shards)
    device = job_device(ctx, config.device or plan.device)
    todo = plan.todo
    ctx.log(f"shard {config.shard}/{config.shards}: {len(todo)} rollouts to run, {plan.done} already done")
    finished = 0

    def on_rollout(record: RolloutRecord) -> None:
        nonlocal finished
        evals.store_rollout(ctx.db, ctx.data_dir, plan, record)
        finished += 1
        ctx.progress(finished / max(len(todo), 1), f"{finished}/{len(todo)} rollouts")
        ctx.check()

    record_path = plan.record_path if plan.data_dir is not None else None
    # ctx.check between control steps too: a shard asked to stop (cancelled, worker shutting down) does so within
    # a step, not at the end of a rollout; the one it was in is run again from its seed.
    run_rollouts(
        plan.policy_path,
        plan.task,
        todo,
        record_path,
        plan.disturbances,
        on_rollout,
        plan.precision,
        device,
        between_steps=ctx.check,
    )
    return ShardResult(evaluation_id=config.evaluation_id, rollouts=finished, skipped=plan.done)


def run_summary(config: SummaryConfig, ctx: JobContext) -> evals.EvaluationSummary:
    """Aggregate the rollouts; write the success map (JSON and PNG) as artifacts."""
    return evals.summarize(ctx, config.evaluation_id)


KINDS = (
    JobKind(
        "evaluate",
        EvaluateConfig,
        EvaluateResult,
        run_evaluate,
        "Roll a trained policy out on the task's test configurations.",
    ),
    JobKind(
        "evaluate_rollouts",
        RolloutShardConfig,
        ShardResult,
        run_shard,
        "One shard of an evaluation's rollouts (queued by evaluate).",
        needs=renders,
    ),
    JobKind(
        "summarize_evaluation",
        SummaryConfig,
        evals.EvaluationSummary,
        run_summary,
        "Success rate, confidence interval and success map of an evaluation.",
    ),
)
