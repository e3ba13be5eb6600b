"""What the pages show of an episode: PNG frames (thumbnails) and the replay summary with keypoints in pixels.

The arrays come from the episode store; nothing here writes. Policy keypoints recorded under `policy/keypoints`
are either (P, 2) in [-1, 1] over the policy camera's image (2D representations) or (P, 3) world points
(3D representations); both are turned into (u, v) pixels of the recorded cameras for drawing. The policy of a
rollout is named by its artifact id (from the rollout's evaluation), never by the file path the episode recorded.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import Evaluation, Rollout
from server.errors import InvalidInputError, NotFoundError
from server.services.jobs import hide_server_paths, server_roots
from sim.episode_format import EpisodeFormatError, partial_path_for
from sim.episode_reader import EpisodeReader

KEYPOINTS_KEY = "policy/keypoints"  # as written by ml.evaluation.rollouts (not imported: it pulls in torch)
KEYPOINT_CAMERAS_ATTR = "keypoint_cameras"  # as written by ml.evaluation.rollouts: the 2D keypoints' cameras, in order
SUMMARY_ATTRS = (
    "task",
    "source",
    "split",
    "seed",
    "success",
    "termination",
    "translation_error_m",
    "rotation_error_deg",
    "object_config",
    "control_rate_hz",
)  # not "policy": older rollouts recorded the policy file's absolute path there


def open_episode(data_dir: Path, store_path: str) -> EpisodeReader:
    """The episode's reader (the finalized group, else the one still being written); missing is 404."""
    root = data_dir.resolve()
    final = (root / store_path).resolve()
    if not final.is_relative_to(root):
        raise NotFoundError("episode store", repr(store_path))
    for path in (final, partial_path_for(final)):
        if path.exists():
            try:
                return EpisodeReader(path)
            except (FileNotFoundError, EpisodeFormatError):
                break
    raise NotFoundError("episode store", repr(store_path))


def _has(reader: EpisodeReader, key: str) -> bool:
    return key in set(reader.keys())


def _camera(reader: EpisodeReader, camera: str) -> str:
    if camera not in reader.camera_names():
        known = ", ".join(reader.camera_names()) or "none"
        raise InvalidInputError("camera", f"the episode has no images of camera {camera!r} (cameras: {known})", "query")
    return camera


def frame_png(reader: EpisodeReader, camera: str, frame: int, width: int | None = None) -> bytes:
    """PNG of `camera`'s RGB image at `frame` (negative counts from the end), scaled down to `width` if given."""
    key = f"cameras/{_camera(reader, camera)}/rgb"
    if not -reader.frame_count <= frame < reader.frame_count:
        raise InvalidInputError("frame", f"frame {frame} is outside the episode's {reader.frame_count} frames", "query")
    rgb = reader.frame(frame, [key])[key]  # (H, W, 3) uint8
    image = Image.fromarray(np.ascontiguousarray(rgb[..., :3]).astype(np.uint8))
    if width is not None and width < image.width:
        image = image.resize((width, max(1, round(image.height * width / image.width))), Image.Resampling.BILINEAR)
    out = io.BytesIO()
    image.save(out, format="PNG", optimize=False, compress_level=3)
    return out.getvalue()


