"""Pixelwise contrastive loss [PDC]: what a gradient step does, when the loss is zero, hard-negative scaling."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from ml.correspondence.loss import (
    ContrastiveLossConfig,
    NonMatches,
    PixelPairs,
    pixelwise_contrastive_loss,
    sample_non_matches,
)

D, H, W = 3, 8, 10


def _pairs(uv_a: list[tuple[int, int]], uv_b: list[tuple[int, int]]) -> PixelPairs:
    return PixelPairs(torch.tensor(uv_a, dtype=torch.long), torch.tensor(uv_b, dtype=torch.long))


def _distances(des_a: torch.Tensor, des_b: torch.Tensor, pairs: PixelPairs) -> torch.Tensor:
    d_a = des_a[:, pairs.uv_a[:, 1], pairs.uv_a[:, 0]]
    d_b = des_b[:, pairs.uv_b[:, 1], pairs.uv_b[:, 0]]
    return (d_a - d_b).norm(dim=0)


def test_a_gradient_step_pulls_matches_together_and_pushes_non_matches_apart() -> None:
    gen = torch.Generator().manual_seed(0)
    # Small descriptors: every pair starts inside the margin. Each pixel is used once, so each pixel's gradient
    # comes from one term only.
    des_a = (0.05 * torch.randn(D, H, W, generator=gen)).requires_grad_()
    des_b = (0.05 * torch.randn(D, H, W, generator=gen)).requires_grad_()
    matches = _pairs([(0, 0), (1, 0), (2, 0)], [(0, 1), (1, 1), (2, 1)])
    masked = _pairs([(3, 0), (4, 0)], [(3, 1), (4, 1)])
    background = _pairs([(5, 0), (6, 0)], [(5, 1), (6, 1)])
    before = [_distances(des_a, des_b, p).detach() for p in (matches, masked, background)]
    assert (before[1] < 0.5).all() and (before[2] < 0.5).all()

    terms = pixelwise_contrastive_loss(des_a, des_b, matches, masked, background)
    assert terms.num_matches == 3 and terms.num_hard_masked == 2 and terms.num_hard_background == 2
    assert torch.allclose(terms.total, terms.match_loss + terms.masked_non_match_loss + terms.background_non_match_loss)
    terms.total.backward()
    with torch.no_grad():
        for des in (des_a, des_b):
            assert des.grad is not None
            des -= 0.1 * des.grad
    after = [_distances(des_a, des_b, p).detach() for p in (matches, masked, background)]
    assert (after[0] < before[0]).all()
    assert (after[1] > before[1]).all() and (after[2] > before[2]).all()


def test_zero_loss_when_matches_coincide_and_non_matches_are_beyond_the_margin() -> None:
    u, v = torch.meshgrid(torch.arange(W), torch.arange(H), indexing="xy")
    des = torch.stack([u, v, torch.zeros_like(u)]).float().requires_grad_()  # (3, H, W): pixels 1 apart
    matches = _pairs([(1, 1), (4, 2)], [(1, 1), (4, 2)])
    masked = _pairs([(1, 1), (4, 2)], [(2, 1), (4, 5)])
    background = _pairs([(1, 1)], [(7, 7)])
    terms = pixelwise_contrastive_loss(des, des, matches, masked, background)
    assert float(terms.total.detach()) == 0.0
    assert terms.num_hard_masked == 0 and terms.num_hard_background == 0
    terms.total.backward()
    assert des.grad is not None and torch.isfinite(des.grad).all() and float(des.grad.abs().sum()) == 0.0


def test_hard_negative_scaling_divides_by_the_hard_ones() -> None:
    # Flat descriptors (N, 1), pixels as flat indices: non-match distances 0.1, 0.2, 1.0, 2.0 against margin 0.5.
    des_a = torch.zeros(4, 1)
    des_b = torch.tensor([[0.1], [0.2], [1.0], [2.0]])
    idx = torch.arange(4)
    matches = PixelPairs(idx[:0], idx[:0])
    non_matches = PixelPairs(idx, idx)
    hinge_sum = 0.4**2 + 0.3**2
    scaled = pixelwise_contrastive_loss(des_a, des_b, matches, non_matches, non_matches)
    assert scaled.num_hard_masked == 2
    assert float(scaled.masked_non_match_loss) == pytest.approx(hinge_sum / 2)
    assert float(scaled.match_loss) == 0.0
    plain = pixelwise_contrastive_loss(
        des_a, des_b, matches, non_matches, non_matches, ContrastiveLossConfig(hard_negative_scaling=False)
    )
    assert float(plain.masked_non_match_loss) == pytest.approx(hinge_sum / 4)
    linear = pixelwise_contrastive_loss(
        des_a, des_b, matches, non_matches, non_matches, ContrastiveLossConfig(squared_hinge=False)
    )
    assert float(linear.background_non_match_loss) == pytest.approx((0.4 + 0.3) / 2)


def test_weights_and_margins_enter_the_total() -> None:
    des_a = torch.zeros(3, 1)
    des_b = torch.tensor([[0.3], [0.1], [0.2]])
    pairs = PixelPairs(torch.arange(3), torch.arange(3))
    config = ContrastiveLossConfig(match_weight=2.0, non_match_weight=0.5, margin_masked=1.0, margin_background=0.25)
    terms = pixelwise_contrastive_loss(des_a, des_b, pairs, pairs, pairs, config)
    assert float(terms.match_loss) == pytest.approx((0.09 + 0.01 + 0.04) / 3)
    assert float(terms.masked_non_match_loss) == pytest.approx((0.7**2 + 0.9**2 + 0.8**2) / 3)
    assert float(terms.background_non_match_loss) == pytest.approx((0.15**2 + 0.05**2) / 2)
    expected = 2.0 * terms.match_loss + 0.5 * (terms.masked_non_match_loss + terms.background_non_match_loss)
    assert float(terms.total) == pytest.approx(float(expected))
    assert terms.logs()["fraction_hard_background"] == pytest.approx(2 / 3)


def test_no_non_matches_gives_zero_terms_not_nan() -> None:
    des = torch.rand(D, H, W, requires_grad=True)
    matches = _pairs([(0, 0)], [(1, 1)])
    empty = NonMatches(torch.zeros(0, dtype=torch.long), torch.zeros(0, 2, dtype=torch.long))
    terms = pixelwise_contrastive_loss(des, des, matches, empty, empty)
    assert float(terms.masked_non_match_loss.detach()) == 0.0 and torch.isfinite(terms.total)
    terms.total.backward()


def test_config_defaults_are_pdcs_and_bad_values_are_refused() -> None:
    config = ContrastiveLossConfig()
    assert (config.margin_masked, config.margin_background) == (0.5, 0.5)
    assert config.hard_negative_scaling and config.squared_hinge
    with pytest.raises(ValidationError):
        ContrastiveLossConfig(margin_masked=0.0)
    with pytest.raises(ValidationError):
        ContrastiveLossConfig.model_validate({"margin": 0.5})


def test_sampled_non_matches_split_between_mask_and_background_and_avoid_the_match() -> None:
    mask = torch.zeros(20, 24, dtype=torch.bool)
    mask[5:15, 6:18] = True
    uv_b = torch.tensor([[6, 5], [10, 10], [17, 14], [0, 0]])  # (u, v); the last match is on the background
    gen = torch.Generator().manual_seed(3)
    masked, background = sample_non_matches(uv_b, mask, per_match=10, fraction_on_mask=0.4, generator=gen)
    assert masked.uv_b.shape == (4 * 4, 2) and background.uv_b.shape == (4 * 6, 2)
    assert mask[masked.uv_b[:, 1], masked.uv_b[:, 0]].all()
    assert not mask[background.uv_b[:, 1], background.uv_b[:, 0]].any()
    for part in (masked, background):
        offset = (part.uv_b - uv_b[part.match_index]).float().norm(dim=1)
        assert (offset > 2.0).all()
    assert torch.equal(torch.bincount(masked.match_index), torch.full((4,), 4))

    again = sample_non_matches(
        uv_b, mask, per_match=10, fraction_on_mask=0.4, generator=torch.Generator().manual_seed(3)
    )
    assert torch.equal(again[0].uv_b, masked.uv_b) and torch.equal(again[1].uv_b, background.uv_b)


def test_sampled_non_matches_feed_the_loss_as_named_or_plain_tuples() -> None:
    gen = torch.Generator().manual_seed(1)
    des_a, des_b = torch.rand(D, H, W, generator=gen), torch.rand(D, H, W, generator=gen)
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[2:6, 3:8] = True
    matches = _pairs([(3, 2), (7, 5)], [(4, 3), (6, 4)])
    masked, background = sample_non_matches(matches.uv_b, mask, per_match=20, generator=gen)
    named = pixelwise_contrastive_loss(des_a, des_b, matches, masked, background)
    plain = pixelwise_contrastive_loss(
        des_a,
        des_b,
        (matches.uv_a, matches.uv_b),
        (masked.match_index, masked.uv_b),
        (background.match_index, background.uv_b),
    )
    explicit = pixelwise_contrastive_loss(des_a, des_b, matches, masked.pairs(matches), background.pairs(matches))
    for other in (plain, explicit):
        assert torch.allclose(named.total, other.total)
    assert named.num_masked_non_matches == 2 * 10 and named.num_background_non_matches == 2 * 10


def test_empty_mask_gives_only_background_non_matches() -> None:
    uv_b = torch.tensor([[1, 1]])
    masked, background = sample_non_matches(uv_b, torch.zeros(6, 6, dtype=torch.bool), per_match=8)
    assert masked.uv_b.shape == (0, 2) and background.uv_b.shape == (4, 2)
