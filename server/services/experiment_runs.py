"""The jobs of a Table I run: reuse a finished (or still running) job with the same config, else queue one; read
each planned cell back from its rows; the jobs still to run. `vmc experiment table1` drives it."""

from __future__ import annotations

from typing import Any

from server.db.engine import Database

# (task, method, seed, demos job, policy job, evaluate job)
PlannedCell = tuple[str, str, int, int, int, int]

# Fields that change where or how a job's work is spread, not what it measures: a finished cell is reused whatever
# number of shards its evaluation ran in and whatever device its networks ran on (results differ by float rounding;
# jobs queued before the field existed have none).
_NOT_IDENTITY = {"evaluate": frozenset({"shards"})}
_NOT_IDENTITY_OF_ANY = frozenset({"device"})


def _identity(kind: str, config: dict[str, Any]) -> dict[str, Any]:
    left_out = _NOT_IDENTITY.get(kind, frozenset()) | _NOT_IDENTITY_OF_ANY
    return {k: v for k, v in config.items() if k not in left_out}


def _stored(kind: str, config: dict[str, Any]) -> dict[str, Any]:
    """A config as a job of `kind` stores it today (a row stored in an older form, such as a flat train_policy
    config, reads as its current form); a config the model no longer reads as it is."""
    from server.errors import InvalidInputError
    from server.jobs.catalogue import BUILTIN

    try:
        return BUILTIN.get(kind).validate_config(config).model_dump(mode="json")
    except InvalidInputError:
        return config


def _evaluation_alive(session: Any, job: Any) -> bool:
    """An evaluate job whose shards and summary have not failed (done, or still on their way)."""
    from server.db.models import Job, JobStatus
    from server.jobs.evaluate import EvaluateResult

    result = EvaluateResult.model_validate(job.result) if job.result else None
    if result is None:
        return False  # a succeeded evaluate job without its shards: nothing to reuse
    for child_id in [*result.shard_job_ids, result.summary_job_id]:
        child = session.get(Job, child_id)
        if child is None or child.status in (JobStatus.failed, JobStatus.cancelled):
            return False
    return True


def reuse_or_submit(
    db: Database, kind: str, config: dict[str, Any], depends_on: list[int], counts: dict[str, int]
) -> int:
    """The newest job of `kind` with this resolved config that succeeded (or is still on its way), else a new one."""
    from sqlalchemy import select

    from server.db.models import Job, JobStatus
    from server.jobs.catalogue import BUILTIN
    from server.schemas.jobs import JobCreate
    from server.services import jobs

    wanted = _identity(kind, BUILTIN.get(kind).validate_config(config).model_dump(mode="json"))
    with db.read() as s:
        same = [
            j
            for j in s.scalars(select(Job).where(Job.kind == kind).order_by(Job.id.desc()))
            if _identity(kind, _stored(kind, j.config)) == wanted
        ]
        alive = [j for j in same if j.status not in (JobStatus.failed, JobStatus.cancelled)]
        if kind == "evaluate":
            alive = [j for j in alive if j.status is not JobStatus.succeeded or _evaluation_alive(s, j)]
        found = next((j for j in alive if j.status is JobStatus.succeeded), alive[0] if alive else None)
        if found is not None:
            counts["reused"] += 1
            return found.id
    counts["queued"] += 1
    with db.write() as s:
        return jobs.submit(s, JobCreate(kind=kind, config=config, depends_on=depends_on), BUILTIN).id


def requeue_lost(db: Database) -> None:
    """Put back in the queue the jobs of a run that was killed (lease expired), so that this run takes them up."""
    from server.db.base import utcnow
    from server.queue.leases import requeue_expired

    with db.write() as s:
        requeue_expired(db, s, utcnow())


def load_cells(db: Database, plan: list[PlannedCell]) -> list[Any]:
    """Each planned cell as a CellRun from its rows."""
    from server.db.models import Evaluation, Job
    from server.jobs.evaluate import EvaluateResult
    from server.services.experiment_table import cell_run

    runs = []
    with db.read() as s:
        for task, method, seed, demos_id, policy_id, evaluate_id in plan:
            evaluate = s.get(Job, evaluate_id)
            result = EvaluateResult.model_validate(evaluate.result) if evaluate and evaluate.result else None
            evaluation = s.get(Evaluation, result.evaluation_id) if result is not None else None
            children = [] if result is None else [s.get(Job, i) for i in [*result.shard_job_ids, result.summary_job_id]]
            demos, policy = s.get(Job, demos_id), s.get(Job, policy_id)
            found = [c for c in children if c is not None]
            runs.append(cell_run(task, method, seed, demos, policy, evaluate, evaluation, found))
    return runs


def jobs_to_run(db: Database, shared: list[int], plan: list[PlannedCell]) -> list[int]:
    """Every evaluation (its shards may be waiting) and each unfinished job of the plan; a finished demos,
    descriptor or policy job is left out, for its other dependants are not this table's."""
    from server.db.models import Job
    from server.job_runner import FINISHED

    ids = {*shared, *(row[4] for row in plan)}
    with db.read() as s:
        jobs = [s.get(Job, i) for i in sorted(ids)]
        unfinished = [j.id for j in jobs if j is not None and j.status not in FINISHED]
    return sorted({*unfinished, *(row[5] for row in plan)})
