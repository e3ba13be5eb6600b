"""Correspondence heatmaps: click a pixel, see where that point is in other images.

Descriptor images are computed once per (model, episode, frame, camera) and kept in a bounded in-memory LRU and
on disk (`<data>/cache/descriptors/`), so a second click on the same images costs only the distance computation.
Pixels are in the recorded images' coordinates; the network runs at the size it was trained on, on the service's
device (`VMC_DEVICE`), and the descriptor images are kept on the CPU.
"""

from __future__ import annotations

import base64
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.db.engine import Database
from server.db.models import Artifact, Episode
from server.errors import ConflictError, InvalidInputError
from server.schemas.heatmaps import HeatmapRequest, HeatmapResponse, ImageRef, TargetResult

MEMORY_CACHE_IMAGES = 256
MEMORY_CACHE_FRAMES = 64  # recorded frames (rgb, depth, camera); reading them from the store is half a cached click
MODELS_KEPT = 2


@dataclass(frozen=True)
class _Frame:
    rgb: np.ndarray  # recorded size
    depth_mm: np.ndarray
    K: np.ndarray
    X_WC: np.ndarray


class HeatmapService:
    """Holds loaded models and cached descriptor images for one app process (thread-safe)."""

    def __init__(self, db: Database, data_dir: Path, device: str = "auto") -> None:
        """`device`: where the models run (auto, cpu, cuda, cuda:N), resolved when the first one is loaded."""
        self.db = db
        self.device = device
        self.data_dir = data_dir.resolve()
        self.cache_dir = self.data_dir / "cache" / "descriptors"
        self._models: OrderedDict[int, Any] = OrderedDict()
        self._images: OrderedDict[tuple[int, int, int, str], Any] = OrderedDict()
        self._frames: OrderedDict[tuple[Path, int, str], _Frame] = OrderedDict()
        self._lock = threading.Lock()
        self.stats = {"memory_hits": 0, "disk_hits": 0, "computed": 0}

    # -- lookups ---------------------------------------------------------------------------------------------
    def _model(self, artifact_id: int) -> Any:
        from ml.descriptors.model import DescriptorModelError, load_descriptor_model
        from ml.device import DeviceUnavailableError, resolve

        with self._lock:
            if artifact_id in self._models:
                self._models.move_to_end(artifact_id)
                return self._models[artifact_id]
        with self.db.read() as s:
            artifact = s.get(Artifact, artifact_id)
            if artifact is None or artifact.kind != "descriptor_model":
                raise InvalidInputError("model_artifact_id", f"no descriptor model artifact {artifact_id}")
            path = (self.data_dir / artifact.path).resolve()
        if not path.is_relative_to(self.data_dir):
            raise InvalidInputError("model_artifact_id", "artifact path outside the data folder")
        try:
            model = load_descriptor_model(path, resolve(self.device))
        except DescriptorModelError as exc:
            raise InvalidInputError("model_artifact_id", str(exc)) from exc
        except DeviceUnavailableError as exc:
            raise ConflictError(f"heatmaps run on VMC_DEVICE, which this server cannot use: {exc}") from None
        with self._lock:
            self._models[artifact_id] = model
            while len(self._models) > MODELS_KEPT:
                self._models.popitem(last=False)
        return model

    def _episode_path(self, episode_id: int, field: str) -> Path:
        with self.db.read() as s:
            episode = s.get(Episode, episode_id)
            if episode is None:
                raise InvalidInputError(f"{field}.episode_id", f"no episode {episode_id}")
            return self.data_dir / episode.store_path

    def _frame(self, ref: ImageRef, field: str) -> _Frame:
        from sim.episode_reader import EpisodeReader

        path = self._episode_path(ref.episode_id, field)
        key = (path, ref.frame, ref.camera)
        with self._lock:
            if key in self._frames:
                self._frames.move_to_end(key)
                return self._frames[key]
        try:
            reader = EpisodeReader(path)
        except (FileNotFoundError, ValueError) as exc:
            raise InvalidInputError(f"{field}.episode_id", f"episode {ref.episode_id} has no readable store") from exc
        if ref.camera not in reader.camera_names():
            raise InvalidInputError(f"{field}.camera", f"no camera {ref.camera!r}; have {reader.camera_names()}")
        if not 0 <= ref.frame < len(reader):
            raise InvalidInputError(f"{field}.frame", f"frame {ref.frame} outside 0..{len(reader) - 1}")
        p = f"cameras/{ref.camera}"
        f = reader.frame(ref.frame, [f"{p}/rgb", f"{p}/depth_mm", f"{p}/K", f"{p}/X_WC"])
        frame = _Frame(f[f"{p}/rgb"], f[f"{p}/depth_mm"], np.asarray(f[f"{p}/K"]), np.asarray(f[f"{p}/X_WC"]))
        if reader.attrs.get("complete"):  # a recording still being written may change; a complete one never does
            with self._lock:
                self._frames[key] = frame
                while len(self._frames) > MEMORY_CACHE_FRAMES:
                    self._frames.popitem(last=False)
        return frame

    def descriptor_image(self, artifact_id: int, ref: ImageRef, field: str = "source") -> tuple[Any, _Frame]:
        """The descriptor image (D, h, w) of `ref` at the model's size, from the caches when possible."""
        import torch

        frame = self._frame(ref, field)
        key = (artifact_id, ref.episode_id, ref.frame, ref.camera)
        with self._lock:
            if key in self._images:
                self._images.move_to_end(key)
                self.stats["memory_hits"] += 1
                return self._images[key], frame
        disk = self.cache_dir / str(artifact_id) / f"{ref.episode_id}_{ref.frame}_{ref.camera}.pt"
        des = None
        if disk.exists():
            try:
                des = torch.load(disk, weights_only=True).float()
                self.stats["disk_hits"] += 1
            except Exception:
                des = None
        if des is None:
            model = self._model(artifact_id)
            des = model.describe(_resized_rgb(frame.rgb, model.image_size))
            disk.parent.mkdir(parents=True, exist_ok=True)
            from sim.atomic_io import atomic_open

            with atomic_open(disk, "wb", fsync=False) as f:
                torch.save(des.half(), f)
            self.stats["computed"] += 1
        with self._lock:
            self._images[key] = des
            while len(self._images) > MEMORY_CACHE_IMAGES:
                self._images.popitem(last=False)
        return des, frame

    # -- the request -----------------------------------------------------------------------------------------
    def heatmaps(self, request: HeatmapRequest) -> HeatmapResponse:
        """Heatmaps of the source pixel's descriptor over every target, best matches and their 3D points."""
        from ml.descriptors.heatmaps import best_match, descriptor_at, heatmap, heatmap_overlay_png

        des_src, src_frame = self.descriptor_image(request.model_artifact_id, request.source, "source")
        h, w = src_frame.rgb.shape[:2]
        if not (0 <= request.source.u < w and 0 <= request.source.v < h):
            raise InvalidInputError("source.u", f"pixel ({request.source.u}, {request.source.v}) outside {w}x{h}")
        _, dh, dw = des_src.shape
        d = descriptor_at(des_src, _to_model_pixel(request.source.u, request.source.v, (w, h), (dw, dh)))
        results = []
        for i, target in enumerate(request.targets):
            des_t, frame = self.descriptor_image(request.model_artifact_id, target, f"targets.{i}")
            match = best_match(des_t, d)
            th, tw = frame.rgb.shape[:2]
            u, v = _to_image_pixel(match.uv, (des_t.shape[2], des_t.shape[1]), (tw, th))
            png = None
            if request.include_png:
                heat = heatmap(des_t, d, request.sigma)
                rgb_small = _resized_rgb_np(frame.rgb, (des_t.shape[2], des_t.shape[1]))
                png = base64.b64encode(heatmap_overlay_png(rgb_small, heat, match.uv)).decode()
            results.append(
                TargetResult(
                    **target.model_dump(),
                    best_u=u,
                    best_v=v,
                    distance=match.distance,
                    point_W=_point_W(frame, u, v),
                    overlay_png_base64=png,
                )
            )
        return HeatmapResponse(descriptor=[float(x) for x in d], targets=results)

    def descriptor_png(self, artifact_id: int, ref: ImageRef) -> bytes:
        """A false-colour picture of what the network sees."""
        import io

        from PIL import Image

        from ml.descriptors.heatmaps import descriptor_image_rgb

        des, _ = self.descriptor_image(artifact_id, ref)
        out = io.BytesIO()
        Image.fromarray(descriptor_image_rgb(des)).save(out, format="PNG")
        return out.getvalue()


