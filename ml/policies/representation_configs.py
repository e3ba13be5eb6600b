"""The representation z a policy sees, one config per family with only its own fields, told apart by `kind`:
ground-truth points, descriptor keypoints, the autoencoder's feature points, end-to-end feature points.

Each says what it needs (a descriptor network, camera images, a second camera), what the preset gives the fields
it leaves None and how it is named in tables; `ml.policies.builders` builds its module, `ml.policies.loading` reads
its batch fields. Cheap to import (no torch): the job catalogue validates configs with it.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator

from ml.descriptors.config import MAX_STEPS, RowId
from sim.scenario import ImageSize

DescriptorMode = Literal["fixed", "optimize", "dense", "pretrained_channels"]
DEFAULT_KIND = "dd_2d"
AE_PRETRAIN_BATCH = 16  # images per step of the autoencoder's pre-training

Keypoints = Annotated[int, Field(ge=1, le=256, description="P, the number of descriptors / feature points.")]
ResizedTo = Annotated[
    ImageSize | None,
    Field(description="(width, height) images are resized to, 16..4096 each (default: as recorded)."),
]


class RepresentationConfig(BaseModel):
    """What every representation tells the training code; each subclass narrows `kind` and adds its own fields."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    kind: str

    @property
    def needs_descriptors(self) -> bool:
        """A trained descriptor network computes z (dd_2d, dd_3d)."""
        return False

    @property
    def frozen_descriptors(self) -> bool:
        """Descriptor images can be computed once per dataset (a fixed or optimized descriptor set)."""
        return False

    @property
    def three_d(self) -> bool:
        """z is 3D points in the world frame rather than 2D image coordinates."""
        return False

    @property
    def z_one_scale(self) -> bool:
        """z's columns are normalized with one shared scale, not one each (ml.policies.runtime.Normalization)."""
        return False

    @property
    def image_trained(self) -> bool:
        """An encoder sees camera images while the policy trains (slow on a CPU)."""
        return False

    @property
    def uses_camera_images(self) -> bool:
        """z comes from camera images (not from the recorded ground truth)."""
        return True

    @property
    def camera_views(self) -> int:
        """How many camera images a frame of z is computed from."""
        return 1 if self.uses_camera_images else 0

    @property
    def resize_images_to(self) -> ImageSize | None:
        """(width, height) the training images are resized to (None: as recorded, or no images)."""
        return None

    @property
    def method_name(self) -> str:
        """A short name for tables: the kind and what sets it apart from the kind's default."""
        return self.kind

    def from_preset(self, values: Mapping[str, object]) -> dict[str, object]:
        """The preset's `values` for this representation's fields left None."""
        return {k: v for k, v in values.items() if k in type(self).model_fields and getattr(self, k) is None}


class GroundTruth(RepresentationConfig):
    """gt_3d / gt_2d: the 16 object points the demonstrations recorded, in the world frame or projected into the
    policy camera's image."""

    kind: Literal["gt_3d", "gt_2d"] = "gt_3d"

    @property
    def three_d(self) -> bool:
        return self.kind == "gt_3d"

    @property
    def uses_camera_images(self) -> bool:
        return False


