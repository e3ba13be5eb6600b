"""The policy input z, one module per representation: ground-truth points, descriptor keypoints, feature points.

Every module maps a batch of fields (see `ml.policies.data`: gt_3d, gt_2d, rgb, depth_m, des) to z (B, Z) and says
which fields it `needs`. Training and the runtime policy build the same batches, so z is computed one way.
2D points are in [-1, 1] over the image; 3D points in metres, world frame. Trained on a GPU, a module's image network
runs under the caller's autocast (`ml.device.autocast`) and its keypoints in float32 (`ml.device.full_precision`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ml.descriptors.cache import describe
from ml.descriptors.network import DenseDescriptorNet
from ml.device import full_precision
from ml.policies.data import DEPTH, DES, GT_2D, GT_3D, RGB, ROBOT, SECOND, second_view
from ml.policies.keypoints import (
    channel_spatial_expectation_2d,
    rescale_intrinsics,
    resize_depth_nearest,
    spatial_expectation_2d,
    spatial_expectation_3d,
)
from ml.policies.spatial_softmax import SpatialSoftmaxEncoder


def _to_unit(uv: Tensor, hw: tuple[int, int]) -> Tensor:
    """Pixel coordinates (..., 2) of an (h, w) map -> [-1, 1] (pixel centres at integer coordinates)."""
    size = torch.tensor([hw[1], hw[0]], dtype=uv.dtype, device=uv.device)
    return (uv + 0.5) / size * 2.0 - 1.0


class GroundTruthPoints(nn.Module):
    """GT-3D / GT-2D: the true object points, flattened."""

    def __init__(self, field: str, points: int) -> None:
        super().__init__()
        if field not in (GT_3D, GT_2D):
            raise ValueError(f"ground-truth field must be {GT_3D!r} or {GT_2D!r}, got {field!r}")
        self.field = field
        self.needs = frozenset({field})
        self.out_dim = points * (3 if field == GT_3D else 2)
        self.uses_images = False

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return batch[self.field].flatten(1)

    def keypoints(self, batch: dict[str, Tensor]) -> Tensor:
        return batch[self.field]


class DescriptorKeypoints(nn.Module):
    """DD-2D / DD-3D: spatial expectation of the correspondence kernel of each descriptor d_i (PAPER).

    Modes: `fixed` (descriptor set frozen), `optimize` (d_i trained with the policy, the network frozen; the
    descriptor images come precomputed in the batch's `des`), `dense` (the network trained too: the batch brings
    `rgb` and the network runs here). Keypoints come from the stride-8 map (`coarse`) or from the map upsampled to
    the image (`image`). With `exclude_robot` the cells that see the robot (the batch's `robot`) are left out of
    the softmax.
    """

    def __init__(
        self,
        descriptor_set: Tensor,
        eta: float,
        mode: str,
        three_d: bool,
        camera_K: Tensor,
        camera_X_WC: Tensor,
        image_hw: tuple[int, int],
        net: DenseDescriptorNet | None = None,
        resolution: str = "coarse",
        exclude_robot: bool = False,
    ) -> None:
        super().__init__()
        self.resolution = resolution
        if exclude_robot and mode == "dense":
            raise ValueError("exclude_robot needs precomputed descriptor images (a fixed or optimized set)")
        self.exclude_robot = exclude_robot
        if mode not in ("fixed", "optimize", "dense"):
            raise ValueError(f"descriptor mode must be fixed, optimize or dense, got {mode!r}")
        if mode == "dense" and net is None:
            raise ValueError("dense descriptor optimization needs the descriptor network")
        self.mode, self.three_d, self.eta, self.image_hw = mode, three_d, eta, image_hw
        if mode == "fixed":
            self.register_buffer("descriptors", descriptor_set.clone())
        else:
            self.descriptors = nn.Parameter(descriptor_set.clone())
        self.register_buffer("K", camera_K.clone().float())
        self.register_buffer("X_WC", camera_X_WC.clone().float())
        self.net = net if mode == "dense" else None
        needs = (
            {RGB if mode == "dense" else DES} | ({DEPTH} if three_d else set()) | ({ROBOT} if exclude_robot else set())
        )
        self.needs = frozenset(needs)
        self.out_dim = descriptor_set.shape[0] * (3 if three_d else 2)
        self.uses_images = True

    def _des(self, batch: dict[str, Tensor]) -> Tensor:
        if self.net is not None:
            return describe(self.net, batch[RGB], self.resolution)
        return batch[DES].float()

    def keypoints(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, P, 2) in [-1, 1], or (B, P, 3) world points for DD-3D."""
        des = self._des(batch)
        hw = (int(des.shape[-2]), int(des.shape[-1]))
        excluded = batch[ROBOT] if self.exclude_robot else None
        if excluded is not None and tuple(excluded.shape[-2:]) != hw:
            raise ValueError(f"robot cells {tuple(excluded.shape)} do not match the descriptor images {hw}")
        with full_precision(des):
            des = des.float()
            if not self.three_d:
                return _to_unit(spatial_expectation_2d(des, self.descriptors, self.eta, excluded), hw)
            depth = resize_depth_nearest(batch[DEPTH], hw)
            K = rescale_intrinsics(self.K, self.image_hw, hw)
            return spatial_expectation_3d(des, self.descriptors, self.eta, depth, K, self.X_WC, excluded)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.keypoints(batch).flatten(1)


class TwoCameraKeypoints(nn.Module):
    """Descriptor keypoints of two cameras, each camera's own descriptor set on its own descriptor images: the
    first camera's P keypoints, then the second's (the batch brings the second camera's fields as "second/...").

    Two views of the object see its pose through independent pixel errors: on reach_tr's first frames a linear
    fit of the box's yaw misses by a median 0.35 degree from both cameras' keypoints against 0.9 from either one.
    """

    def __init__(self, first: DescriptorKeypoints, second: DescriptorKeypoints) -> None:
        super().__init__()
        if first.three_d != second.three_d:
            raise ValueError("both cameras' keypoints must be 2D, or both 3D")
        self.views = nn.ModuleList([first, second])
        self.needs = frozenset(first.needs | {SECOND + name for name in second.needs})
        self.out_dim = first.out_dim + second.out_dim
        self.uses_images = True

    @property
    def first(self) -> DescriptorKeypoints:
        return self.views[0]  # type: ignore[return-value]

    @property
    def second(self) -> DescriptorKeypoints:
        return self.views[1]  # type: ignore[return-value]

    def keypoints(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, P1 + P2, 2 or 3): the first camera's keypoints, then the second's."""
        return torch.cat([self.first.keypoints(batch), self.second.keypoints(second_view(batch))], dim=1)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.keypoints(batch).flatten(1)


class ChannelKeypoints(nn.Module):
    """A ResNet descriptor network trained with the policy; z = channel-wise spatial expectation of its D channels.

    Used for E2E on the DD architecture (a fresh network with D = 16) and for end-to-end training with
    correspondence pretraining (the trained descriptor network).
    """

    def __init__(self, net: DenseDescriptorNet) -> None:
        super().__init__()
        self.net = net
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.needs = frozenset({RGB})
        self.out_dim = 2 * net.descriptor_dim
        self.uses_images = True

    def keypoints(self, batch: dict[str, Tensor]) -> Tensor:
        features = self.net.forward_coarse(batch[RGB])
        hw = (int(features.shape[-2]), int(features.shape[-1]))
        with full_precision(features):
            return _to_unit(channel_spatial_expectation_2d(features.float(), self.log_temperature.exp()), hw)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.keypoints(batch).flatten(1)


class FeaturePoints(nn.Module):
    """E2E and AE: the small conv net with a channel-wise spatial softmax; frozen for a pre-trained AE."""

    def __init__(self, encoder: SpatialSoftmaxEncoder, trainable: bool) -> None:
        super().__init__()
        self.encoder = encoder
        self.encoder.requires_grad_(trainable)
        self.trainable = trainable
        self.needs = frozenset({RGB})
        self.out_dim = encoder.out_dim
        self.uses_images = True

    def train(self, mode: bool = True) -> FeaturePoints:
        super().train(mode)
        if not self.trainable:
            self.encoder.eval()  # a frozen encoder keeps its normalization statistics
        return self

    def keypoints(self, batch: dict[str, Tensor]) -> Tensor:
        return self.forward(batch).reshape(len(batch[RGB]), -1, 2)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.encoder(batch[RGB])
