"""Picked descriptor sets: descriptors clicked on a reference image, saved as a `descriptor_set` artifact.

The file is what `train_policy` reads for `descriptor_set_artifact_id` (server/jobs/train_policy.py):
JSON with `"descriptors": [[d_1...d_D], ...]` (P rows); the other fields say where they were picked.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.db.engine import Database
from server.db.models import Artifact
from server.errors import InvalidInputError
from server.services import artifacts
from sim.atomic_io import atomic_write_json

ARTIFACT_KIND = "descriptor_set"
FOLDER = "descriptor_sets"


@dataclass(frozen=True)
class PickedPoint:
    """One picked descriptor: where it was clicked (reference image pixels) and its value."""

    u: int
    v: int
    descriptor: list[float]  # (D,)


def save_descriptor_set(
    db: Database,
    data_dir: Path,
    model_artifact_id: int,
    reference: dict[str, Any],
    points: list[PickedPoint],
    name: str = "",
) -> int:
    """Write the picked set under `<data>/descriptor_sets/` and register it; returns the artifact id.

    Args:
        reference: the image the points were picked on: `episode_id`, `frame`, `camera`.
    """
    if not points:
        raise InvalidInputError("points", "pick at least one point first")
    dims = {len(p.descriptor) for p in points}
    if len(dims) != 1:
        raise InvalidInputError("points", f"descriptors of different lengths {sorted(dims)}")
    with db.read() as s:
        model = s.get(Artifact, model_artifact_id)
        if model is None or model.kind != "descriptor_model":
            raise InvalidInputError("model_artifact_id", f"no descriptor model artifact {model_artifact_id}")
        model_job_id = model.job_id
    root = data_dir.resolve()
    path = root / FOLDER / f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:8]}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "descriptors": [[float(x) for x in p.descriptor] for p in points],
        "pixels": [[p.u, p.v] for p in points],
        "reference": reference,
        "model_artifact_id": model_artifact_id,
        "descriptor_model_job_id": model_job_id,
        "name": name,
    }
    atomic_write_json(path, payload)
    meta = {k: v for k, v in payload.items() if k != "descriptors"}
    meta["count"] = len(points)
    meta["descriptor_dim"] = dims.pop()
    with db.write() as s:
        return artifacts.register(s, root, path, ARTIFACT_KIND, meta=meta).id


def load_descriptor_set(db: Database, data_dir: Path, artifact_id: int) -> dict[str, Any]:
    """The saved payload of descriptor set `artifact_id` (descriptors, pixels, reference, model)."""
    import json

    from server.services.artifacts import resolve_file

    with db.read() as s:
        artifact = s.get(Artifact, artifact_id)
        if artifact is None or artifact.kind != ARTIFACT_KIND:
            raise InvalidInputError("descriptor_set_artifact_id", f"no descriptor set artifact {artifact_id}")
        relative = artifact.path
    payload: dict[str, Any] = json.loads(resolve_file(data_dir, relative).read_text())
    return payload
