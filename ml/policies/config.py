"""The `train_policy` config: which episodes, which representation z and policy, a preset (cpu / paper), the seed.

Validation fills every preset-dependent field left None (`resolve()`), so a stored config says exactly what ran.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic.fields import FieldInfo

from ml.descriptors.config import MAX_EPISODES, MAX_SEED, MAX_STEPS, RowId
from ml.device import DESCRIPTION as DEVICE_DESCRIPTION
from ml.device import DeviceSpec
from ml.launch_fields import Machines, MasterAddr, MasterPort, ProcessesPerMachine, check_batch_split, check_machines
from ml.policies.representation_configs import (
    AE_PRETRAIN_BATCH,
    DEFAULT_KIND,
    FIELD_OWNERS,
    KINDS,
    DescriptorKeypoints,
    Representation,
    RepresentationKind,
    inert_value,
    nest_flat,
    representation_of,
)

PolicyKind = Literal["mlp", "lstm"]
# The representations whose encoder trains on camera images, the ones worth several processes (GPUs).
IMAGE_TRAINED = tuple(kind for kind in KINDS if representation_of(kind).image_trained)

PRESETS: dict[str, dict[str, dict[str, object]]] = {
    # A 2-core CPU: fewer steps with a larger learning rate than the paper's, about a minute per gt/dd MLP
    # (reach_tr, 50 demonstrations: gt_2d 20/20 test rollouts at 20k steps, 1/10 at 6k).
    # The loss weighs 1 cm = 0.1 rad = 1 cm of gripper (see ml/policies/targets.py for why not the paper's 1 m).
    "cpu": {
        "mlp": {"steps": 20_000, "lr": 1e-3, "lr_decay_every": 5000, "lr_decay": 0.5, "batch_size": 16},
        "lstm": {"steps": 3000, "lr": 2e-3, "lr_decay_every": 1000, "lr_decay": 0.75, "batch_size": 8},
        # "representation": for the representations with these fields (dd_2d, dd_3d). The kernel spans a few
        # cells of the cpu descriptors' stride-4 map, the mask's border cells (object mixed with table) are left out,
        # and so are the cells that see the robot. dd_2d on reach_tr over three policy seeds: 71 % pooled (70-72)
        # with these, 63 % without the robot exclusion, 59 % with stride-8 descriptors at eta 0.2 (there eta 0.02
        # was an argmax over cells), 30 % with the dilated D = 3 descriptors at eta 0.02 and no erosion (README,
        # Measured).
        "common": {"action_scale": (100.0, 10.0, 100.0)},
        "representation": {"eta": 0.05, "reference_erosion": 1, "exclude_robot": True},
    },
    # The paper: MLP RMSProp lr 1e-4 halved every 10k steps, 75k steps, batch 16; LSTM lr 2e-3 x0.75 every 40k,
    # 200k steps. The loss weights are the cpu preset's: the paper's (1 m = 0.1 rad = 1 m) on our 10 Hz per-step
    # actions leave a 2 mm translation error ~7500 times lighter than 1 degree of rotation, and a push_plate gt_3d
    # MLP trained with them reached 0/20 (ml/policies/targets.py).
    "paper": {
        "mlp": {"steps": 75_000, "lr": 1e-4, "lr_decay_every": 10_000, "lr_decay": 0.5, "batch_size": 16},
        "lstm": {"steps": 200_000, "lr": 2e-3, "lr_decay_every": 40_000, "lr_decay": 0.75, "batch_size": 8},
        "common": {"action_scale": (100.0, 10.0, 100.0)},
        "representation": {"eta": 0.02, "reference_erosion": 0, "exclude_robot": False},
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
    """Everything a policy-training run needs; `None` fields come from the preset.

    The representation's own fields sit inside it (`{"representation": {"kind": "dd_2d", "eta": 0.05}}`); the flat
    form of older rows, policy files, flags and API calls (`{"representation": "dd_2d", "eta": 0.05}`) reads the
    same, and a field of another representation than the one named is refused.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    task: str = Field(default="reach_tr", min_length=1, max_length=100, description="Task whose episodes to use.")
    split: Literal["train", "test"] = "train"
    episode_ids: list[RowId] | None = Field(default=None, max_length=MAX_EPISODES, description="Default: all complete.")
    max_episodes: int | None = Field(default=None, ge=1, le=MAX_EPISODES)
    demos_job_id: RowId | None = Field(default=None, description="Use the episodes this generate_demos job made.")
    held_out_episodes: int = Field(default=2, ge=0, le=1000, description="Kept out of training for the held-out loss.")
    representation: Representation = Field(
        default=DescriptorKeypoints(), description="The representation z the policy sees, with its own settings."
    )
    camera: str | None = Field(default=None, description="The policy's camera (default: the first).")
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
    eval_every: int = Field(default=250, ge=1, le=MAX_STEPS, description="Held-out loss every this many steps.")
    checkpoint_every: int = Field(default=500, ge=1, le=MAX_STEPS)
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    device: DeviceSpec | None = Field(default=None, description=DEVICE_DESCRIPTION)
    nproc_per_node: ProcessesPerMachine = Field(
        default=1,
        description="Training processes on each machine (torchrun's --nproc-per-node), one per GPU. More than one "
        "process in all trains data-parallel under torch.distributed, rank 0 writing, for the representations "
        f"trained on images ({', '.join(IMAGE_TRAINED)}); each process takes batch_size / world size of every "
        "step's frames (windows for the LSTM).",
    )
    nnodes: Machines = 1
    master_addr: MasterAddr = None
    master_port: MasterPort = 29500
    resume_job_id: RowId | None = Field(
        default=None,
        description="Go on from the newest checkpoint of this train_policy job: the same run (config) trained with "
        "any number of processes, say one cut short. Later attempts of this job resume from their own.",
    )

    @model_validator(mode="before")
    @classmethod
    def _nest(cls, data: Any) -> Any:
        """The flat form as the nested one (see the class docstring)."""
        if not isinstance(data, dict):
            return data
        preset = PRESETS.get(str(data.get("preset", "cpu")), PRESETS["cpu"])["representation"]
        return nest_flat(data, cls.model_fields, lambda name, value: inert_value(name, value, preset))

    @model_validator(mode="after")
    def _check(self) -> PolicyTrainingConfig:
        rep = self.representation
        if self.noise.keypoints_px > 0 and rep.three_d:
            raise ValueError(f"noise.keypoints_px is for 2D keypoints; {rep.kind} gives 3D points")
        second = self.descriptor_keypoints.second_camera if self.descriptor_keypoints is not None else None
        if second is not None and second == self.camera:
            raise ValueError(f"second_camera {second!r} is the policy's camera; name another")
        for name, value in self._from_preset().items():  # resolved here, so a stored config says what ran
            setattr(self, name, value)
        self._check_world()
        return self

    def _check_world(self) -> None:
        """Several processes: for a representation trained on images, each taking an equal share of the batch
        (and of the autoencoder's pre-training batch); machines beyond the first need the first one's address."""
        world, rep = self.world_size, self.representation
        if world == 1:
            return
        where = f"nproc_per_node {self.nproc_per_node} x nnodes {self.nnodes}"
        if not rep.image_trained:
            raise ValueError(
                f"{rep.kind} trains in one process: only the representations trained on images "
                f"({', '.join(IMAGE_TRAINED)}) train over several ({world} asked: {where})"
            )
        assert self.batch_size is not None
        check_batch_split(
            self.batch_size, self.nproc_per_node, self.nnodes, "windows" if self.policy == "lstm" else "frames"
        )
        if rep.kind == "ae" and AE_PRETRAIN_BATCH % world:
            raise ValueError(
                f"ae pre-trains its autoencoder on batches of {AE_PRETRAIN_BATCH} images, which do not split over "
                f"the world size {world} ({where}): use a world size that divides {AE_PRETRAIN_BATCH}"
            )
        check_machines(self.nnodes, self.master_addr)

    def _from_preset(self) -> dict[str, object]:
        """The values the preset gives the fields left None (the representation's as a new representation)."""
        preset = PRESETS[self.preset]
        values = {**preset[self.policy], **preset["common"]}
        filled: dict[str, object] = {k: v for k, v in values.items() if getattr(self, k) is None}
        representation = self.representation.from_preset(preset["representation"])
        if representation:
            filled["representation"] = self.representation.model_copy(update=representation)
        if self.grad_clip is None and self.policy == "lstm":
            filled["grad_clip"] = 1.0
        return filled

    def resolve(self) -> PolicyTrainingConfig:
        """A copy with every preset-dependent field filled in (a validated config already is: this fills a copy
        made with fields set back to None, as the job view does to show what the preset gives)."""
        return self.model_copy(update=self._from_preset())

    @classmethod
    def flat_fields(cls) -> dict[str, FieldInfo]:
        """The fields of the flat form (command-line flags): the representation as its kind, then every
        representation's own fields (the first kind's where several have one)."""
        fields = dict(cls.model_fields)
        kind = FieldInfo.from_annotated_attribute(RepresentationKind, DEFAULT_KIND)
        kind.description = "The representation z the policy sees."
        fields["representation"] = kind
        for name, kinds in FIELD_OWNERS.items():
            fields.setdefault(name, KINDS[kinds[0]].model_fields[name])
        return fields

    @property
    def world_size(self) -> int:
        """How many training processes take part: nproc_per_node on each of nnodes machines."""
        return self.nproc_per_node * self.nnodes

    @property
    def descriptor_keypoints(self) -> DescriptorKeypoints | None:
        """The representation when it is descriptor keypoints (dd_2d, dd_3d), else None."""
        return self.representation if isinstance(self.representation, DescriptorKeypoints) else None

    @property
    def method(self) -> str:
        """A short name for tables: the representation and what sets it apart, the policy."""
        name = self.representation.method_name
        if not self.noise.enabled:
            name += "[no-noise]"
        elif self.noise.keypoints_px > 0:
            name += f"[keypoint-noise-{self.noise.keypoints_px:g}px]"
        return f"{name}/{self.policy}"