def _project(points_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    """(P, 3) world points -> (P, 2) pixels; points behind the camera become NaN."""
    X_CW = np.linalg.inv(X_WC)
    p_C = points_W @ X_CW[:3, :3].T + X_CW[:3, 3]  # (P, 3)
    z = p_C[:, 2:3]
    uv = (p_C @ K.T)[:, :2] / np.where(z > 1e-9, z, np.nan)
    return uv


def _camera_size(reader: EpisodeReader, camera: str) -> tuple[int, int] | None:
    """(width, height) of `camera`'s images, from the episode's attrs or its first frame; None with no frames."""
    spec = dict(reader.attrs.get("cameras") or {}).get(camera)
    if isinstance(spec, dict) and "width" in spec and "height" in spec:
        return int(spec["width"]), int(spec["height"])
    if reader.frame_count == 0:
        return None
    shape = reader.frame(0, [f"cameras/{camera}/rgb"])[f"cameras/{camera}/rgb"].shape
    return int(shape[1]), int(shape[0])


def keypoints_px(reader: EpisodeReader, cameras: dict[str, tuple[int, int]]) -> dict[str, list[Any]] | None:
    """Per camera, per frame, the policy keypoints as [[u, v] | None, ...]; None when none were recorded."""
    if not _has(reader, KEYPOINTS_KEY) or reader.frame_count == 0:
        return None
    points = reader.array(KEYPOINTS_KEY).astype(np.float64)  # (T, P, 2) or (T, P, 3)
    owners = [str(c) for c in reader.attrs.get(KEYPOINT_CAMERAS_ATTR) or []]
    out: dict[str, list[Any]] = {}
    for camera, (width, height) in cameras.items():
        if points.shape[-1] == 2:
            if owners:  # 2D keypoints in equal shares, one per camera, in the order named
                if camera not in owners:
                    continue
                share, i = points.shape[1] // len(owners), owners.index(camera)
                mine = points[:, i * share : (i + 1) * share]
            elif len(cameras) != 1:
                continue  # an older rollout: 2D keypoints belong to the policy's camera, the only one it recorded
            else:
                mine = points
            size = np.array([width, height], dtype=np.float64)
            uv = (mine + 1.0) / 2.0 * size - 0.5  # (T, P, 2)
        else:
            K_all = reader.array(f"cameras/{camera}/K")
            X_all = reader.array(f"cameras/{camera}/X_WC")
            uv = np.stack([_project(points[t], K_all[t], X_all[t]) for t in range(reader.frame_count)])
        out[camera] = [
            [None if not np.isfinite(p).all() else [round(float(p[0]), 2), round(float(p[1]), 2)] for p in frame]
            for frame in uv
        ]
    return out


def keypoints_unit(reader: EpisodeReader) -> list[Any] | None:
    """2D policy keypoints in [-1, 1] per frame, for an episode with no images to draw them on."""
    if not _has(reader, KEYPOINTS_KEY) or reader.frame_count == 0:
        return None
    points = reader.array(KEYPOINTS_KEY).astype(np.float64)  # (T, P, 2) or (T, P, 3)
    if points.shape[-1] != 2:
        return None
    rounded: list[Any] = np.round(points, 4).tolist()
    return rounded


def rollout_of(session: Session, episode_id: int) -> dict[str, int | None]:
    """The evaluation and policy artifact of the rollout that recorded `episode_id` (None for other episodes)."""
    row = session.execute(
        select(Rollout.evaluation_id, Evaluation.policy_artifact_id)
        .join(Evaluation, Evaluation.id == Rollout.evaluation_id)
        .where(Rollout.episode_id == episode_id)
        .limit(1)
    ).first()
    return {"evaluation_id": row[0] if row else None, "policy_artifact_id": row[1] if row else None}


def replay(reader: EpisodeReader, data_dir: Path) -> dict[str, Any]:
    """What the in-page replay needs: frame count, times, cameras and their sizes, keypoints in pixels, outcome
    (attrs with no server path in them)."""
    sizes = {c: _camera_size(reader, c) for c in reader.camera_names()}
    cameras = {c: size for c, size in sizes.items() if size is not None}
    times = reader.array("time").astype(float).ravel().tolist() if _has(reader, "time") else []
    attrs = reader.attrs
    return {
        "frame_count": reader.frame_count,
        "time_s": [round(t, 4) for t in times],
        "cameras": [{"name": c, "width": w, "height": h} for c, (w, h) in cameras.items()],
        "keypoints": keypoints_px(reader, cameras) if reader.frame_count and cameras else None,
        "keypoints_unit": keypoints_unit(reader) if not cameras else None,
        "has_keypoints": _has(reader, KEYPOINTS_KEY),
        "complete": bool(attrs.get("complete", False)),
        "attrs": hide_server_paths({k: attrs[k] for k in SUMMARY_ATTRS if k in attrs}, server_roots(data_dir)),
    }
