"""The configs of the job kinds the CLI builds flags from (`server/cli_flags.py`): recording demonstrations and
evaluating a policy. They import nothing heavy, so `vmc` starts quickly; the kinds themselves are in server/jobs/."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from ml.device import DESCRIPTION as DEVICE_DESCRIPTION
from ml.device import DeviceSpec
from server.schemas.common import MAX_ID, DbId
from sim.scenario import ImageSize

MAX_SHARDS = 64


class GenerateDemosConfig(BaseModel):
    """Which demonstrations to record."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    task: str = Field(default="reach_tr", min_length=1, max_length=100, description="Task name.")
    episodes: int = Field(default=10, ge=1, le=10_000)
    split: Literal["train", "test"] = "train"
    seed: int = Field(default=0, ge=0, le=MAX_ID - 10_000, description="Episode i uses seed + i.")
    resolution: ImageSize | None = Field(default=None, description="(width, height) of both cameras, 16..4096 each.")
    disturbances: bool | None = Field(default=None, description="Override the task's disturbances on/off.")
    render: bool = Field(default=True, description="Record camera images (False: robot and object state only).")
    parallel_render: bool = Field(default=True, description="Render each camera in its own process.")
    hold_after_done_s: float = Field(
        default=2.0, ge=0, le=600, description="Keep recording this long once the expert is done (holding still)."
    )
    to_time_limit: bool = Field(
        default=False,
        description="Record each demonstration to the task's time limit, pushed through the whole disturbance "
        "window as an evaluation is, so the expert's recoveries after reaching the goal are in the data.",
    )
    execution_noise_m: float = Field(
        default=0.0,
        ge=0,
        le=0.02,
        description="Standard deviation (per axis, metres) of noise added to each executed step while the expert's "
        "own step is recorded: the demonstrations show corrections from beside the expert's path (DART).",
    )
    execution_noise_deg: float = Field(
        default=0.0, ge=0, le=5, description="The same for the hand's rotation (degrees per axis)."
    )


class EvaluateConfig(BaseModel):
    """Which policy, how many test configurations, how to spread them."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    policy_job_id: DbId | None = Field(default=None, description="train_policy job whose policy to evaluate.")
    policy_artifact_id: DbId | None = Field(default=None, description="Or the policy artifact itself.")
    task: str | None = Field(default=None, max_length=100, description="Default: the task the policy learned.")
    rollouts: int = Field(default=50, ge=1, le=10_000, description="Test configurations (uniform test split).")
    seed: int = Field(
        default=1000, ge=0, le=MAX_ID - 10_000, description="Configuration i and its pushes use seed + i."
    )
    shards: int = Field(default=0, ge=0, le=MAX_SHARDS, description="Parallel shard jobs (0: one per local worker).")
    disturbances: bool | None = Field(default=None, description="Override the task's pushes on/off.")
    record: bool = Field(default=True, description="Record each rollout as an episode for replay.")
    precision: Literal["float32", "bfloat16", "int8"] = Field(
        default="float32",
        description="How a frozen descriptor network runs in the loop: float32, bfloat16, or its int8 copy "
        "(written beside the policy when it was trained).",
    )
    method: str | None = Field(default=None, max_length=100, description="Label in tables (default: the policy's).")
    device: DeviceSpec | None = Field(default=None, description=DEVICE_DESCRIPTION)