class DescriptorKeypoints(RepresentationConfig):
    """dd_2d / dd_3d: the spatial expectation of each descriptor's correspondence kernel on a trained descriptor
    network's map: 2D image coordinates, or 3D world points from depth."""

    kind: Literal["dd_2d", "dd_3d"] = "dd_2d"
    descriptor_mode: DescriptorMode = Field(
        default="optimize",
        description="A fixed descriptor set, the set optimized with the policy (the network frozen), the network "
        "trained too (dense), or the network's channels as keypoints (pretrained_channels, dd_2d).",
    )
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
    keypoints: Keypoints = 16
    reference_erosion: int | None = Field(
        default=None, ge=0, le=16, description="Border cells of the reference mask left out when sampling descriptors."
    )
    reference_frame: int = Field(
        default=0,
        ge=-100_000,
        le=100_000,
        description="Frame of the first training episode the descriptor set is sampled from (-1: the last).",
    )
    sharpest_fraction: float = Field(
        default=1.0,
        gt=0,
        le=1,
        description="Sample the descriptor set over this fraction of the reference cells: those whose "
        "correspondence kernels are sharpest (least spread) over the training frames; 1: every cell (fixed or "
        "optimized descriptor set). Needs no labels: a spread kernel's expectation strays off the object.",
    )
    eta: float | None = Field(default=None, gt=0, description="Kernel width of the correspondence softmax.")
    exclude_robot: bool | None = Field(
        default=None,
        description="Leave the cells that see the robot (from depth and the hand pose) out of the correspondence "
        "softmax (fixed or optimized descriptor set).",
    )
    second_camera: str | None = Field(
        default=None,
        description="A second camera (fixed or optimized descriptor set): the keypoints of its own descriptor set "
        "(sampled from the same reference frame) follow the first camera's in z.",
    )
    int8_copy: bool = Field(
        default=True,
        description="Write the int8 copy of a frozen descriptor network beside the policy (for precision int8; "
        "5-20 s before training starts).",
    )

    @model_validator(mode="after")
    def _check(self) -> DescriptorKeypoints:
        if self.descriptor_mode == "pretrained_channels" and self.kind != "dd_2d":
            raise ValueError("descriptor_mode 'pretrained_channels' goes with representation 'dd_2d'")
        chosen = {"second_camera": self.second_camera, "exclude_robot": self.exclude_robot}
        chosen["sharpest_fraction"] = self.sharpest_fraction < 1
        for name, value in chosen.items():
            if value and not self.frozen_descriptors:
                raise ValueError(
                    f"{name} goes with dd_2d / dd_3d and a fixed or optimized descriptor set "
                    f"(got {self.kind} with descriptor_mode {self.descriptor_mode!r})"
                )
        return self

    @property
    def needs_descriptors(self) -> bool:
        return True

    @property
    def frozen_descriptors(self) -> bool:
        return self.descriptor_mode in ("fixed", "optimize")

    @property
    def three_d(self) -> bool:
        return self.kind == "dd_3d"

    @property
    def z_one_scale(self) -> bool:
        # Estimated 3D points of a box on a table: their heights vary by the estimate's noise alone (0.1-11 mm
        # against 1.6-9 cm in x and y on reach_tr); a scale per column made that noise as large as the box's motion.
        return self.three_d

    @property
    def camera_views(self) -> int:
        return 1 if self.second_camera is None else 2

    @property
    def method_name(self) -> str:
        name = self.kind if self.descriptor_mode == "optimize" else f"{self.kind}[{self.descriptor_mode}]"
        if self.sharpest_fraction < 1:
            name += f"[sharpest-{self.sharpest_fraction:.0%}]"
        return name if self.second_camera is None else f"{name}[2-cameras]"

    def from_preset(self, values: Mapping[str, object]) -> dict[str, object]:
        filled = super().from_preset(values)
        if self.exclude_robot is None and not self.frozen_descriptors:
            filled["exclude_robot"] = False  # only descriptor-set keypoints can leave cells out
        return filled


class Autoencoder(RepresentationConfig):
    """ae: the feature points of a conv autoencoder pre-trained on the demonstration images (the paper's AE
    baseline), frozen or fine-tuned with the policy."""

    kind: Literal["ae"] = "ae"
    keypoints: Keypoints = 16
    image_size: ResizedTo = None
    ae_pretrain_steps: int = Field(default=1500, ge=1, le=MAX_STEPS, description="Autoencoder pre-training steps.")
    ae_masked: bool = Field(default=False, description="Masked reconstruction (the paper's AE w/ mask).")
    ae_finetune: bool = Field(default=False, description="Train the autoencoder's encoder with the policy.")

    @property
    def image_trained(self) -> bool:
        return True

    @property
    def resize_images_to(self) -> ImageSize | None:
        return self.image_size

    @property
    def method_name(self) -> str:
        return "ae" + ("[mask]" if self.ae_masked else "") + ("[e2e]" if self.ae_finetune else "")


