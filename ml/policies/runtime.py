"""A trained policy as a file, and the runtime policy that rollouts, the UI and the real arm use.

The file holds the resolved training config, the representation's and the network's weights, the normalization
statistics of o_robot, z and the action (loading fails loudly without them), the policy camera, and, for a
frozen descriptor network, the path and SHA-256 of its model file. Weights are saved as CPU tensors and loaded onto
the device asked for (`ml.device`): a policy trained on a GPU runs on a machine without one.
"""

from __future__ import annotations

import hashlib
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from pydrake.math import RigidTransform
from torch import Tensor, nn

from ml.correspondence.robot_cells import robot_cells
from ml.descriptors.cache import DescriptorMaps, describe
from ml.descriptors.model import load_descriptor_model
from ml.descriptors.network import DenseDescriptorNet, inference_net
from ml.device import cpu_state, module_device, prepare_module, to_device
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import (
    DEPTH,
    DES,
    GT_2D,
    GT_3D,
    RGB,
    ROBOT,
    SECOND,
    camera_from_json,
    camera_to_json,
    normalize_uv,
)
from ml.policies.networks import LSTMPolicy, LSTMState, MLPPolicy
from sim.atomic_io import atomic_open
from sim.commands import action_from_setpoint, rotation_from_vector, rotation_vector, setpoint_from_action
from sim.object_points import object_points_O, project
from sim.simulation import Observation
from sim.station import CameraSpec

if TYPE_CHECKING:
    from ml.descriptors.int8 import Int8DescriptorNet

FORMAT = "vmc-policy"
FORMAT_VERSION = 1
NORMALIZED = ("o_robot", "z", "action")
Precision = Literal["float32", "bfloat16", "int8"]
PRECISIONS = ("float32", "bfloat16", "int8")
CONSTANT_STD = 1e-6


class PolicyFileError(ValueError):
    """A policy file that cannot be used."""


@dataclass
class Normalization:
    """Mean and standard deviation of each network input and of the action, from the training set."""

    stats: dict[str, tuple[np.ndarray, np.ndarray]]

    @classmethod
    def fit(cls, one_scale: Collection[str] = (), **arrays: np.ndarray) -> Normalization:
        """Statistics of (N, k) arrays. A constant input column gets std 1 (it becomes 0); a constant action
        column gets a tiny std, so the network's output barely moves it off the demonstrated value. "Constant"
        means a std below 1e-6: float32 rounding (an object that never moved) must not be blown up to unit scale.

        The columns of an array named in `one_scale` share one std, the root mean square of theirs (estimated 3D
        points: a coordinate the object never moves along holds only the estimate's noise, which a scale of its
        own would blow up to the size of the object's motion)."""
        stats = {}
        for name, a in arrays.items():
            a = np.asarray(a, np.float64).reshape(len(a), -1)
            std = a.std(axis=0)
            constant = 1e-4 if name == "action" else 1.0
            moving = std >= CONSTANT_STD
            if name in one_scale and moving.any():
                std = np.where(moving, np.sqrt(np.mean(np.square(std[moving]))), std)
            stats[name] = (a.mean(axis=0), np.where(std < CONSTANT_STD, constant, std))
        return cls(stats)

    def tensors(self, name: str, like: Tensor) -> tuple[Tensor, Tensor]:
        mean, std = self.stats[name]
        return torch.as_tensor(mean).to(like), torch.as_tensor(std).to(like)

    def apply(self, name: str, x: Tensor) -> Tensor:
        mean, std = self.tensors(name, x)
        return (x - mean) / std

    def invert(self, name: str, x: Tensor) -> Tensor:
        mean, std = self.tensors(name, x)
        return x * std + mean

    def to_json(self) -> dict[str, dict[str, list[float]]]:
        return {k: {"mean": m.tolist(), "std": s.tolist()} for k, (m, s) in self.stats.items()}

    @classmethod
    def from_json(cls, obj: dict[str, Any], source: Path) -> Normalization:
        missing = [k for k in NORMALIZED if k not in obj]
        if missing:
            raise PolicyFileError(f"{source} lacks normalization statistics for {missing}; it cannot be used")
        return cls({k: (np.asarray(v["mean"], float), np.asarray(v["std"], float)) for k, v in obj.items()})


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass
class PolicyModel:
    """The trained parts of a policy."""

    config: PolicyTrainingConfig
    representation: nn.Module  # one of ml.policies.representations
    net: MLPPolicy | LSTMPolicy
    normalization: Normalization
    camera: CameraSpec
    object_name: str
    control_rate_hz: float
    descriptor_net: DenseDescriptorNet | None = None  # frozen network computing `des` (fixed / optimize)
    descriptor_model_path: Path | None = None
    second_camera: CameraSpec | None = None  # `second_camera`: its fields come as "second/..." (ml.policies.data)
    int8_descriptor: tuple[Path, str] | None = None  # the int8 copy of the frozen network and its SHA-256

    def action(self, batch: dict[str, Tensor], o_robot: Tensor, state: LSTMState | None = None) -> Any:
        """Normalized inputs -> de-normalized action; (B, T, ...) and a state for the LSTM."""
        return self.action_from_z(self.representation(batch), o_robot, state)

    def action_from_z(self, z: Tensor, o_robot: Tensor, state: LSTMState | None = None) -> Any:
        """`action` for an already computed representation z (B, Z)."""
        z = self.normalization.apply("z", z)
        x = torch.cat([z, self.normalization.apply("o_robot", o_robot)], dim=-1)
        if isinstance(self.net, LSTMPolicy):
            out, state = self.net(x[:, None], state)
            return self.normalization.invert("action", out[:, 0]), state
        return self.normalization.invert("action", self.net(x)), None


