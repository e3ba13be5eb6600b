"""Tasks: create, list, update, delete, and the paper's four tasks at first start."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.db.models import Episode, Evaluation, Task, TaskKind
from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.schemas.tasks import TaskCreate, TaskUpdate
from server.services.paging import page
from sim.tasks import TaskConfig, paper_tasks


def get(session: Session, task_id: int) -> Task:
    task = session.get(Task, task_id)
    if task is None:
        raise NotFoundError("task", task_id)
    return task


def get_by_name(session: Session, name: str) -> Task:
    task = session.scalars(select(Task).where(Task.name == name)).first()
    if task is None:
        raise NotFoundError("task", repr(name))
    return task


def list_tasks(session: Session, offset: int, limit: int, kind: TaskKind | None = None) -> tuple[list[Task], int]:
    query = select(Task)
    if kind is not None:
        query = query.where(Task.kind == kind)
    return page(session, query, offset, limit, Task.id)


def _check_name_free(session: Session, name: str, task_id: int | None = None) -> None:
    other = session.scalars(select(Task.id).where(Task.name == name)).first()
    if other is not None and other != task_id:
        raise ConflictError(f"a task named {name!r} already exists (id {other})")


def resolved_config(kind: TaskKind, config: dict[str, Any]) -> dict[str, Any]:
    """`config` validated as the task kind's `TaskConfig` (its `kind` defaults to the task's), every default filled
    in; an invalid one is an input error naming `config.<field>`, so no row ever holds a task the app cannot run.
    An empty config is the paper's task of that kind."""
    if not config:
        paper = next(c for c, _ in paper_tasks().values() if c.kind == kind.value)
        return paper.model_dump(mode="json")
    given = config.get("kind", kind.value)
    if given != kind.value:
        raise InvalidInputError("config.kind", f"is {given!r} but the task's kind is {kind.value!r}")
    try:
        return TaskConfig.model_validate({**config, "kind": kind.value}).model_dump(mode="json")
    except ValidationError as exc:
        first = exc.errors()[0]
        raise InvalidInputError(".".join(str(p) for p in ("config", *first["loc"])), first["msg"]) from None


def create(session: Session, body: TaskCreate) -> Task:
    config = resolved_config(body.kind, body.config)
    _check_name_free(session, body.name)
    task = Task(name=body.name, kind=body.kind, config=config, description=body.description)
    session.add(task)
    try:
        session.flush()
    except IntegrityError as exc:  # a concurrent create won the race
        raise ConflictError(f"a task named {body.name!r} already exists") from exc
    return task


def update(session: Session, task_id: int, body: TaskUpdate) -> Task:
    task = get(session, task_id)
    config = None if body.config is None else resolved_config(task.kind, body.config)
    if body.name is not None:
        _check_name_free(session, body.name, task_id)
        task.name = body.name
    if config is not None:
        task.config = config
    if body.description is not None:
        task.description = body.description
    session.flush()
    return task


def delete(session: Session, task_id: int) -> None:
    task = get(session, task_id)
    used = session.scalars(select(Episode.id).where(Episode.task_id == task_id).limit(1)).first()
    used = used or session.scalars(select(Evaluation.id).where(Evaluation.task_id == task_id).limit(1)).first()
    if used is not None:
        raise ConflictError(f"task {task_id} has episodes or evaluations; delete those first")
    session.delete(task)


def seed_paper_tasks(session: Session) -> list[str]:
    """Create whichever of the paper's four tasks are missing; returns the names created."""
    created = []
    existing = set(session.scalars(select(Task.name)).all())
    for name, (config, description) in paper_tasks().items():
        if name in existing:
            continue
        session.add(
            Task(
                name=name,
                kind=TaskKind(config.kind),
                config=config.model_dump(mode="json"),
                description=description,
            )
        )
        created.append(name)
    return created
