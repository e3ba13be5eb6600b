"""What the viser inspection tools offer to choose from: descriptor models and recorded episodes."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import select

from server.db.engine import Database
from server.db.models import Artifact, Episode, EpisodeStatus, Job, Task


@dataclass(frozen=True)
class ModelChoice:
    artifact_id: int
    label: str  # what a dropdown shows


@dataclass(frozen=True)
class EpisodeChoice:
    episode_id: int
    task: str
    source: str
    frame_count: int
    store_path: str
    label: str


def descriptor_models(db: Database) -> list[ModelChoice]:
    """Every `descriptor_model` artifact, newest first, labelled with its job and task."""
    out: list[ModelChoice] = []
    with db.read() as s:
        rows = s.execute(
            select(Artifact, Job)
            .outerjoin(Job, Artifact.job_id == Job.id)
            .where(Artifact.kind == "descriptor_model")
            .order_by(Artifact.id.desc())
        ).all()
        for artifact, job in rows:
            config = dict(artifact.meta.get("config") or {})
            task = (job.config.get("task") if job is not None else None) or config.get("task") or "?"
            size = config.get("image_size")
            size_text = f" {size[0]}x{size[1]}" if isinstance(size, list) and len(size) == 2 else ""
            job_text = f"job {job.id}" if job is not None else "no job"
            out.append(ModelChoice(artifact.id, f"#{artifact.id} {task}{size_text} ({job_text})"))
    return out


def recorded_episodes(db: Database, limit: int = 500) -> list[EpisodeChoice]:
    """Complete (or recovered) episodes with frames, newest first (with or without camera images)."""
    out: list[EpisodeChoice] = []
    with db.read() as s:
        rows = s.execute(
            select(Episode, Task.name)
            .join(Task, Episode.task_id == Task.id)
            .where(Episode.status.in_([EpisodeStatus.complete, EpisodeStatus.recovered]), Episode.frame_count > 0)
            .order_by(Episode.id.desc())
            .limit(limit)
        ).all()
        for episode, task in rows:
            outcome = "" if episode.success is None else (" ok" if episode.success else " failed")
            out.append(
                EpisodeChoice(
                    episode.id,
                    task,
                    episode.source.value,
                    episode.frame_count,
                    episode.store_path,
                    f"#{episode.id} {task} {episode.source.value} {episode.split.value}{outcome}",
                )
            )
    return out


def task_config(db: Database, task: str) -> dict[str, object]:
    """The stored config of task `task` (what `Scenario(task=...)` takes)."""
    with db.read() as s:
        row = s.scalars(select(Task).where(Task.name == task)).one()
        return dict(row.config)
