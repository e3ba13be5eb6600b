"""The calibration file (`VMC_CALIBRATION_FILE`): per camera its intrinsics, distortion, pose and how well they fit.

```yaml
version: 1
cameras:
  left:                                    # the camera's name in the scenario (a serial number on a real rig)
    width: 640
    height: 480
    K: [[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]]
    distortion: [0.0, 0.0, 0.0, 0.0, 0.0]  # OpenCV's (k1, k2, p1, p2[, k3[, ...]])
    X_WC: [[...], [...], [...], [0.0, 0.0, 0.0, 1.0]]   # camera in world, 4x4, metres; camera z forward, y down
    X_EB: [[...], ...]                     # board in hand found with it (informative)
    date: 2026-12-22T10:00:00Z
    board: charuco 7x5, 24 mm squares, 18 mm DICT_4X4_50 markers
    views: {train: 9, heldout: 3, rejected: 0}
    residuals: {train_px: 0.08, heldout_px: 0.09, heldout_mm: 0.6}
```

`load_calibration` refuses a file that is not this (a matrix of the wrong shape, a pose that is not a rotation, a
missing field) with the file, the field and what is wrong.
"""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from sim.atomic_io import atomic_write_text
from sim.yaml_files import problems, read_yaml

ORTHONORMAL_TOLERANCE = 1e-6
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)  # what OpenCV's distortion model accepts
CameraKey = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=64)]


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used; the message names the file and the field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ViewCounts(_Model):
    """How many views fitted the calibration, how many were held out to check it, how many showed no board."""

    train: int = Field(ge=3)
    heldout: int = Field(ge=0)
    rejected: int = Field(default=0, ge=0)


class Residuals(_Model):
    """RMS reprojection error of the board's corners (pixels) on the fitted and the held-out views, and the RMS
    distance (mm) between each held-out corner where the hand puts it and where the camera sees it."""

    train_px: float = Field(ge=0)
    heldout_px: float | None = Field(default=None, ge=0)
    heldout_mm: float | None = Field(default=None, ge=0)


def _matrix(value: list[list[float]], rows: int, cols: int) -> np.ndarray:
    M = np.asarray(value, float)
    if M.shape != (rows, cols):
        raise ValueError(f"must be {rows}x{cols}, got shape {list(M.shape)}")
    return M


def _check_pose(value: list[list[float]]) -> list[list[float]]:
    X = _matrix(value, 4, 4)
    if not np.allclose(X[3], [0.0, 0.0, 0.0, 1.0], atol=ORTHONORMAL_TOLERANCE):
        raise ValueError(f"last row must be [0, 0, 0, 1], got {X[3].tolist()}")
    R = X[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=ORTHONORMAL_TOLERANCE) or np.linalg.det(R) < 0:
        raise ValueError("its 3x3 block must be a rotation (orthonormal, determinant +1)")
    return value


class CameraCalibration(_Model):
    """One camera's calibration."""

    width: int = Field(ge=1)
    height: int = Field(ge=1)
    K: list[list[float]]
    distortion: list[float]
    X_WC: list[list[float]]
    X_EB: list[list[float]] | None = None
    date: datetime
    board: str = ""
    views: ViewCounts
    residuals: Residuals

    @field_validator("K")
    @classmethod
    def _check_K(cls, value: list[list[float]]) -> list[list[float]]:
        K = _matrix(value, 3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"focal lengths K[0][0] and K[1][1] must be positive, got {K[0, 0]}, {K[1, 1]}")
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise ValueError("must be upper triangular with K[2] = [0, 0, 1]")
        return value

    @field_validator("distortion")
    @classmethod
    def _check_distortion(cls, value: list[float]) -> list[float]:
        if len(value) not in DISTORTION_LENGTHS:
            raise ValueError(f"must have {', '.join(map(str, DISTORTION_LENGTHS))} coefficients, got {len(value)}")
        return value

    @field_validator("X_WC", "X_EB")
    @classmethod
    def _check_poses(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        return None if value is None else _check_pose(value)

    def K_matrix(self) -> np.ndarray:
        """K as an array.  # (3, 3)"""
        return np.asarray(self.K, float)

    def distortion_vector(self) -> np.ndarray:
        """The distortion coefficients as an array."""
        return np.asarray(self.distortion, float)

    def X_WC_matrix(self) -> np.ndarray:
        """The camera's pose in the world.  # (4, 4)"""
        return np.asarray(self.X_WC, float)


class CalibrationFile(_Model):
    """The whole file: a format version and the cameras by name (or serial)."""

    version: Literal[1] = 1
    cameras: dict[CameraKey, CameraCalibration] = Field(min_length=1)


def parse_calibration(data: object, source: str = "<calibration>") -> CalibrationFile:
    """Validate a parsed YAML document as a `CalibrationFile`; errors name `source` and the field."""
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{source}: expected a mapping with `cameras:` at the top level")
    try:
        return CalibrationFile.model_validate(data)
    except ValidationError as exc:
        raise CalibrationFileError(f"{source}: {problems(exc)}") from exc


def load_calibration(path: str | Path) -> CalibrationFile:
    """Read and check a calibration file."""
    path = Path(path)
    return parse_calibration(read_yaml(path, CalibrationFileError), str(path))


def camera_poses(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(X_WC, K) of every camera in a calibration file, by name."""
    return {name: (cam.X_WC_matrix(), cam.K_matrix()) for name, cam in load_calibration(path).cameras.items()}


def dumps_calibration(calibration: CalibrationFile) -> str:
    """The file's YAML text: matrix rows on one line each, numbers as Python prints them (exact round trip)."""
    data = calibration.model_dump(mode="json", exclude_none=True)
    return yaml.dump(data, Dumper=_FlowRowsDumper, sort_keys=False, width=200)


def write_calibration(path: str | Path, calibration: CalibrationFile, overwrite: bool = False) -> Path:
    """Write the file atomically; an existing file is replaced only with `overwrite` (it is the user's)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --force to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, dumps_calibration(calibration))
    return path


class _FlowRowsDumper(yaml.SafeDumper):
    """Block style for mappings, flow style for lists of numbers (a matrix row, a distortion vector)."""


def _represent_list(dumper: yaml.SafeDumper, value: list[object]) -> yaml.Node:
    flow = all(isinstance(v, int | float) for v in value)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", value, flow_style=flow)


_FlowRowsDumper.add_representer(list, _represent_list)
