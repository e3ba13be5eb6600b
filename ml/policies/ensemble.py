"""An ensemble of trained policies as one policy: a JSON file naming its members' policy files.

Members trained on the same demonstrations with different seeds (different descriptor sets, initial weights and batches)
make different mistakes; the runtime policy (`ml.policies.runtime.Policy`) averages their actions. They must see the
same inputs: the same camera(s) at the same resolution, the same object, the same control rate, and, for descriptor
keypoints, the same frozen descriptor network at the same resolution, so that the images and descriptor images are
computed once per decision for all of them. Each member file's SHA-256 is recorded: a member retrained or replaced after
the ensemble was made is refused.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ml.policies.data import camera_to_json
from ml.policies.runtime import PolicyFileError, PolicyModel, file_sha256, load_policy_model
from sim.atomic_io import atomic_write_bytes

if TYPE_CHECKING:
    import torch

ENSEMBLE_FORMAT = "vmc-policy-ensemble"
ENSEMBLE_FORMAT_VERSION = 1
MAX_MEMBERS = 32


def _inputs(model: PolicyModel) -> dict[str, Any]:
    """What a member sees and how often it acts: members must agree on all of it."""
    cfg = model.config
    dd = cfg.descriptor_keypoints
    return {
        "camera": camera_to_json(model.camera),
        "second camera": None if model.second_camera is None else camera_to_json(model.second_camera),
        "object": model.object_name,
        "control rate": model.control_rate_hz,
        "policy": cfg.policy,
        "policy rate": cfg.lstm_rate_hz if cfg.policy == "lstm" else None,
        # load_policy_model has checked each member's descriptor model against its SHA-256: one file, one network.
        "descriptor model": None if model.descriptor_model_path is None else str(model.descriptor_model_path.resolve()),
        "descriptor resolution": dd.descriptor_resolution
        if dd is not None and model.descriptor_net is not None
        else None,
        "frozen descriptor network": model.descriptor_net is not None,
    }


def check_members(models: Sequence[PolicyModel], paths: Sequence[Path]) -> None:
    """Refuse members that do not see the same inputs, naming the first difference."""
    if not 2 <= len(models) <= MAX_MEMBERS:
        raise PolicyFileError(f"an ensemble needs 2 to {MAX_MEMBERS} policies, got {len(models)}")
    first = _inputs(models[0])
    for model, path in zip(models[1:], paths[1:], strict=True):
        other = _inputs(model)
        for key, value in first.items():
            if other[key] != value:
                raise PolicyFileError(
                    f"{path} differs from {paths[0]} in its {key} ({other[key]!r} against {value!r}); "
                    "the members of an ensemble must see the same inputs"
                )


def save_ensemble(member_paths: Sequence[Path], path: Path, device: str | torch.device = "cpu") -> list[PolicyModel]:
    """Check the member policy files and write the ensemble file atomically; returns the members, loaded onto
    `device`."""
    paths = [Path(p).resolve() for p in member_paths]
    if len(set(paths)) != len(paths):
        raise PolicyFileError("an ensemble names each policy once")
    models = [load_policy_model(p, device) for p in paths]
    check_members(models, paths)
    payload = {
        "format": ENSEMBLE_FORMAT,
        "format_version": ENSEMBLE_FORMAT_VERSION,
        "members": [{"path": str(p), "sha256": file_sha256(p)} for p in paths],
    }
    atomic_write_bytes(path, json.dumps(payload, indent=1).encode())
    return models


def is_ensemble_file(path: Path) -> bool:
    """Whether `path` is an ensemble file (JSON) rather than a policy file (a torch archive)."""
    try:
        with path.open("rb") as f:
            return f.read(1) == b"{"
    except OSError:
        return False


def load_ensemble_models(path: Path, device: str | torch.device = "cpu") -> list[PolicyModel]:
    """The members of an ensemble file on `device`, checked against their recorded SHA-256 and against each other."""
    try:
        payload = json.loads(path.read_text())
        members = payload["members"]
        if payload.get("format") != ENSEMBLE_FORMAT or not isinstance(members, list):
            raise ValueError("not an ensemble")
        entries = [(Path(m["path"]), str(m["sha256"])) for m in members]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PolicyFileError(f"{path} is not a readable policy ensemble: {exc}") from exc
    for member, sha in entries:
        if not member.is_file():
            raise PolicyFileError(f"the ensemble {path} names {member}, which is missing")
        if file_sha256(member) != sha:
            raise PolicyFileError(f"the policy {member} changed since the ensemble {path} was made")
    models = [load_policy_model(member, device) for member, _ in entries]
    check_members(models, [member for member, _ in entries])
    for model in models[1:]:
        model.descriptor_net = None  # the first member's copy describes the images for all of them
    return models
