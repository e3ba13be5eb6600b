"""Job lineage: the jobs a job came from and the jobs that came from it, as a small graph.

Edges come from three places: declared dependencies (`depends_on`), config fields naming another job
(`demos_job_id`, `descriptor_job_id`, `policy_job_id`, ...; an `evaluation_id` names the evaluation's job), and
jobs a handler queued (`shard_job_ids`, `summary_job_id` in its result).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Evaluation, Job, JobDependency
from server.services import jobs

MAX_NODES = 200


def _job_fields(config: dict[str, Any], prefix: str = "config.") -> list[tuple[int, str]]:
    """(job id, field) of every `*_job_id` of a config, those of its nested objects (a representation's) too."""
    out = []
    for key, value in sorted(config.items()):
        if key.endswith("_job_id") and isinstance(value, int):
            out.append((value, f"{prefix}{key}"))
        elif isinstance(value, dict):
            out += _job_fields(value, f"{prefix}{key}.")
    return out


def _config_parents(session: Session, job: Job) -> list[tuple[int, str]]:
    out = _job_fields(job.config)
    for key, value in sorted(job.config.items()):
        if key == "evaluation_id" and isinstance(value, int):
            evaluation = session.get(Evaluation, value)
            if evaluation is not None and evaluation.job_id is not None and evaluation.job_id != job.id:
                out.append((evaluation.job_id, "config.evaluation_id"))
    return out


def _edges_of(session: Session, job: Job) -> set[tuple[int, int, str]]:
    """Every (parent, child, via) edge touching `job` that can be found from it."""
    edges = {
        (parent_id, child_id, "depends_on")
        for parent_id, child_id in session.execute(
            select(JobDependency.parent_id, JobDependency.job_id).where(
                (JobDependency.job_id == job.id) | (JobDependency.parent_id == job.id)
            )
        )
    }
    edges |= {(parent_id, job.id, via) for parent_id, via in _config_parents(session, job)}
    edges |= {(job.id, child_id, "queued") for child_id in jobs.spawned_ids(job)}
    return edges


def _walk(session: Session, start: Job, upward: bool, seen: dict[int, Job], edges: set[tuple[int, int, str]]) -> None:
    """Follow edges from `start` towards its ancestors (`upward`) or its descendants."""
    todo = [start]
    while todo and len(seen) < MAX_NODES:
        job = todo.pop()
        for edge in _edges_of(session, job):
            parent_id, child_id, _via = edge
            if (child_id if upward else parent_id) != job.id:
                continue
            edges.add(edge)
            other_id = parent_id if upward else child_id
            if other_id in seen:
                continue
            other = session.get(Job, other_id)
            if other is not None:
                seen[other_id] = other
                todo.append(other)


def lineage(session: Session, job_id: int) -> dict[str, Any]:
    """Ancestors and descendants of `job_id`: nodes (id, kind, status, state, progress, message) and edges
    (parent, child, via)."""
    job = jobs.get(session, job_id)
    seen: dict[int, Job] = {job_id: job}
    edges: set[tuple[int, int, str]] = set()
    _walk(session, job, True, seen, edges)
    _walk(session, job, False, seen, edges)
    for other in list(seen.values()):  # edges between the nodes found that the walks did not follow
        edges |= _edges_of(session, other)
    found = sorted(seen.values(), key=lambda j: j.id)
    work = jobs.work_of(session, found)
    nodes = [
        {
            "id": j.id,
            "kind": j.kind,
            "status": j.status.value,
            "state": jobs.state_of(j, work.get(j.id)).value,
            "progress": j.progress,
            "message": j.message,
        }
        for j in found
    ]
    kept = sorted((p, c, v) for p, c, v in edges if p in seen and c in seen)
    return {
        "job_id": job_id,
        "nodes": nodes,
        "edges": [{"parent": p, "child": c, "via": v} for p, c, v in kept],
        "truncated": len(seen) >= MAX_NODES,
    }
