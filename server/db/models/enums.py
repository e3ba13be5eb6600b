"""Enumerations stored as strings (VARCHAR + CHECK), shared by models and API schemas."""

from __future__ import annotations

from enum import StrEnum


class TaskKind(StrEnum):
    reach_t = "reach_t"
    reach_tr = "reach_tr"
    push_box = "push_box"
    push_plate = "push_plate"


class EpisodeStatus(StrEnum):
    recording = "recording"
    complete = "complete"
    recovered = "recovered"
    discarded = "discarded"


class EpisodeSource(StrEnum):
    teleop = "teleop"
    expert = "expert"
    policy = "policy"


class EpisodeSplit(StrEnum):
    train = "train"
    test = "test"


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"

    @property
    def finished(self) -> bool:
        return self in (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)
