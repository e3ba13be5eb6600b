"""`ensemble_policy`: several trained policies as one, their actions averaged (see ml/policies/ensemble.py).

The ensemble is a `policy` artifact like any other: `evaluate` takes its job or artifact id. Its metadata carry the
first member's config (the task, the camera, the representation) and every member's job, artifact and seed.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

from ml.device import DESCRIPTION as DEVICE_DESCRIPTION
from ml.device import DeviceSpec
from server.errors import InvalidInputError
from server.jobs.training_support import job_device
from server.queue.context import JobContext
from server.queue.kinds import JobKind, JobResult
from server.schemas.common import DbId
from server.services import artifacts as artifact_service

FIELD = "config.policy_job_ids"


class EnsembleConfig(BaseModel):
    """Which trained policies to combine."""

    model_config = ConfigDict(extra="forbid")

    policy_job_ids: list[DbId] = Field(
        min_length=2, max_length=32, description="train_policy jobs whose policies to average (2 to 32, each once)."
    )
    method: str | None = Field(default=None, max_length=100, description="Label in tables (default: derived).")
    device: DeviceSpec | None = Field(default=None, description=DEVICE_DESCRIPTION)

    @field_validator("policy_job_ids")
    @classmethod
    def _distinct(cls, ids: list[int]) -> list[int]:
        if len(set(ids)) != len(ids) or min(ids) < 1:
            raise ValueError("name each policy job once, by its id (>= 1)")
        return ids


def ensemble_method(methods: list[str]) -> str:
    """`dd_2d/mlp` x 3 -> `dd_2d[ensemble-3]/mlp`; members of different methods are joined with '+'."""
    distinct = list(dict.fromkeys(methods))
    name = distinct[0] if len(distinct) == 1 else "+".join(distinct)
    base, slash, policy = name.rpartition("/")
    return f"{base}[ensemble-{len(methods)}]/{policy}" if slash and len(distinct) == 1 else f"{name}[ensemble]"


class EnsembleMember(JobResult):
    policy_job_id: int
    policy_artifact_id: int
    seed: int | None
    method: str | None


class EnsembleResult(JobResult):
    """The ensemble, registered as a policy artifact, and its members."""

    policy_artifact_id: int
    model_path: str
    method: str
    members: list[EnsembleMember]


def run(config: EnsembleConfig, ctx: JobContext) -> EnsembleResult:
    """Check that the members see the same inputs; write the ensemble file; register it as a policy."""
    from ml.policies.ensemble import save_ensemble
    from ml.policies.runtime import PolicyFileError

    device = job_device(ctx, config.device)  # the members are loaded there to be checked
    members = []
    with ctx.db.read() as s:
        for job_id in config.policy_job_ids:
            artifact, path = artifact_service.job_artifact(s, ctx.data_dir, job_id, "policy", FIELD)
            members.append((job_id, artifact.id, path, dict(artifact.meta)))
    ctx.job_dir.mkdir(parents=True, exist_ok=True)
    target = ctx.job_dir / "ensemble.json"
    try:
        save_ensemble([path for _, _, path, _ in members], target, device)
    except PolicyFileError as exc:
        raise InvalidInputError(FIELD, str(exc)) from None
    method = config.method or ensemble_method([str(meta.get("method", "policy")) for *_, meta in members])
    listed = [
        EnsembleMember(
            policy_job_id=job_id, policy_artifact_id=artifact_id, seed=meta.get("seed"), method=meta.get("method")
        )
        for job_id, artifact_id, _, meta in members
    ]
    # The demonstrations any member trained on: the success map draws them as training configurations.
    trained_on = sorted({int(i) for *_, meta in members for i in meta.get("train_episode_ids", [])})
    meta = {
        "config": members[0][3].get("config", {}),
        "method": method,
        "ensemble": [m.model_dump(mode="json") for m in listed],
        "train_episode_ids": trained_on,
    }
    artifact_id = ctx.add_artifact("policy", target, meta)
    ctx.log(f"ensemble of {len(members)} policies (jobs {config.policy_job_ids}): {method}")
    return EnsembleResult(policy_artifact_id=artifact_id, model_path=str(target), method=method, members=listed)


KIND = JobKind(
    "ensemble_policy",
    EnsembleConfig,
    EnsembleResult,
    run,
    "Average the actions of several trained policies (one policy).",
)