def _to_model_pixel(u: int, v: int, image: tuple[int, int], model: tuple[int, int]) -> tuple[int, int]:
    return (
        min(model[0] - 1, int((u + 0.5) * model[0] / image[0])),
        min(model[1] - 1, int((v + 0.5) * model[1] / image[1])),
    )


def _to_image_pixel(uv: tuple[int, int], model: tuple[int, int], image: tuple[int, int]) -> tuple[int, int]:
    return (
        min(image[0] - 1, int((uv[0] + 0.5) * image[0] / model[0])),
        min(image[1] - 1, int((uv[1] + 0.5) * image[1] / model[1])),
    )


def _resized_rgb_np(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    if (rgb.shape[1], rgb.shape[0]) == size:
        return rgb
    return np.asarray(Image.fromarray(rgb).resize(size, Image.Resampling.BILINEAR))


def _resized_rgb(rgb: np.ndarray, size: tuple[int, int]) -> Any:
    import torch

    return torch.from_numpy(_resized_rgb_np(rgb, size).copy()).permute(2, 0, 1).float() / 255.0


def _point_W(frame: _Frame, u: int, v: int) -> list[float] | None:
    z = float(frame.depth_mm[v, u]) / 1000.0
    if z <= 0:
        return None
    p_C = np.linalg.inv(frame.K) @ np.array([u, v, 1.0]) * z
    p_W = frame.X_WC[:3, :3] @ p_C + frame.X_WC[:3, 3]
    return [float(x) for x in p_W]


_services: dict[int, HeatmapService] = {}


def service_for(db: Database, data_dir: Path, device: str = "auto") -> HeatmapService:
    """The process's heatmap service for this database (its models on `device`, the setting `VMC_DEVICE`)."""
    key = id(db)
    if key not in _services:
        _services[key] = HeatmapService(db, data_dir, device)
    return _services[key]
