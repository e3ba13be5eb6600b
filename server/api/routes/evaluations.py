"""Evaluation routes."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from server.api.deps import DbDep, Id, NameQuery, PageDep, SettingsDep
from server.api.errors import DECLARED_QUERY_ONLY, ERROR_RESPONSES
from server.schemas.common import Page
from server.schemas.evaluations import (
    ComparisonPublic,
    EvaluationCreate,
    EvaluationPublic,
    RolloutPublic,
    SuccessMapPublic,
)
from server.services import evaluation_views, evaluations

# `:int` keeps `/evaluations/comparison` from reaching the `/{evaluation_id}` routes (a DELETE there is a 405).
router = APIRouter(
    prefix="/evaluations", tags=["evaluations"], responses=ERROR_RESPONSES, dependencies=DECLARED_QUERY_ONLY
)


@router.get("")
def list_evaluations(
    db: DbDep, paging: PageDep, task_id: Id | None = None, method: NameQuery | None = None
) -> Page[EvaluationPublic]:
    with db.read() as s:
        rows, count = evaluations.list_evaluations(s, paging.offset, paging.limit, task_id=task_id, method=method)
        return Page(data=[EvaluationPublic.model_validate(e) for e in rows], count=count)


@router.post("", status_code=status.HTTP_201_CREATED)
def create_evaluation(db: DbDep, body: EvaluationCreate) -> EvaluationPublic:
    with db.write() as s:
        return EvaluationPublic.model_validate(evaluations.create(s, body))


@router.get("/comparison")
def compare_methods(db: DbDep, task_id: Id | None = None) -> ComparisonPublic:
    """The method comparison table: success rate with its 95 % Wilson interval per evaluation."""
    with db.read() as s:
        return ComparisonPublic.model_validate(evaluation_views.comparison(s, task_id))


@router.get("/{evaluation_id:int}")
def get_evaluation(db: DbDep, evaluation_id: Id) -> EvaluationPublic:
    with db.read() as s:
        return EvaluationPublic.model_validate(evaluations.get(s, evaluation_id))


@router.get("/{evaluation_id:int}/rollouts")
def list_rollouts(db: DbDep, evaluation_id: Id, paging: PageDep) -> Page[RolloutPublic]:
    with db.read() as s:
        rows, count = evaluations.rollouts(s, evaluation_id, paging.offset, paging.limit)
        return Page(data=[RolloutPublic.model_validate(r) for r in rows], count=count)


@router.delete("/{evaluation_id:int}", status_code=status.HTTP_204_NO_CONTENT)
def delete_evaluation(db: DbDep, settings: SettingsDep, evaluation_id: Id) -> Response:
    """Delete the evaluation, its rollouts and the episodes they recorded."""
    with db.write() as s:
        evaluations.delete(s, evaluation_id, settings.data_dir)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{evaluation_id:int}/success-map")
def success_map(db: DbDep, evaluation_id: Id) -> SuccessMapPublic:
    """One point per rollout (configuration, success, errors, rollout and episode ids), training configurations
    and their convex hull; computed from the rollouts stored so far."""
    with db.read() as s:
        return SuccessMapPublic.model_validate(evaluation_views.success_map(s, evaluation_id))
