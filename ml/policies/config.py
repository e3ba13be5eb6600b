"""The `train_policy` config: which episodes, which representation z and policy, a preset (cpu / paper), the seed.

Validation fills every preset-dependent field left None (`resolve()`), so a stored config says exactly what ran.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ml.descriptors.config import MAX_EPISODES, MAX_SEED, MAX_STEPS, RowId
from ml.device import DESCRIPTION as DEVICE_DESCRIPTION
from ml.device import DeviceSpec
from sim.object_points import POINTS_PER_OBJECT
from sim.scenario import ImageSize

Representation = Literal["gt_3d", "gt_2d", "dd_2d", "dd_3d", "ae", "e2e", "e2e_resnet34"]
DescriptorMode = Literal["fixed", "optimize", "dense", "pretrained_channels"]
PolicyKind = Literal["mlp", "lstm"]

# Representations that need a trained descriptor network.
DESCRIPTOR_REPRESENTATIONS = frozenset({"dd_2d", "dd_3d"})
# Representations whose z is 3D points (world frame) rather than 2D image coordinates.
THREE_D = frozenset({"gt_3d", "dd_3d"})
# Representations whose encoder sees camera images while the policy trains (slow on a CPU).
IMAGE_TRAINED = frozenset({"ae", "e2e", "e2e_resnet34"})

PRESETS: dict[str, dict[str, dict[str, object]]] = {
    # A 2-core CPU: fewer steps with a larger learning rate than the paper's, about a minute per gt/dd MLP
    # (reach_tr, 50 demonstrations: gt_2d 20/20 test rollouts at 20k steps, 1/10 at 6k).
    # The loss weighs 1 cm = 0.1 rad = 1 cm of gripper (see ml/policies/targets.py for why not the paper's 1 m).
    "cpu": {
        "mlp": {"steps": 20_000, "lr": 1e-3, "lr_decay_every": 5000, "lr_decay": 0.5, "batch_size": 16},
        "lstm": {"steps": 3000, "lr": 2e-3, "lr_decay_every": 1000, "lr_decay": 0.75, "batch_size": 8},
        # The kernel spans a few cells of the cpu descriptors' stride-4 map, the mask's border cells (object mixed
        # with table) are left out, and so are the cells that see the robot. dd_2d on reach_tr over three policy
        # seeds: 71 % pooled (70-72) with these, 63 % without the robot exclusion, 59 % with stride-8 descriptors
        # at eta 0.2 (there eta 0.02 was an argmax over cells), 30 % with the dilated D = 3 descriptors at eta
        # 0.02 and no erosion (README, Measured).
        "common": {"action_scale": (100.0, 10.0, 100.0), "eta": 0.05, "reference_erosion": 1, "exclude_robot": True},
    },
    # The paper: MLP RMSProp lr 1e-4 halved every 10k steps, 75k steps, batch 16; LSTM lr 2e-3 x0.75 every 40k,
    # 200k steps. The loss weights are the cpu preset's: the paper's (1 m = 0.1 rad = 1 m) on our 10 Hz per-step
    # actions leave a 2 mm translation error ~7500 times lighter than 1 degree of rotation, and a push_plate gt_3d
    # MLP trained with them reached 0/20 (ml/policies/targets.py).
    "paper": {
        "mlp": {"steps": 75_000, "lr": 1e-4, "lr_decay_every": 10_000, "lr_decay": 0.5, "batch_size": 16},
        "lstm": {"steps": 200_000, "lr": 2e-3, "lr_decay_every": 40_000, "lr_decay": 0.75, "batch_size": 8},
        "common": {"action_scale": (100.0, 10.0, 100.0), "eta": 0.02, "reference_erosion": 0, "exclude_robot": False},
    },
}


class NoiseConfig(BaseModel):
    """Noise augmentation of the hand pose and gripper width, keeping the global setpoint (paper, Table II)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    translation_m: float = Field(default=0.001, ge=0, description="Standard deviation per axis.")
    rotation_deg: float = Field(default=1.0, ge=0, description="Standard deviation per axis (axis-angle).")
    gripper_m: float = Field(default=0.01, ge=0)
    keypoints_px: float = Field(
        default=0.0,
        ge=0,
        le=100,
        description="Standard deviation of the noise added to 2D keypoints z (gt_2d, dd_2d, e2e, ae, e2e_resnet34), "
        "in pixels of the policy camera; 0 leaves z as it is.",
    )