def save_policy(model: PolicyModel, path: Path) -> Path:
    """Write the policy atomically; returns `path`."""
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": model.config.model_dump(mode="json"),
        "normalization": model.normalization.to_json(),
        "camera": camera_to_json(model.camera),
        "object_name": model.object_name,
        "control_rate_hz": model.control_rate_hz,
        "representation": cpu_state(model.representation.state_dict()),
        "net": cpu_state(model.net.state_dict()),
        "representation_init": getattr(model.representation, "init_args", {}),
        "descriptor_model": None
        if model.descriptor_model_path is None
        else {"path": str(model.descriptor_model_path), "sha256": file_sha256(model.descriptor_model_path)},
        # Beside the policy file, by name: the two move together.
        "descriptor_int8": None
        if model.int8_descriptor is None
        else {"file": model.int8_descriptor[0].name, "sha256": model.int8_descriptor[1]},
    }
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)
    return path


def load_policy_model(path: Path, device: str | torch.device = "cpu") -> PolicyModel:
    """Load a file written by `save_policy` onto `device`; clear errors for anything else."""
    from ml.policies.builders import build_policy_parts  # the builders import every representation

    if not path.is_file():
        raise PolicyFileError(f"no policy at {path}")
    try:
        payload: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise PolicyFileError(f"{path} is not a readable policy: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise PolicyFileError(f"{path} is not a policy file")
    for key in ("config", "camera", "representation", "net", "object_name"):
        if key not in payload:
            raise PolicyFileError(f"{path} lacks {key!r}; retrain it")
    if not payload.get("normalization"):
        raise PolicyFileError(f"{path} has no normalization statistics; it cannot be used")
    normalization = Normalization.from_json(payload["normalization"], path)
    config = PolicyTrainingConfig.model_validate(payload["config"])
    camera = camera_from_json(payload["camera"])
    descriptor_path = None
    frozen_net = None
    if payload.get("descriptor_model"):
        descriptor_path = Path(payload["descriptor_model"]["path"])
        if not descriptor_path.is_file():
            raise PolicyFileError(f"{path} uses the descriptor model {descriptor_path}, which is missing")
        if file_sha256(descriptor_path) != payload["descriptor_model"]["sha256"]:
            raise PolicyFileError(f"the descriptor model {descriptor_path} changed since {path} was trained")
        frozen_net = load_descriptor_model(descriptor_path, device).net
    init = payload.get("representation_init", {})
    representation, net = build_policy_parts(config, camera, init, frozen_net, len(normalization.stats["z"][0]))
    second_camera = camera_from_json(init["second_camera"]) if "second_camera" in init else None
    int8 = payload.get("descriptor_int8")
    representation.load_state_dict(payload["representation"])
    net.load_state_dict(payload["net"])
    representation.eval()
    net.eval()
    return PolicyModel(
        config=config,
        representation=prepare_module(representation, torch.device(device)),
        net=prepare_module(net, torch.device(device)),
        normalization=normalization,
        camera=camera,
        object_name=str(payload["object_name"]),
        control_rate_hz=float(payload.get("control_rate_hz", 10.0)),
        descriptor_net=inference_net(frozen_net)
        if frozen_net is not None and config.representation.frozen_descriptors
        else None,
        descriptor_model_path=descriptor_path,
        second_camera=second_camera,
        int8_descriptor=None if not int8 else (path.parent / str(int8["file"]), str(int8["sha256"])),
    )


def int8_descriptor_net(model: PolicyModel) -> Int8DescriptorNet:
    """The int8 copy of the policy's frozen descriptor network (`precision="int8"`), checked against its hash."""
    from ml.descriptors.int8 import Int8DescriptorNet

    if model.descriptor_net is None:
        raise PolicyFileError("precision 'int8' runs a frozen descriptor network; this policy has none")
    if model.int8_descriptor is None:
        raise PolicyFileError(
            "this policy has no int8 descriptor network (it was trained with int8_copy false, or before copies "
            "were written); retrain it"
        )
    path, sha = model.int8_descriptor
    if not path.is_file():
        raise PolicyFileError(f"the policy's int8 descriptor network {path} is missing")
    if file_sha256(path) != sha:
        raise PolicyFileError(f"the int8 descriptor network {path} changed since the policy was trained")
    return Int8DescriptorNet(path, model.descriptor_net.config)


class Policy:
    """A trained policy in the loop: `reset()` at the start of an episode, `select_action(obs)` every step.

    The LSTM runs at its own rate (5 Hz on a 10 Hz loop): on its steps it picks a global setpoint, and the
    steps in between move towards it by linear interpolation. `last_keypoints` holds the keypoints of the last
    decision (for display and replay). Given several models (an ensemble, `ml.policies.ensemble`), the camera images
    and descriptor images are computed once per decision and the members' actions are averaged; `last_keypoints`
    are the first member's. The networks run on the device the models were loaded onto (`load_policy`), except the
    int8 descriptor network, which ONNX Runtime runs on the CPU.
    """

    done = False  # a policy never declares itself done; the rollout runs to the task's time limit

    def __init__(self, model: PolicyModel | Sequence[PolicyModel], precision: Precision = "float32") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}; got {precision!r}")
        self.members = [model] if isinstance(model, PolicyModel) else list(model)
        if not self.members:
            raise ValueError("a policy needs at least one model")
        model = self.members[0]  # an ensemble's members share its camera(s), rate and descriptor network
        self.model = model
        self.device = module_device(model.net)
        self.precision = precision
        self.uses_images = any(bool(getattr(m.representation, "uses_images", True)) for m in self.members)
        needs = {need for m in self.members for need in getattr(m.representation, "needs", ())}
        if model.descriptor_net is not None:
            needs = (needs - {DES}) | {RGB, DES}
        self._needs = needs
        self._descriptor_net: DescriptorMaps | None = model.descriptor_net
        if precision == "int8":
            self._descriptor_net = int8_descriptor_net(model)
        lstm = isinstance(model.net, LSTMPolicy)
        self.stride = max(1, round(model.control_rate_hz / model.config.lstm_rate_hz)) if lstm else 1
        self._points_O = object_points_O(model.object_name)  # the ground truth's object points
        dd = model.config.descriptor_keypoints
        self._resolution = dd.descriptor_resolution if dd is not None else "coarse"
        self.last_keypoints: np.ndarray | None = None
        self.reset()

    def reset(self) -> None:
        self._states: list[LSTMState | None] = [None] * len(self.members)
        self._step = 0
        self._start: RigidTransform | None = None
        self._goal: tuple[RigidTransform, float] | None = None

    def _batch(self, obs: Observation) -> dict[str, Tensor]:
        cam = self.model.camera
        batch: dict[str, Tensor] = {}
        if GT_3D in self._needs or GT_2D in self._needs:
            X_WO = obs.object_pose().GetAsMatrix4()
            points_W = (X_WO @ np.c_[self._points_O, np.ones(len(self._points_O))].T).T[:, :3]
            batch[GT_3D] = torch.tensor(points_W[None], dtype=torch.float32)
            if GT_2D in self._needs:
                uv = normalize_uv(project(points_W, cam.K, cam.X_WC), cam.width, cam.height)
                batch[GT_2D] = torch.tensor(uv[None], dtype=torch.float32)
        views = [("", cam)] + ([(SECOND, self.model.second_camera)] if self.model.second_camera is not None else [])
        if RGB in self._needs or DEPTH in self._needs:
            for prefix, view in views:
                frame = _camera_frame(obs, view)
                batch[prefix + RGB] = torch.from_numpy(frame.rgb).permute(2, 0, 1)[None].float() / 255.0
                batch[prefix + DEPTH] = torch.from_numpy(frame.depth_mm.astype(np.float32) / 1000.0)[None]
        if self._descriptor_net is not None:
            # Both cameras in one batch. bfloat16 / int8 only for the network; the keypoints' distances
            # (|f|^2 - 2 f.d + |d|^2) need float32.
            rgb = torch.cat([batch[prefix + RGB] for prefix, _ in views])
            if self.precision != "int8":  # the int8 copy runs on the CPU
                rgb = to_device(rgb, self.device)
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bfloat16"):
                des = describe(self._descriptor_net, rgb, self._resolution).float()
            for i, (prefix, _) in enumerate(views):
                batch[prefix + DES] = des[i : i + 1]
        if ROBOT in self._needs:
            hw = (int(batch[DES].shape[-2]), int(batch[DES].shape[-1]))
            X_WE, width = obs.X_WE.GetAsMatrix4()[None], np.array([obs.gripper_width_m])
            for prefix, view in views:
                depth = obs.cameras[view.name].depth_mm[None]
                cells = robot_cells(depth, view.K, view.X_WC, X_WE, width, hw)
                batch[prefix + ROBOT] = torch.from_numpy(cells)
        return {name: to_device(value, self.device) for name, value in batch.items()}

    @torch.inference_mode()
    def decide(self, obs: Observation) -> np.ndarray:
        """The relative action of one decision (an ensemble's: the mean of its members'); advances LSTM states."""
        batch = self._batch(obs)
        o_robot = to_device(torch.tensor(obs.o_robot[None], dtype=torch.float32), self.device)
        actions = []
        for i, member in enumerate(self.members):
            keypoints = member.representation.keypoints(batch)  # z is the keypoints, flattened
            action, self._states[i] = member.action_from_z(keypoints.flatten(1), o_robot, self._states[i])
            actions.append(action[0].cpu().numpy().astype(np.float64))
            if i == 0:
                self.last_keypoints = keypoints[0].cpu().numpy()
        # The mean of relative actions: translations, and rotation vectors in the hand's tangent space (the
        # members' rotations are a few degrees apart, where that mean and the rotations' own mean agree).
        return np.mean(actions, axis=0)

    def select_action(self, obs: Observation) -> np.ndarray:
        if self._step % self.stride == 0:
            self._start = obs.X_WE
            self._goal = setpoint_from_action(obs.X_WE, self.decide(obs))
        self._step += 1
        assert self._start is not None and self._goal is not None
        goal, width = self._goal
        phase = ((self._step - 1) % self.stride + 1) / self.stride
        return action_from_setpoint(obs.X_WE, _interpolate(self._start, goal, phase), width)


