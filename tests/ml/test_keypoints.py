"""The correspondence function: descriptor set sampling, 2D/3D spatial expectations, and their gradients."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ml.descriptors.descriptor_set import erode_keeping, farthest_point_pixels, sample_descriptor_set
from ml.policies.data import PolicyEpisode
from ml.policies.descriptor_sets import sharpest_cells
from ml.policies.keypoints import (
    back_project,
    channel_spatial_expectation_2d,
    correspondence_weights,
    kernel_spread,
    rescale_intrinsics,
    rescale_uv,
    resize_depth_nearest,
    spatial_expectation_2d,
    spatial_expectation_3d,
)
from ml.policies.representation_configs import DescriptorKeypoints
from sim.station import CameraSpec

D, H, W = 3, 12, 16
K = torch.tensor([[100.0, 0.0, 7.5], [0.0, 90.0, 5.5], [0.0, 0.0, 1.0]])


def _with_minimum_at(pixels: list[tuple[int, int]], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Descriptor images (B, D, H, W) where descriptor i is zero at pixels[b] only, and the set (1, D) of zeros."""
    gen = torch.Generator().manual_seed(seed)
    des = 1.0 + torch.rand(len(pixels), D, H, W, generator=gen)  # every other pixel >= sqrt(3) away
    for b, (u, v) in enumerate(pixels):
        des[b, :, v, u] = 0.0
    return des, torch.zeros(1, D)


def _pose(yaw: float, p_WC: tuple[float, float, float]) -> torch.Tensor:
    X = torch.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    X[:2, :2] = torch.tensor([[c, -s], [s, c]])
    X[:3, 3] = torch.tensor(p_WC)
    return X


def test_2d_keypoint_sits_on_the_unique_minimum() -> None:
    des, descriptors = _with_minimum_at([(5, 7), (13, 2)])
    keypoints = spatial_expectation_2d(des, descriptors, eta=0.01)
    assert keypoints.shape == (2, 1, 2)
    assert torch.allclose(keypoints[:, 0], torch.tensor([[5.0, 7.0], [13.0, 2.0]]), atol=1e-4)


def test_several_descriptors_and_per_image_sets() -> None:
    des = 1.0 + torch.rand(1, D, H, W, generator=torch.Generator().manual_seed(1))
    des[0, :, 3, 4] = torch.tensor([0.0, 0.0, 0.0])
    des[0, :, 9, 14] = torch.tensor([5.0, 5.0, 5.0])
    descriptors = torch.tensor([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]])
    expected = torch.tensor([[[4.0, 3.0], [14.0, 9.0]]])
    assert torch.allclose(spatial_expectation_2d(des, descriptors, 0.01), expected, atol=1e-4)
    assert torch.allclose(spatial_expectation_2d(des, descriptors[None], 0.01), expected, atol=1e-4)
    weights = correspondence_weights(des, descriptors, 0.01)
    assert weights.shape == (1, 2, H, W) and torch.allclose(weights.sum(dim=(2, 3)), torch.ones(1, 2))


def test_large_eta_averages_over_the_image() -> None:
    des, descriptors = _with_minimum_at([(0, 0)])
    keypoint = spatial_expectation_2d(des, descriptors, eta=1e6)[0, 0]
    assert torch.allclose(keypoint, torch.tensor([(W - 1) / 2, (H - 1) / 2]), atol=1e-2)


def test_3d_keypoint_is_the_back_projected_minimum() -> None:
    gen = torch.Generator().manual_seed(2)
    des, descriptors = _with_minimum_at([(5, 7), (13, 2)])
    depth_m = 0.5 + torch.rand(2, H, W, generator=gen)
    camera = spatial_expectation_3d(des, descriptors, 0.01, depth_m, K)
    for b, (u, v) in enumerate([(5, 7), (13, 2)]):
        z = depth_m[b, v, u]
        p_C = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        assert torch.allclose(camera[b, 0], p_C, atol=1e-5)

    X_WC = torch.stack([_pose(0.3, (1.0, -2.0, 0.5)), _pose(-1.2, (0.0, 0.1, 1.5))])
    world = spatial_expectation_3d(des, descriptors, 0.01, depth_m, K.expand(2, 3, 3), X_WC)
    for b in range(2):
        p_W = X_WC[b] @ torch.cat([camera[b, 0], torch.ones(1)])
        assert torch.allclose(world[b, 0], p_W[:3], atol=1e-5)


def test_pixels_without_depth_are_left_out() -> None:
    des, descriptors = _with_minimum_at([(5, 7)])
    depth_m = torch.ones(1, H, W)
    depth_m[0, 7, 5] = 0.0  # the best pixel has no depth ...
    depth_m[0, 0, 0] = float("nan")
    des[0, :, 2, 9] = 0.1  # ... so the runner-up wins
    keypoint = spatial_expectation_3d(des, descriptors, 0.001, depth_m, K)[0, 0]
    assert torch.allclose(keypoint, torch.tensor([(9 - 7.5) / 100, (2 - 5.5) / 90, 1.0]), atol=1e-5)

    nothing = spatial_expectation_3d(des, descriptors, 0.001, torch.zeros(1, H, W), K, _pose(0.0, (1.0, 2.0, 3.0)))
    assert torch.allclose(nothing[0, 0], torch.tensor([1.0, 2.0, 3.0]))  # the camera origin, not NaN


