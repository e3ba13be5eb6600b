"""What the evaluation pages show: the success map (computed from the rollout rows, so it grows while an
evaluation runs) and the method comparison table (one row per evaluation, like the paper's Table I)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Evaluation, Task
from server.errors import NotFoundError
from server.services import evaluations
from server.services.policy_evaluations import success_map_points


def success_map(session: Session, evaluation_id: int) -> dict[str, Any]:
    """The success map of an evaluation in the format of `ml.evaluation.success_map.success_map_data`, each point
    with its rollout id, episode id (the recording, if any) and termination."""
    from ml.evaluation.intervals import wilson_interval
    from ml.evaluation.success_map import success_map_data
    from sim.tasks import TaskConfig

    evaluation = evaluations.get(session, evaluation_id)
    task = session.get(Task, evaluation.task_id)
    if task is None:
        raise NotFoundError("task", evaluation.task_id)
    rows, rollouts, train_configs = success_map_points(session, evaluation, TaskConfig.model_validate(task.config))
    data = success_map_data(task.name, rollouts, train_configs)
    for point, row in zip(data["points"], rows, strict=True):
        point.update(rollout_id=row.id, episode_id=row.episode_id, termination=row.termination)
    successes = sum(r.success for r in rows)
    data.update(
        evaluation_id=evaluation_id,
        method=evaluation.method,
        status=str(evaluation.config.get("status", "done")),
        ci95=list(wilson_interval(successes, len(rows))),
    )
    return data


def comparison(session: Session, task_id: int | None = None) -> dict[str, Any]:
    """One row per evaluation (newest first): task, method, success rate with its 95 % Wilson interval, rollouts."""
    from ml.evaluation.intervals import wilson_interval

    query = select(Evaluation, Task.name).join(Task, Task.id == Evaluation.task_id)
    if task_id is not None:
        query = query.where(Evaluation.task_id == task_id)
    rows = []
    for evaluation, task_name in session.execute(query.order_by(Evaluation.id.desc())).all():
        cfg = evaluation.config
        rows.append(
            {
                "evaluation_id": evaluation.id,
                "task": task_name,
                "method": evaluation.method,
                "job_id": evaluation.job_id,
                "policy_job_id": cfg.get("policy_job_id"),
                "status": str(cfg.get("status", "done")),
                "rollouts": evaluation.rollout_count,
                "successes": evaluation.success_count,
                "success_rate": evaluation.success_rate,
                "ci95": list(wilson_interval(evaluation.success_count, evaluation.rollout_count))
                if evaluation.rollout_count
                else None,
                "created_at": evaluation.created_at.isoformat(),
            }
        )
    return {"task_id": task_id, "rows": rows, "count": len(rows)}