def _camera_frame(obs: Observation, cam: CameraSpec) -> Any:
    """The observation's frame of camera `cam`, checked against the size the policy was trained on."""
    if cam.name not in obs.cameras:
        raise RuntimeError(f"the policy needs the images of camera {cam.name!r}; the observation has none")
    frame = obs.cameras[cam.name]
    if frame.rgb.shape[:2] != (cam.height, cam.width):
        raise RuntimeError(
            f"camera {cam.name!r} gives {frame.rgb.shape[1]}x{frame.rgb.shape[0]} images; the policy was "
            f"trained on {cam.width}x{cam.height}"
        )
    return frame


def _interpolate(a: RigidTransform, b: RigidTransform, s: float) -> RigidTransform:
    """The pose a fraction `s` of the way from `a` to `b` (translation linear, rotation along the geodesic)."""
    if s >= 1.0:
        return b
    dR = b.rotation() @ a.rotation().inverse()
    R = rotation_from_vector(s * rotation_vector(dR)) @ a.rotation()
    return RigidTransform(R, (1 - s) * a.translation() + s * b.translation())


def load_policy(path: Path, device: str | torch.device = "cpu", precision: Precision = "float32") -> Policy:
    """The runtime policy of a policy file or of an ensemble file (ml.policies.ensemble).

    `precision="bfloat16"` runs a frozen descriptor network in bfloat16 (about twice as fast on CPUs with AMX or
    AVX-512 BF16; DD keypoints move by a fraction of a pixel); `"int8"` runs the int8 copy written beside the policy
    (`ml.descriptors.int8`)."""
    from ml.policies.ensemble import is_ensemble_file, load_ensemble_models  # the ensemble file names policy files

    if is_ensemble_file(path):
        return Policy(load_ensemble_models(path, device), precision)
    return Policy(load_policy_model(path, device), precision)