class PolicyTrainingConfig(BaseModel):
    """Everything a policy-training run needs; `None` fields come from the preset."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    task: str = Field(default="reach_tr", min_length=1, max_length=100, description="Task whose episodes to use.")
    split: Literal["train", "test"] = "train"
    episode_ids: list[RowId] | None = Field(default=None, max_length=MAX_EPISODES, description="Default: all complete.")
    max_episodes: int | None = Field(default=None, ge=1, le=MAX_EPISODES)
    demos_job_id: RowId | None = Field(default=None, description="Use the episodes this generate_demos job made.")
    held_out_episodes: int = Field(default=2, ge=0, le=1000, description="Kept out of training for the held-out loss.")
    representation: Representation = "dd_2d"
    descriptor_mode: DescriptorMode = Field(default="optimize", description="How dd_2d / dd_3d train.")
    descriptor_job_id: RowId | None = Field(
        default=None, description="train_descriptors job whose model to use (default: the task's newest)."
    )
    descriptor_set_artifact_id: RowId | None = Field(
        default=None, description="A picked descriptor set (default: sampled from a reference frame)."
    )
    descriptor_resolution: Literal["image", "coarse_x2", "coarse"] = Field(
        default="coarse",
        description="Keypoints on the stride-8 descriptor map (as the paper's code), on that map bilinearly "
        "upsampled to twice its size (finer keypoints for 4 times the pixels), or upsampled to the image (64 times).",
    )
    keypoints: int = Field(default=16, ge=1, le=256, description="P, the number of descriptors / feature points.")
    reference_erosion: int | None = Field(
        default=None, ge=0, le=16, description="Border cells of the reference mask left out when sampling descriptors."
    )
    reference_frame: int = Field(
        default=0,
        ge=-100_000,
        le=100_000,
        description="Frame of the first training episode the descriptor set is sampled from (-1: the last).",
    )
    eta: float | None = Field(default=None, gt=0, description="Kernel width of the correspondence softmax.")
    exclude_robot: bool | None = Field(
        default=None,
        description="Leave the cells that see the robot (from depth and the hand pose) out of the correspondence "
        "softmax of dd_2d / dd_3d (fixed or optimized descriptor set).",
    )
    camera: str | None = Field(default=None, description="The policy's camera (default: the first).")
    second_camera: str | None = Field(
        default=None,
        description="A second camera for dd_2d / dd_3d with a fixed or optimized descriptor set: the keypoints of "
        "its own descriptor set (sampled from the same reference frame) follow the first camera's in z.",
    )
    image_size: ImageSize | None = Field(
        default=None,
        description="(width, height) images are resized to for ae / e2e, 16..4096 each (default: as recorded).",
    )
    policy: PolicyKind = "mlp"
    mlp_hidden: int = Field(
        default=128,
        ge=8,
        le=4096,
        description="Width of the MLP's two hidden layers (the paper: 128). push_plate gt_3d on 200 demonstrations: "
        "3/30 at 128 with dropout, 12/30 at 512 without (docs/results/2026-12-21-push-plate-where-it-fails.md).",
    )
    mlp_dropout: float = Field(default=0.2, ge=0.0, lt=1.0, description="Dropout after each hidden layer of the MLP.")
    preset: Literal["cpu", "paper"] = "cpu"
    steps: int | None = Field(default=None, ge=1, le=MAX_STEPS)
    lr: float | None = Field(default=None, gt=0)
    lr_decay: float | None = Field(default=None, gt=0, le=1)
    lr_decay_every: int | None = Field(default=None, ge=1, le=MAX_STEPS)
    batch_size: int | None = Field(default=None, ge=1, le=4096)
    action_scale: tuple[float, float, float] | None = Field(
        default=None, description="Loss weights of translation (1/m), rotation (1/rad), gripper (1/m)."
    )
    noise: NoiseConfig = Field(default_factory=NoiseConfig)
    lstm_rate_hz: float = Field(
        default=5.0, gt=0, le=1000, description="The LSTM's rate (trajectories are downsampled)."
    )
    sequence_length: int = Field(default=50, ge=2, le=1000, description="Truncated backprop length of the LSTM.")
    grad_clip: float | None = Field(default=None, gt=0, description="Default: 1.0 for the LSTM, none for the MLP.")
    ae_pretrain_steps: int = Field(default=1500, ge=1, le=MAX_STEPS, description="Autoencoder pre-training steps (ae).")
    ae_masked: bool = Field(default=False, description="Masked reconstruction (the paper's AE w/ mask).")
    ae_finetune: bool = Field(default=False, description="Train the autoencoder's encoder with the policy.")
    int8_copy: bool = Field(
        default=True,
        description="Write the int8 copy of a frozen descriptor network beside the policy (for precision int8; "
        "5-20 s before training starts).",
    )
    eval_every: int = Field(default=250, ge=1, le=MAX_STEPS, description="Held-out loss every this many steps.")
    checkpoint_every: int = Field(default=500, ge=1, le=MAX_STEPS)
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    device: DeviceSpec | None = Field(default=None, description=DEVICE_DESCRIPTION)

    @model_validator(mode="after")
    def _check(self) -> PolicyTrainingConfig:
        if self.descriptor_mode == "pretrained_channels" and self.representation != "dd_2d":
            raise ValueError("descriptor_mode 'pretrained_channels' goes with representation 'dd_2d'")
        if self.representation in ("gt_2d", "gt_3d") and self.keypoints != POINTS_PER_OBJECT:
            raise ValueError(
                f"{self.representation} uses the {POINTS_PER_OBJECT} object points the demonstrations recorded; "
                f"keypoints {self.keypoints} is for the learned representations"
            )
        if self.noise.keypoints_px > 0 and self.representation in THREE_D:
            raise ValueError(f"noise.keypoints_px is for 2D keypoints; {self.representation} gives 3D points")
        if self.second_camera is not None and not self.frozen_descriptors:
            raise ValueError(
                "second_camera goes with dd_2d / dd_3d and a fixed or optimized descriptor set "
                f"(got {self.representation} with descriptor_mode {self.descriptor_mode!r})"
            )
        if self.second_camera is not None and self.second_camera == self.camera:
            raise ValueError(f"second_camera {self.second_camera!r} is the policy's camera; name another")
        if self.exclude_robot and not self.frozen_descriptors:
            raise ValueError(
                "exclude_robot goes with dd_2d / dd_3d and a fixed or optimized descriptor set "
                f"(got {self.representation} with descriptor_mode {self.descriptor_mode!r})"
            )
        for name, value in self._from_preset().items():  # resolved here, so a stored config says what ran
            setattr(self, name, value)
        return self

    def _from_preset(self) -> dict[str, object]:
        """The values the preset gives the fields left None."""
        preset = {**PRESETS[self.preset][self.policy], **PRESETS[self.preset]["common"]}
        filled: dict[str, object] = {k: v for k, v in preset.items() if getattr(self, k) is None}
        if self.exclude_robot is None and not self.frozen_descriptors:
            filled["exclude_robot"] = False  # only descriptor-set keypoints can leave cells out
        if self.grad_clip is None and self.policy == "lstm":
            filled["grad_clip"] = 1.0
        return filled

    def resolve(self) -> PolicyTrainingConfig:
        """A copy with every preset-dependent field filled in (a validated config already is: this fills a copy
        made with fields set back to None, as the job view does to show what the preset gives)."""
        return self.model_copy(update=self._from_preset())

    @property
    def uses_descriptors(self) -> bool:
        return self.representation in DESCRIPTOR_REPRESENTATIONS

    @property
    def frozen_descriptors(self) -> bool:
        """Descriptor images can be computed once per dataset (fixed set or descriptor-set optimization)."""
        return self.uses_descriptors and self.descriptor_mode in ("fixed", "optimize")

    @property
    def method(self) -> str:
        """A short name for tables: the representation, its training mode, the policy."""
        name = self.representation
        if self.uses_descriptors and self.descriptor_mode != "optimize":
            name += f"[{self.descriptor_mode}]"
        if self.second_camera is not None:
            name += "[2-cameras]"
        if self.representation == "ae":
            name += "[mask]" if self.ae_masked else ""
            name += "[e2e]" if self.ae_finetune else ""
        if not self.noise.enabled:
            name += "[no-noise]"
        elif self.noise.keypoints_px > 0:
            name += f"[keypoint-noise-{self.noise.keypoints_px:g}px]"
        return f"{name}/{self.policy}"