def test_excluded_pixels_are_left_out_of_the_softmax() -> None:
    des, descriptors = _with_minimum_at([(5, 7), (13, 2)])
    des[:, :, 2, 9] = 0.1  # the runner-up of both images
    excluded = torch.zeros(2, H, W, dtype=torch.bool)
    excluded[0, 7, 5] = True  # the best pixel of image 0 sees the robot
    keypoints = spatial_expectation_2d(des, descriptors, 0.001, excluded)
    assert torch.allclose(keypoints[:, 0], torch.tensor([[9.0, 2.0], [13.0, 2.0]]), atol=1e-4)
    depth_m = torch.ones(2, H, W)
    points = spatial_expectation_3d(des, descriptors, 0.001, depth_m, K, excluded=excluded)
    assert torch.allclose(points[0, 0], torch.tensor([(9 - 7.5) / 100, (2 - 5.5) / 90, 1.0]), atol=1e-5)
    # An image whose pixels are all excluded keeps them all rather than giving no keypoint.
    everything = torch.ones(2, H, W, dtype=torch.bool)
    assert torch.allclose(
        spatial_expectation_2d(des, descriptors, 0.001, everything), spatial_expectation_2d(des, descriptors, 0.001)
    )
    with pytest.raises(ValueError, match="do not fit"):
        spatial_expectation_2d(des, descriptors, 0.001, excluded[:1])


def test_gradients_reach_the_descriptor_set_and_the_images() -> None:
    gen = torch.Generator().manual_seed(3)
    des = torch.rand(2, D, H, W, generator=gen, requires_grad=True)
    descriptors = torch.rand(4, D, generator=gen, requires_grad=True)
    depth_m = 0.5 + torch.rand(2, H, W, generator=gen)
    depth_m[:, :3] = 0.0
    target = torch.rand(2, 4, 2, generator=gen) * W
    loss = (spatial_expectation_2d(des, descriptors, 0.5) - target).pow(2).sum()
    loss = loss + spatial_expectation_3d(des, descriptors, 0.5, depth_m, K).pow(2).sum()
    loss.backward()
    for tensor in (des, descriptors):
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all() and tensor.grad.abs().sum() > 0


def test_channel_spatial_expectation_finds_each_channels_peak() -> None:
    features = torch.zeros(2, 3, H, W)
    peaks = [[(1, 2), (15, 11), (8, 0)], [(0, 0), (3, 9), (10, 4)]]
    for b, row in enumerate(peaks):
        for c, (u, v) in enumerate(row):
            features[b, c, v, u] = 50.0
    points = channel_spatial_expectation_2d(features)
    assert points.shape == (2, 3, 2)
    assert torch.allclose(points, torch.tensor(peaks, dtype=torch.float32), atol=1e-3)
    flat = channel_spatial_expectation_2d(torch.zeros(1, 1, H, W, requires_grad=True))
    assert torch.allclose(flat, torch.tensor([[[(W - 1) / 2, (H - 1) / 2]]]))
    flat.sum().backward()


def test_rescaled_intrinsics_and_pixels_agree_with_projection() -> None:
    full, coarse = (480, 640), (60, 80)
    K_full = torch.tensor([[615.0, 0.0, 320.5], [0.0, 612.0, 241.0], [0.0, 0.0, 1.0]])
    K_coarse = rescale_intrinsics(K_full, full, coarse)
    p_C = torch.tensor([[0.1, -0.05, 0.8], [-0.2, 0.15, 1.1]])

    def project(K_: torch.Tensor) -> torch.Tensor:
        uvw = p_C @ K_.T
        return uvw[:, :2] / uvw[:, 2:]

    assert torch.allclose(rescale_uv(project(K_coarse), coarse, full), project(K_full), atol=1e-4)
    assert torch.allclose(rescale_uv(rescale_uv(project(K_full), full, coarse), coarse, full), project(K_full))
    # Back-projecting the coarse map's pixels with the coarse intrinsics lands on the same rays.
    rays = back_project(torch.ones(1, *coarse), K_coarse)[0]  # (60*80, 3)
    grid = torch.stack(torch.meshgrid(torch.arange(80.0), torch.arange(60.0), indexing="xy"), -1)  # (60, 80, 2)
    uv_full = rescale_uv(grid, coarse, full)
    rays_full = torch.cat([(uv_full.reshape(-1, 2) - K_full[:2, 2]) / K_full.diagonal()[:2], torch.ones(4800, 1)], 1)
    assert torch.allclose(rays, rays_full, atol=1e-5)


def test_resize_depth_nearest_never_blends_missing_depth() -> None:
    depth_m = torch.rand(2, 48, 64) + 0.5
    depth_m[:, ::2] = 0.0
    small = resize_depth_nearest(depth_m, (6, 8))
    assert small.shape == (2, 6, 8)
    values = set(depth_m.flatten().tolist())
    assert all(x in values for x in small.flatten().tolist())


