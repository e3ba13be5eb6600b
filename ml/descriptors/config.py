"""The `train_descriptors` config: which episodes, a preset (cpu / paper) and overrides, the seed, and how many
processes on how many machines train it (the same run whatever their number).

`resolve()` fills every preset-dependent field, so the stored config says exactly what ran.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Literal, cast

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ml.device import DESCRIPTION as DEVICE_DESCRIPTION
from ml.device import DeviceSpec
from ml.launch_fields import Machines, MasterAddr, MasterPort, ProcessesPerMachine, check_batch_split, check_machines
from sim.scenario import ImageSize

if TYPE_CHECKING:  # the network module imports torch; job registration must not
    from ml.descriptors.network import DescriptorNetConfig

PRESETS: dict[str, dict[str, object]] = {
    # A 2-core CPU, no GPU: 320 x 240 images, trained on 160 x 120 windows around the matches (about 12 minutes
    # on the CI machine for 3000 steps). At 320 x 240 the sugar box spans about 6 x 4 cells of the stride-8 map,
    # enough for DD keypoints to resolve its yaw; 160 x 120 (3 x 2 cells) was not. The skip head makes the map at
    # about a quarter of the dilated network's cost (dd_2d closed loop 15.8 Hz against 8.9 Hz); D = 16 gave
    # dd_2d 64 % on reach_tr against 52 % with D = 3. Output stride 4 (the skip head's stride-4 map): the box
    # spans about 12 x 8 cells; with the policy preset's robot exclusion dd_2d reached 71 % over three policy
    # seeds, against 59 % at stride 8 without it (README, Measured).
    "cpu": {
        "image_size": (320, 240),
        "crop_size": (160, 120),
        "steps": 3000,
        "backbone": "resnet18",
        "output_stride": 4,
        "stride8": "skip",
        "descriptor_dim": 16,
        "matches_per_pair": 1000,
        "lr_decay_every": 250,
    },
    # Dense Object Nets' defaults (GPU): 640 x 480, ResNet-34 stride 8, 3500 steps.
    "paper": {
        "image_size": (640, 480),
        "steps": 3500,
        "backbone": "resnet34",
        "output_stride": 8,
        "stride8": "dilated",
        "descriptor_dim": 3,
        "matches_per_pair": 5000,
        "lr_decay_every": 250,
        "crop_size": (640, 480),  # whole images
    },
}


MAX_ROW_ID = 2**31 - 1  # ids of jobs, episodes and artifacts are INTEGER columns (32 bits in PostgreSQL)
RowId = Annotated[int, Field(ge=1, le=MAX_ROW_ID)]
MAX_STEPS = 10_000_000  # optimizer steps (and intervals counted in steps)
MAX_EPISODES = 100_000
MAX_SEED = 2**63 - 1
MAX_BATCH = 4096  # image pairs per step


def check_stride(output_stride: int | None, stride8: str | None) -> None:
    """Output stride 4 exists only with the skip head (layer1 joins its top-down path)."""
    if output_stride == 4 and stride8 != "skip":
        raise ValueError("output_stride 4 is made by the skip head: set stride8 to 'skip'")


class DescriptorTrainingConfig(BaseModel):
    """Everything a descriptor-training run needs; `None` fields come from the preset."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    task: str = Field(default="reach_tr", min_length=1, max_length=100, description="Task whose episodes to use.")
    split: Literal["train", "test"] = "train"
    episode_ids: list[RowId] | None = Field(default=None, max_length=MAX_EPISODES, description="Default: all complete.")
    max_episodes: int | None = Field(default=None, ge=2, le=MAX_EPISODES)
    demos_job_id: RowId | None = Field(default=None, description="Use the episodes this generate_demos job made.")
    held_out_episodes: int = Field(
        default=2, ge=1, le=1000, description="Kept out of training for the quality metrics."
    )
    preset: Literal["cpu", "paper"] = "cpu"
    image_size: ImageSize | None = Field(default=None, description="(width, height) the network sees, 16..4096 each.")
    steps: int | None = Field(default=None, ge=1, le=MAX_STEPS)
    backbone: Literal["resnet34", "resnet18"] | None = None
    output_stride: Literal[4, 8, 32] | None = Field(
        default=None, description="Stride of the descriptor map: 8 (the paper), 4 (finer; needs stride8 'skip') or 32."
    )
    stride8: Literal["dilated", "skip"] | None = Field(
        default=None,
        description="How the stride-8 map is made: dilated layer3/layer4 (Dense Object Nets) or strided stages "
        "joined by skip connections (about a quarter of the cost).",
    )
    descriptor_dim: int | None = Field(default=None, ge=1, le=256, description="D, the descriptor dimension.")
    pretrained: Literal["auto", "imagenet", "none"] = "auto"
    lr: float = Field(default=1e-4, gt=0)
    weight_decay: float = Field(default=1e-4, ge=0)
    lr_decay: float = Field(default=0.9, gt=0, le=1)
    lr_decay_every: int | None = Field(default=None, ge=1, le=MAX_STEPS)
    matches_per_pair: int | None = Field(default=None, ge=1, le=100_000)
    non_matches_per_match: int = Field(default=150, ge=1, le=1000)
    non_match_fraction_on_mask: float = Field(default=0.5, ge=0, le=1)
    margin: float = Field(default=0.5, gt=0)
    augment: bool = True
    photometric_max_diff: float | None = Field(default=60.0, gt=0, description="Drop matches whose colours differ.")
    static_scene_pairs: bool = Field(default=False, description="Also pair one camera's frames over time.")
    crop_size: ImageSize | None = Field(
        default=None,
        description="(width, height) window around the matches that each training view is cut to: the network "
        "learns at image_size's scale for the cost of the smaller window (it sees whole images after training). "
        "Give image_size itself for whole images.",
    )
    checkpoint_every: int = Field(default=250, ge=1, le=MAX_STEPS)
    eval_pixels_per_pair: int = Field(default=100, ge=1, le=10_000)
    eval_pairs: int = Field(default=20, ge=1, le=10_000)
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    device: DeviceSpec | None = Field(default=None, description=DEVICE_DESCRIPTION)
    batch_size: int = Field(
        default=1,
        ge=1,
        le=MAX_BATCH,
        description="Image pairs per optimization step, all processes together (each of the world size's "
        "processes takes batch_size / world size of them); the step's loss is the mean of the pairs' losses.",
    )
    nproc_per_node: ProcessesPerMachine = 1
    nnodes: Machines = 1
    master_addr: MasterAddr = None
    master_port: MasterPort = 29500
    resume_job_id: RowId | None = Field(
        default=None,
        description="Go on from the newest checkpoint of this train_descriptors job: the same run (config) trained "
        "with any number of processes, say one cut short. Later attempts of this job resume from their own.",
    )

    @model_validator(mode="after")
    def _check(self) -> DescriptorTrainingConfig:
        for name, value in self._from_preset().items():  # resolved here, so a stored config says what ran
            setattr(self, name, value)
        check_stride(self.output_stride, self.stride8)
        check_batch_split(self.batch_size, self.nproc_per_node, self.nnodes, "pairs")
        check_machines(self.nnodes, self.master_addr)
        # A crop larger than the images is refused where pairs are built (ml/correspondence/pairs), not here:
        # configs stored beside trained models must keep loading.
        return self

    def _from_preset(self) -> dict[str, object]:
        """The values the preset gives the fields left None."""
        preset = PRESETS[self.preset]
        filled = {k: preset[k] for k in preset if getattr(self, k) is None}
        if "crop_size" in filled:  # the preset's window, never larger than the images asked for
            size = cast(tuple[int, int], filled.get("image_size", self.image_size))
            crop = cast(tuple[int, int], filled["crop_size"])
            filled["crop_size"] = (min(size[0], crop[0]), min(size[1], crop[1]))
        return filled

    def resolve(self) -> DescriptorTrainingConfig:
        """A copy with every preset-dependent field filled in (a validated config already is: this fills a copy
        made with fields set back to None, as the job view does to show what the preset gives)."""
        return self.model_copy(update=self._from_preset())

    def network(self) -> DescriptorNetConfig:
        """The network config of a resolved training config."""
        from ml.descriptors.network import DescriptorNetConfig

        r = self.resolve()
        return DescriptorNetConfig(
            backbone=r.backbone or "resnet34",
            descriptor_dim=r.descriptor_dim or 3,
            output_stride=r.output_stride or 8,
            stride8=r.stride8 or "dilated",
            pretrained=r.pretrained,
        )

    @property
    def world_size(self) -> int:
        """How many training processes take part: nproc_per_node on each of nnodes machines."""
        return self.nproc_per_node * self.nnodes

    @property
    def size(self) -> tuple[int, int]:
        size = self.resolve().image_size
        assert size is not None
        return size
