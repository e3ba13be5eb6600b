"""`count`: counts to N with a checkpoint per step; checks that workers, leases and resume work."""

from __future__ import annotations

import time
from functools import partial

from pydantic import BaseModel, ConfigDict, Field

from server.queue.context import JobContext
from server.queue.kinds import JobKind, JobResult


class CountConfig(BaseModel):
    """Count from 0 to `steps`, sleeping `step_seconds` per step."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    steps: int = Field(default=10, ge=0, le=1_000_000)
    step_seconds: float = Field(default=0.0, ge=0, le=60)
    checkpoint_every: int = Field(default=1, ge=1, le=1_000_000)
    fail_at_step: int | None = Field(
        default=None, ge=0, le=1_000_000, description="Raise an error at this step (testing)."
    )


class CountResult(JobResult):
    counted: int = Field(description="The step counted to.")
    resumed_from: int = Field(description="The step this attempt started from (0: no checkpoint).")


def run(config: CountConfig, ctx: JobContext) -> CountResult:
    """Count, checkpointing every `checkpoint_every` steps, resuming from the newest checkpoint."""
    latest = ctx.load_checkpoint()
    start = int(latest["step"]) if latest else 0
    if latest:
        ctx.log(f"resuming from checkpoint at step {start}")
    for step in range(start, config.steps):
        ctx.check(checkpoint=partial(dict, step=step))
        if config.fail_at_step is not None and step == config.fail_at_step:
            raise RuntimeError(f"asked to fail at step {step}")
        time.sleep(config.step_seconds)
        if (step + 1) % config.checkpoint_every == 0:
            ctx.save_checkpoint(step + 1, {"step": step + 1})
        ctx.metric(step, "count", float(step + 1))
        ctx.progress((step + 1) / max(config.steps, 1), f"step {step + 1}/{config.steps}")
    return CountResult(counted=config.steps, resumed_from=start)


KIND = JobKind(
    "count", CountConfig, CountResult, run, "Count to N with checkpoints: a health check for workers and resume."
)
