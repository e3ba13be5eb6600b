"""What `GET /api/v1/health` answers."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class ViserHealth(BaseModel):
    """The viser app's state as `vmc serve` supervises it."""

    status: Literal["running", "restarting", "failed", "off", "not_supervised"] = Field(
        description="running; restarting (down, waiting to start again); failed (it kept exiting at start and "
        "was given up); off (no viser port); not_supervised (this process does not run it)"
    )
    error: str | None = Field(default=None, description="Why it last exited (its exit code and error), if it did.")
    restarts: int = Field(default=0, description="How many times it was started again.")
    robot_fault: str | None = Field(
        default=None,
        description="Why the real robot (VMC_ROBOT=lcm) is not being commanded, until it is re-armed in the app.",
    )


class HealthPublic(BaseModel):
    """The app is up, its database answers; job counts by status; where the viser app is."""

    status: Literal["ok"]
    database: str
    jobs: dict[str, int]
    viser_url: str | None = Field(description="The viser app's address; null when there is none or it is down.")
    viser: ViserHealth
