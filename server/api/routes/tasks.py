"""Task routes."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.api.deps import DbDep, Id, PageDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.db.models import TaskKind
from server.schemas.common import Page
from server.schemas.tasks import TaskCreate, TaskPublic, TaskUpdate
from server.services import tasks

router = APIRouter(prefix="/tasks", tags=["tasks"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY)


@router.get("")
def list_tasks(db: DbDep, paging: PageDep, kind: TaskKind | None = None) -> Page[TaskPublic]:
    with db.read() as s:
        rows, count = tasks.list_tasks(s, paging.offset, paging.limit, kind)
        return Page(data=[TaskPublic.model_validate(t) for t in rows], count=count)


@router.post("", status_code=status.HTTP_201_CREATED)
def create_task(db: DbDep, body: TaskCreate) -> TaskPublic:
    with db.write() as s:
        return TaskPublic.model_validate(tasks.create(s, body))


@router.get("/{task_id}")
def get_task(db: DbDep, task_id: Id) -> TaskPublic:
    with db.read() as s:
        return TaskPublic.model_validate(tasks.get(s, task_id))


@router.patch("/{task_id}")
def update_task(db: DbDep, task_id: Id, body: TaskUpdate) -> TaskPublic:
    with db.write() as s:
        return TaskPublic.model_validate(tasks.update(s, task_id, body))


@router.delete("/{task_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_task(db: DbDep, task_id: Id) -> Response:
    with db.write() as s:
        tasks.delete(s, task_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
