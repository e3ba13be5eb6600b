"""Demonstrations as policy-training data: frames of many episodes, batches of frames or of 5 Hz windows.

Every frame keeps the hand pose, the global setpoint and the gripper widths, so the robot observation and the
action are recomputed per batch (with noise augmentation when asked). Which image arrays are loaded depends on
the representation (`needs`): ground-truth points, camera images, depth, or cached descriptor images.
Everything is held in memory: fine for the cpu preset's 160 x 120 images, not for hundreds of 640 x 480 episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ml.device import to_device
from ml.frames import scale_intrinsics
from ml.policies.config import NoiseConfig
from ml.policies.targets import actions_from_setpoints, perturb_hand, robot_observations
from sim.episode_reader import EpisodeReader
from sim.station import CameraSpec

# Batch fields a representation may ask for.
GT_3D, GT_2D, RGB, DEPTH, MASK, DES = "gt_3d", "gt_2d", "rgb", "depth_m", "mask", "des"
ROBOT = "robot"  # the cells of the descriptor images that see the robot (ml.correspondence.robot_cells)
Z = "z"  # the representation itself, precomputed when nothing in it is trained
SECOND = "second/"  # prefix of the second camera's fields (`second_camera`): "second/des", "second/robot"


def second_view(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """The second camera's fields of a batch, under their plain names."""
    return {name.removeprefix(SECOND): value for name, value in batch.items() if name.startswith(SECOND)}


class PolicyDataError(ValueError):
    """Episodes that cannot be used to train a policy."""


