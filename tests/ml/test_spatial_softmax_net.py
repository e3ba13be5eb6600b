"""The AE / E2E baselines' spatial softmax encoder, the deep spatial autoencoder and its pretraining."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ml.policies.spatial_softmax import (
    SpatialAutoencoder,
    SpatialSoftmaxEncoder,
    autoencoder_loss,
    normalize_feature_points,
    pretrain_autoencoder,
)

H, W = 24, 32
RECON = (16, 12)  # (width, height)


def _squares(n: int, seed: int = 0, side: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """n dark images (n, H, W, 3) uint8 with a white square at a random place, and its masks (n, H, W) bool."""
    rng = np.random.default_rng(seed)
    images = np.full((n, H, W, 3), 20, dtype=np.uint8)
    masks = np.zeros((n, H, W), dtype=bool)
    for i in range(n):
        r, c = rng.integers(0, H - side + 1), rng.integers(0, W - side + 1)
        images[i, r : r + side, c : c + side] = 255
        masks[i, r : r + side, c : c + side] = True
    return images, masks


def test_encoder_shape_and_range() -> None:
    torch.manual_seed(0)
    encoder = SpatialSoftmaxEncoder(feature_points=5)
    points = encoder(torch.rand(3, 3, H, W))
    assert encoder.out_dim == 10
    assert points.shape == (3, 10)
    assert bool(((points >= -1) & (points <= 1)).all())
    assert float(encoder.temperature.detach()) == pytest.approx(1.0)


def test_normalize_feature_points_uses_pixel_centres() -> None:
    uv = torch.tensor([[0.0, 0.0], [15.0, 11.0], [7.5, 5.5]])
    out = normalize_feature_points(uv, (12, 16))
    expected = torch.tensor([[1 / 16 - 1, 1 / 12 - 1], [1 - 1 / 16, 1 - 1 / 12], [0.0, 0.0]])
    torch.testing.assert_close(out, expected)


def test_planted_peak_gives_feature_point_at_that_pixel() -> None:
    encoder = SpatialSoftmaxEncoder(feature_points=3)
    h, w = 12, 16
    features = torch.zeros(1, 3, h, w)
    features[0, 1, 4, 10] = 100.0  # channel 1 peaks at (u, v) = (10, 4); the others are flat
    points = encoder.points_from_features(features).reshape(1, 3, 2)
    torch.testing.assert_close(points[0, 1], torch.tensor([(10.5 / w) * 2 - 1, (4.5 / h) * 2 - 1]))
    torch.testing.assert_close(points[0, 0], torch.zeros(2), atol=1e-6, rtol=0)  # flat map -> image centre


def test_uniform_image_puts_every_point_at_the_centre() -> None:
    # Replicate padding gives the net no position cue of its own: a featureless image has no preferred location.
    torch.manual_seed(0)
    encoder = SpatialSoftmaxEncoder(feature_points=4, channels=(8, 8))
    with torch.no_grad():
        points = encoder(torch.full((2, 3, H, W), 0.3))
    torch.testing.assert_close(points, torch.zeros(2, 8), atol=1e-5, rtol=0)


def test_gradients_reach_every_encoder_parameter() -> None:
    torch.manual_seed(0)
    encoder = SpatialSoftmaxEncoder(feature_points=4, channels=(8, 8))
    points = encoder(torch.rand(2, 3, H, W))
    (points * torch.randn_like(points)).sum().backward()
    for name, param in encoder.named_parameters():
        assert param.grad is not None, name
        assert float(param.grad.abs().sum()) > 0, name


def test_autoencoder_shapes_and_targets() -> None:
    torch.manual_seed(0)
    model = SpatialAutoencoder(feature_points=4, recon_size=RECON, channels=(8, 8))
    rgb = torch.rand(2, 3, H, W)
    points, recon = model(rgb)
    assert points.shape == (2, 8)
    assert recon.shape == (2, 1, RECON[1], RECON[0])
    assert bool(((recon > 0) & (recon < 1)).all())
    target = SpatialAutoencoder.reconstruction_target(rgb, RECON)
    assert target.shape == recon.shape
    torch.testing.assert_close(
        target[:, 0, 0, 0], (rgb[:, :, :2, :2] * torch.tensor([0.299, 0.587, 0.114])[:, None, None]).sum(1).mean((1, 2))
    )
    mask = torch.zeros(1, H, W, dtype=torch.bool)
    mask[0, :2, :1] = True  # half of the top-left 2x2 block
    down = SpatialAutoencoder.downsample_mask(mask, RECON)
    assert down.shape == (1, 1, RECON[1], RECON[0])
    assert float(down[0, 0, 0, 0]) == pytest.approx(0.5)
    assert float(down.sum()) == pytest.approx(0.5)


def test_masked_loss_weighs_object_pixels_more() -> None:
    recon = torch.zeros(1, 1, 1, 2)
    target = torch.tensor([[[[1.0, 0.5]]]])
    mask = torch.tensor([[[[1.0, 0.0]]]])
    assert float(autoencoder_loss(recon, target)) == pytest.approx((1.0 + 0.25) / 2)
    assert float(autoencoder_loss(recon, target, mask, mask_weight=10.0)) == pytest.approx((10 * 1.0 + 0.25) / 11)
    assert float(autoencoder_loss(recon, target, torch.zeros_like(mask))) == pytest.approx((1.0 + 0.25) / 2)


def test_pretraining_reduces_reconstruction_loss() -> None:
    images, masks = _squares(32)
    losses: list[float] = []
    model = pretrain_autoencoder(
        images,
        None,
        steps=40,
        batch_size=8,
        lr=1e-2,
        feature_points=4,
        recon_size=RECON,
        on_step=lambda step, loss: losses.append(loss),
        channels=(16, 16),
    )
    assert len(losses) == 40
    assert not model.training
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3])
    with torch.no_grad():
        points = model.encoder(torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255)
    assert float(points.std(dim=0).mean()) > 0.1  # the points follow the square instead of collapsing to constants
    masked: list[float] = []
    pretrain_autoencoder(
        images,
        masks,
        steps=2,
        batch_size=4,
        feature_points=4,
        recon_size=RECON,
        on_step=lambda step, loss: masked.append(loss),
        channels=(8, 8),
    )
    assert len(masked) == 2 and all(np.isfinite(masked))


def test_pretraining_is_deterministic_for_a_seed() -> None:
    images, masks = _squares(8)

    def train(seed: int) -> dict[str, torch.Tensor]:
        model = pretrain_autoencoder(
            images, masks, steps=3, batch_size=4, seed=seed, feature_points=4, recon_size=RECON, channels=(8, 8)
        )
        return model.state_dict()

    a, b, c = train(1), train(1), train(2)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert any(not torch.equal(a[key], c[key]) for key in a)
