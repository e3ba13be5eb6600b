"""ORM models, one file per table; importing this package registers them all on `Base.metadata`."""

from server.db.models.artifact import Artifact
from server.db.models.bench_run import BenchRun
from server.db.models.enums import (
    EpisodeSource,
    EpisodeSplit,
    EpisodeStatus,
    JobStatus,
    TaskKind,
)
from server.db.models.episode import Episode
from server.db.models.evaluation import Evaluation
from server.db.models.installation import Installation
from server.db.models.job import Job
from server.db.models.job_dependency import JobDependency
from server.db.models.metric import Metric
from server.db.models.rollout import Rollout
from server.db.models.session import BrowserSession
from server.db.models.task import Task
from server.db.models.worker import WorkerProcess

__all__ = [
    "Artifact",
    "BenchRun",
    "BrowserSession",
    "Episode",
    "EpisodeSource",
    "EpisodeSplit",
    "EpisodeStatus",
    "Evaluation",
    "Installation",
    "Job",
    "JobDependency",
    "JobStatus",
    "Metric",
    "Rollout",
    "Task",
    "TaskKind",
    "WorkerProcess",
]