def normalize_uv(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (..., 2) -> [-1, 1] over the image (pixel centres at integer coordinates)."""
    size = np.array([width, height], dtype=np.float64)
    return (np.asarray(uv, np.float64) + 0.5) / size * 2.0 - 1.0


def camera_to_json(camera: CameraSpec) -> dict[str, object]:
    """The policy camera as stored in a policy file."""
    return {
        "name": camera.name,
        "K": camera.K.tolist(),
        "X_WC": camera.X_WC.tolist(),
        "size": [camera.width, camera.height],
    }


def camera_from_json(obj: dict[str, object]) -> CameraSpec:
    size = obj["size"]
    assert isinstance(size, list)
    return CameraSpec(str(obj["name"]), np.asarray(obj["K"], float), np.asarray(obj["X_WC"], float), *map(int, size))


def policy_camera(reader: EpisodeReader, camera: str | None, images: bool = True) -> str:
    """The camera a policy sees: `camera`, or the episode's first (of those with recorded images, unless `images`
    is False: gt_2d needs only the camera's geometry)."""
    names = reader.camera_names(images)
    if camera is None:
        if not names:
            raise PolicyDataError(f"episode {reader.path} has no cameras")
        return names[0]
    if camera not in names:
        raise PolicyDataError(f"episode {reader.path} has no camera {camera!r} (it has {names})")
    return camera


@dataclass
class PolicyEpisode:
    """One demonstration's arrays."""

    path: Path
    X_WE: np.ndarray  # (T, 4, 4)
    X_WE_cmd: np.ndarray  # (T, 4, 4)
    width_m: np.ndarray  # (T,)
    width_cmd_m: np.ndarray  # (T,)
    R_WE_start: np.ndarray  # (3, 3)
    camera: CameraSpec
    gt_3d: np.ndarray | None = None  # (T, P, 3) world frame
    gt_2d: np.ndarray | None = None  # (T, P, 2) in [-1, 1]
    rgb: np.ndarray | None = None  # (T, H, W, 3) uint8
    depth_m: np.ndarray | None = None  # (T, H, W) float32
    mask: np.ndarray | None = None  # (T, H, W) bool, the object's pixels (ground truth)
    des: np.ndarray | None = None  # (T, D, h, w) float32, coarse descriptor images
    robot: np.ndarray | None = None  # (T, h, w) bool, the cells of `des` that see the robot
    rgb_samples: np.ndarray | None = None  # (k, H, W, 3) uint8, a few frames kept once `rgb` is described
    second: PolicyEpisode | None = None  # the same episode seen by the second camera (`second_camera`)

    def __len__(self) -> int:
        return len(self.X_WE)


NO_CAMERA = "none"


def _resize_frames(images: np.ndarray, size: tuple[int, int], mode: str) -> np.ndarray:
    """(T, H, W[, C]) -> (T, h, w[, C]) at `size` = (width, height), in the image's dtype."""
    t = torch.from_numpy(np.ascontiguousarray(images)).float()
    t = t.permute(0, 3, 1, 2) if t.ndim == 4 else t[:, None]
    kwargs = {"align_corners": False, "antialias": True} if mode == "bilinear" else {}
    out = F.interpolate(t, size=(size[1], size[0]), mode=mode, **kwargs)
    out = out.permute(0, 2, 3, 1) if images.ndim == 4 else out[:, 0]
    if images.dtype == np.bool_:
        return out.numpy() > 0.5
    if np.issubdtype(images.dtype, np.integer):
        return out.round().clamp(0, np.iinfo(images.dtype).max).numpy().astype(images.dtype)
    return out.numpy().astype(images.dtype)


def _recorded_size(reader: EpisodeReader, cam: str) -> tuple[int, int]:
    """(width, height) `cam` recorded at: from the episode's attributes, or its first image."""
    recorded = reader.attrs.get("cameras", {}).get(cam)
    if recorded:
        return int(recorded["width"]), int(recorded["height"])
    rgb0 = reader.frame(0, [f"cameras/{cam}/rgb"])[f"cameras/{cam}/rgb"]
    return int(rgb0.shape[1]), int(rgb0.shape[0])


def load_policy_episode(
    path: Path, camera: str | None, needs: Collection[str], size: tuple[int, int] | None = None
) -> PolicyEpisode:
    """Read what a policy of the given needs trains on from one recorded episode.

    With `size` = (width, height), images are resized to it (intrinsics scaled to match). A policy that needs no
    camera (gt_3d) also trains on episodes recorded without images.
    """
    reader = EpisodeReader(path)
    if len(reader) < 2:
        raise PolicyDataError(f"episode {path} has {len(reader)} frame(s); a demonstration needs at least 2")
    if not ({GT_2D, RGB, DEPTH, MASK} & set(needs)) and camera is None:  # gt_3d: no camera involved
        info = CameraSpec(NO_CAMERA, np.eye(3), np.eye(4), 0, 0)
        cam, recorded = NO_CAMERA, (0, 0)
    else:
        cam = policy_camera(reader, camera, images=bool({RGB, DEPTH, MASK} & set(needs)))
        geometry = reader.camera_geometry(cam, 0)
        recorded = _recorded_size(reader, cam)
        info = CameraSpec(cam, geometry.K, geometry.X_WC, *recorded)
    resize = size is not None and cam != NO_CAMERA and tuple(size) != (info.width, info.height)
    if resize:
        assert size is not None
        K = scale_intrinsics(info.K, size[0] / info.width, size[1] / info.height)
        info = CameraSpec(cam, K, info.X_WC, int(size[0]), int(size[1]))
    X_WE = reader.array("X_WE").astype(np.float64)
    episode = PolicyEpisode(
        path=Path(path),
        X_WE=X_WE,
        X_WE_cmd=reader.array("X_WE_cmd").astype(np.float64),
        width_m=reader.array("gripper_width_m").astype(np.float64).reshape(-1),
        width_cmd_m=reader.array("action")[:, 6].astype(np.float64),
        R_WE_start=X_WE[0, :3, :3].copy(),
        camera=info,
    )
    if GT_3D in needs:
        episode.gt_3d = reader.array("ground_truth/object_points_W").astype(np.float32)
    if GT_2D in needs:
        uv = reader.array(f"ground_truth/cameras/{cam}/object_points_uv")
        if resize:
            uv = (uv + 0.5) * np.array([info.width / recorded[0], info.height / recorded[1]]) - 0.5
        episode.gt_2d = normalize_uv(uv, info.width, info.height).astype(np.float32)
    size_now = (info.width, info.height)
    if RGB in needs:
        rgb = reader.array(f"cameras/{cam}/rgb")
        episode.rgb = _resize_frames(rgb, size_now, "bilinear") if resize else rgb
    if DEPTH in needs:
        depth = reader.array(f"cameras/{cam}/depth_mm")
        depth = _resize_frames(depth, size_now, "nearest") if resize else depth
        episode.depth_m = depth.astype(np.float32) / 1000.0
    if MASK in needs:
        label = reader.array(f"ground_truth/cameras/{cam}/label") == int(reader.attrs["labels"]["object"])
        episode.mask = _resize_frames(label, size_now, "nearest") if resize else label
    return episode


class PolicyDataset:
    """Frames of several episodes, flattened, with batch sampling of frames (MLP) and windows (LSTM).

    `stride` is the number of recorded steps per policy step (2 for a 5 Hz LSTM on 10 Hz recordings): the target
    of frame t is the setpoint commanded `stride - 1` frames later, i.e. where the hand should be one policy
    step ahead.
    """

    def __init__(self, episodes: list[PolicyEpisode], stride: int = 1) -> None:
        if not episodes:
            raise PolicyDataError("no episodes to train on")
        if stride < 1:
            raise ValueError(f"stride must be at least 1, got {stride}")
        self.episodes = episodes
        self.stride = stride
        lengths = np.array([len(e) for e in episodes])
        self.starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.ends = self.starts + lengths  # exclusive
        self.episode_of = np.repeat(np.arange(len(episodes)), lengths)
        cat = np.concatenate
        self.X_WE = cat([e.X_WE for e in episodes])
        self.X_WE_cmd = cat([e.X_WE_cmd for e in episodes])
        self.width_m = cat([e.width_m for e in episodes])
        self.width_cmd_m = cat([e.width_cmd_m for e in episodes])
        self.R_WE_start = np.repeat(np.stack([e.R_WE_start for e in episodes]), lengths, axis=0)
        self.camera = episodes[0].camera
        self._fields: dict[str, np.ndarray] = {}
        for name in (GT_3D, GT_2D, RGB, DEPTH, MASK, DES, ROBOT):
            arrays = [getattr(e, name) for e in episodes]
            if all(a is not None for a in arrays):
                self._fields[name] = cat(arrays)
            seconds = [None if e.second is None else getattr(e.second, name) for e in episodes]
            if all(a is not None for a in seconds):
                self._fields[SECOND + name] = cat(seconds)
        self.second_camera = episodes[0].second.camera if episodes[0].second is not None else None

    def __len__(self) -> int:
        return len(self.X_WE)

    def fields(self) -> set[str]:
        """The image / ground-truth fields loaded for every episode."""
        return set(self._fields)

    def target_index(self, idx: np.ndarray) -> np.ndarray:
        """The frame whose setpoint is the target of frame `idx` (clipped to the episode's last frame)."""
        last = self.ends[self.episode_of[idx]] - 1
        return np.minimum(idx + self.stride - 1, last)

    def robot_and_action(
        self, idx: np.ndarray, rng: np.random.Generator | None = None, noise: NoiseConfig | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """o_robot (B, 13) and target actions (B, 7) of frames `idx`, with noise augmentation when `noise` is on."""
        X_WE, width = self.X_WE[idx], self.width_m[idx]
        if noise is not None and noise.enabled:
            if rng is None:
                raise ValueError("noise augmentation needs a random generator")
            X_WE, width = perturb_hand(X_WE, width, rng, noise.translation_m, noise.rotation_deg, noise.gripper_m)
        target = self.target_index(idx)
        o_robot = robot_observations(X_WE, self.R_WE_start[idx], width)
        action = actions_from_setpoints(X_WE, self.X_WE_cmd[target], self.width_cmd_m[target])
        return o_robot, action

    def precompute_z(
        self,
        representation: Callable[[dict[str, Tensor]], Tensor],
        batch: int = 64,
        device: torch.device | None = None,
    ) -> None:
        """Compute z once for every frame (a representation with nothing to train: the frozen AE encoder, a
        fixed descriptor set, ground truth), on `device` (default: the CPU); the fields it was computed from are
        dropped."""
        device = device or torch.device("cpu")
        z = []
        with torch.no_grad():
            for i in range(0, len(self), batch):
                features = self.features(np.arange(i, min(i + batch, len(self))))
                z.append(representation({name: to_device(t, device) for name, t in features.items()}).cpu())
        self._fields = {Z: torch.cat(z).numpy().astype(np.float32)}

    def features(self, idx: np.ndarray) -> dict[str, Tensor]:
        """The loaded fields of frames `idx` as tensors (images as float RGB in [0, 1], (B, 3, H, W))."""
        out: dict[str, Tensor] = {}
        for name, array in self._fields.items():
            values = array[idx]
            kind = name.removeprefix(SECOND)
            if kind == RGB:
                out[name] = torch.from_numpy(values).permute(0, 3, 1, 2).float() / 255.0
            elif kind in (MASK, ROBOT):
                out[name] = torch.from_numpy(values)
            else:
                out[name] = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))
        return out

    def sample_frames(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """Uniformly random frame indices (B,)."""
        return rng.integers(0, len(self), batch)

    def sample_windows(self, rng: np.random.Generator, batch: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Windows of `length` policy steps (every `stride`-th frame) from random episodes and starts.

        Returns frame indices (B, L) and a validity mask (B, L); steps past an episode's end repeat its last
        frame and are masked out of the loss.
        """
        episodes = rng.integers(0, len(self.episodes), batch)
        starts, ends = self.starts[episodes], self.ends[episodes]
        first = starts + rng.integers(0, self.stride, batch)
        # Start anywhere such that at least one step lies in the episode; prefer full windows when possible.
        room = np.maximum((ends - first + self.stride - 1) // self.stride - length, 0)
        first = first + self.stride * (rng.random(batch) * (room + 1)).astype(int)
        offsets = np.arange(length) * self.stride
        idx = first[:, None] + offsets[None, :]
        valid = idx < ends[:, None]
        idx = np.minimum(idx, ends[:, None] - 1)
        return idx, valid

    def sequential_windows(self, length: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every episode cut into consecutive windows, for a deterministic held-out loss: [(idx (1, L), valid)]."""
        out = []
        for start, end in zip(self.starts, self.ends, strict=True):
            steps = np.arange(start, end, self.stride)
            for i in range(0, len(steps), length):
                chunk = steps[i : i + length]
                valid = np.zeros((1, length), bool)
                valid[0, : len(chunk)] = True
                idx = np.full((1, length), chunk[-1])
                idx[0, : len(chunk)] = chunk
                out.append((idx, valid))
        return out