def test_descriptor_set_comes_from_spread_out_masked_pixels() -> None:
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[2:10, 3:13] = True
    des = torch.rand(D, H, W, generator=torch.Generator().manual_seed(4))
    gen = torch.Generator().manual_seed(5)
    uv = farthest_point_pixels(mask, 4, torch.Generator().manual_seed(5))
    assert mask[uv[:, 1], uv[:, 0]].all()
    assert len({tuple(p) for p in uv.tolist()}) == 4
    spread = torch.cdist(uv.float(), uv.float()) + 1e3 * torch.eye(4)
    assert float(spread.min()) >= 4.0  # a 10 x 8 box: random picks would often sit side by side

    descriptors = sample_descriptor_set(des, mask, count=4, generator=gen)
    assert descriptors.shape == (4, D)
    assert torch.equal(descriptors, des[:, uv[:, 1], uv[:, 0]].T)

    tiny = torch.zeros(H, W, dtype=torch.bool)
    tiny[0, :3] = True
    assert sample_descriptor_set(des, tiny, count=16).shape == (3, D)
    with pytest.raises(ValueError, match="no pixels"):
        sample_descriptor_set(des, torch.zeros(H, W, dtype=torch.bool))


def test_the_reference_mask_loses_its_border_but_keeps_enough_pixels() -> None:
    mask = torch.zeros(12, 16, dtype=torch.bool)
    mask[2:10, 3:13] = True  # 8 x 10
    inner = erode_keeping(mask, 1, at_least=16)
    expected = torch.zeros_like(mask)
    expected[3:9, 4:12] = True
    assert torch.equal(inner, expected)
    assert torch.equal(erode_keeping(mask, 2, at_least=16), erode_keeping(inner, 1, at_least=16))
    # a second erosion would leave 4 x 6 = 24 < 30 pixels: it stops after the first
    assert torch.equal(erode_keeping(mask, 3, at_least=30), inner)
    assert torch.equal(erode_keeping(mask, 1, at_least=100), mask)
    assert torch.equal(erode_keeping(mask, 0, at_least=1), mask)


def test_a_kernel_spreads_by_nothing_on_one_match_and_by_half_the_gap_between_two() -> None:
    des, descriptors = _with_minimum_at([(5, 7)])
    assert float(kernel_spread(des, descriptors, eta=0.01)[0, 0]) == pytest.approx(0.0, abs=1e-3)
    des[0, :, 7, 13] = 0.0  # a second, equal match 8 columns to the right: the expectation between them
    assert float(kernel_spread(des, descriptors, eta=0.01)[0, 0]) == pytest.approx(4.0, abs=1e-3)
    left_out = torch.zeros(1, H, W, dtype=torch.bool)
    left_out[0, 7, 13] = True
    assert float(kernel_spread(des, descriptors, 0.01, left_out)[0, 0]) == pytest.approx(0.0, abs=1e-3)


def _episode(des: np.ndarray) -> PolicyEpisode:
    """An episode with only descriptor images (what choosing the sharpest cells reads)."""
    t = len(des)
    camera = CameraSpec("left", np.eye(3), np.eye(4), W, H)
    eye = np.repeat(np.eye(4)[None], t, axis=0)
    return PolicyEpisode(Path("demo"), eye, eye, np.zeros(t), np.zeros(t), np.eye(3), camera, des=des)


def test_the_sharpest_cells_leave_out_descriptors_that_match_elsewhere_too() -> None:
    """The left half of the object looks like something else in the training frames: its kernels split between
    the two, and sampling keeps to the right half."""
    gen = torch.Generator().manual_seed(6)
    reference = 1.0 + torch.rand(D, H, W, generator=gen)
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[4:8, 4:12] = True
    rows, cols = torch.meshgrid(torch.arange(4.0), torch.arange(8.0), indexing="ij")
    reference[:, 4:8, 4:12] = torch.stack([-3 * rows, -3 * cols, torch.full_like(rows, -10.0)])  # 3 apart
    frame = reference.clone()
    frame[:, 8:12, 4:8] = reference[:, 4:8, 4:8]  # a copy of the left half just below the object
    episodes = [_episode(np.stack([frame.numpy()] * 3)), _episode(reference[None].numpy())]
    rep = DescriptorKeypoints(descriptor_mode="fixed", keypoints=4, sharpest_fraction=0.5, eta=0.05)
    kept = sharpest_cells(reference, mask, rep, episodes)
    expected = torch.zeros_like(mask)
    expected[4:8, 8:12] = True
    assert torch.equal(kept, expected)
    everything = DescriptorKeypoints(descriptor_mode="fixed", keypoints=30, sharpest_fraction=0.5, eta=0.05)
    assert int(sharpest_cells(reference, mask, everything, episodes).sum()) == 30  # never fewer than P cells
    with pytest.raises(ValueError, match="descriptor images"):
        sharpest_cells(reference, mask, rep, [])