class EndToEnd(RepresentationConfig):
    """e2e: the autoencoder's conv net with a channel-wise spatial softmax, trained with the policy from scratch."""

    kind: Literal["e2e"] = "e2e"
    keypoints: Keypoints = 16
    image_size: ResizedTo = None

    @property
    def image_trained(self) -> bool:
        return True

    @property
    def resize_images_to(self) -> ImageSize | None:
        return self.image_size


class EndToEndResNet(RepresentationConfig):
    """e2e_resnet34: the descriptor network's architecture (ResNet-34, its D = 16 channels' spatial expectations
    as keypoints) trained with the policy from scratch."""

    kind: Literal["e2e_resnet34"] = "e2e_resnet34"
    image_size: ResizedTo = None

    @property
    def image_trained(self) -> bool:
        return True

    @property
    def resize_images_to(self) -> ImageSize | None:
        return self.image_size


Representation = Annotated[
    GroundTruth | DescriptorKeypoints | Autoencoder | EndToEnd | EndToEndResNet, Field(discriminator="kind")
]
CLASSES: tuple[type[RepresentationConfig], ...] = (
    GroundTruth,
    DescriptorKeypoints,
    Autoencoder,
    EndToEnd,
    EndToEndResNet,
)
KINDS: dict[str, type[RepresentationConfig]] = {
    kind: cls for cls in CLASSES for kind in get_args(cls.model_fields["kind"].annotation)
}
RepresentationKind = Literal["gt_3d", "gt_2d", "dd_2d", "dd_3d", "ae", "e2e", "e2e_resnet34"]


def _field_owners() -> dict[str, tuple[str, ...]]:
    owners: dict[str, tuple[str, ...]] = {}
    for kind, cls in KINDS.items():
        for name in cls.model_fields:
            if name != "kind":
                owners[name] = (*owners.get(name, ()), kind)
    return owners


FIELD_OWNERS = _field_owners()  # every representation's own field -> the kinds that have it
_ADAPTER: TypeAdapter[Representation] = TypeAdapter(Representation)


def representation_of(kind: str) -> Representation:
    """The representation `kind` with its defaults; a ValueError naming the kinds for an unknown one."""
    if kind not in KINDS:
        raise ValueError(f"unknown representation {kind!r}; choose from {', '.join(KINDS)}")
    return _ADAPTER.validate_python({"kind": kind})


def nest_flat(data: Mapping[str, Any], top_level: Collection[str], inert: Callable[[str, Any], bool]) -> dict[str, Any]:
    """The flat form `{"representation": "dd_2d", "eta": 0.05, ...}` as the nested one,
    `{"representation": {"kind": "dd_2d", "eta": 0.05}, ...}` (a nested input comes back as it is).

    A field of another representation is refused naming it, unless `inert(name, value)`: a value that flat
    configs stored for every field, used or not (a default, or the preset's value).
    """
    flat = [name for name in data if name in FIELD_OWNERS and name not in top_level]
    given = data.get("representation", DEFAULT_KIND)
    if not isinstance(given, str):
        if flat:
            raise ValueError(
                f"{', '.join(flat)}: with a nested representation its fields go inside it, beside its kind; "
                "give the nested form or the flat one, not both"
            )
        return dict(data)
    if "representation" not in data and not flat:
        return dict(data)  # the default representation
    own = KINDS[given].model_fields if given in KINDS else {}
    nested: dict[str, Any] = {"kind": given}
    for name in flat:
        if name in own:
            nested[name] = data[name]
        elif given in KINDS and not inert(name, data[name]):
            raise ValueError(f"{name} goes with representation {' / '.join(FIELD_OWNERS[name])}, not {given!r}")
    return {**{k: v for k, v in data.items() if k not in flat}, "representation": nested}


def inert_value(name: str, value: Any, preset: Mapping[str, object]) -> bool:
    """Whether a flat config's `value` for representation field `name` is what flat configs stored for it where
    their representation did not use it: None, a default of the field, the preset's value (exclude_robot: false,
    as only descriptor-set keypoints took the preset's)."""
    stored = [KINDS[kind].model_fields[name].default for kind in FIELD_OWNERS.get(name, ())]
    stored.append(False if name == "exclude_robot" else preset.get(name))
    return value is None or any(value == s and type(value) is type(s) for s in stored)  # True is not 1 here
