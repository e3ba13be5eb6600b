"""Pixelwise contrastive loss with hard-negative scaling, and non-match sampling [PDC].

Pixels are (u, v) = (column, row). Matches pull descriptors together with a squared L2 loss; non-matches push them
apart to a margin M with a (squared) hinge, split into non-matches on the object mask and on the background, each
averaged over its hard negatives (those still inside the margin).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor


class PixelPairs(NamedTuple):
    """N pixel pairs between image A and image B."""

    uv_a: Tensor  # (N, 2) long
    uv_b: Tensor  # (N, 2) long


class NonMatches(NamedTuple):
    """Non-matches drawn for a set of matches: the A pixel of match `match_index[i]` against B pixel `uv_b[i]`."""

    match_index: Tensor  # (N,) long, indexes the matches
    uv_b: Tensor  # (N, 2) long

    def pairs(self, matches: PixelPairs) -> PixelPairs:
        """The explicit (uv_a, uv_b) pairs."""
        return PixelPairs(matches.uv_a[self.match_index], self.uv_b)


class ContrastiveLossConfig(BaseModel):
    """Weights and margins of the pixelwise contrastive loss; defaults are PDC's."""

    model_config = ConfigDict(extra="forbid")

    margin_masked: float = Field(default=0.5, gt=0.0)  # M for non-matches on the object mask
    margin_background: float = Field(default=0.5, gt=0.0)  # M for non-matches on the background
    match_weight: float = Field(default=1.0, ge=0.0)
    non_match_weight: float = Field(default=1.0, ge=0.0)
    # Divide each non-match loss by the number of non-matches with positive loss instead of by all of them.
    hard_negative_scaling: bool = True
    squared_hinge: bool = True  # max(0, M - ||d_a - d_b||)^2, else max(0, M - ||d_a - d_b||)


@dataclass(frozen=True)
class LossTerms:
    """The loss and its parts; tensors are scalars that carry gradients."""

    total: Tensor
    match_loss: Tensor
    masked_non_match_loss: Tensor
    background_non_match_loss: Tensor
    num_matches: int
    num_masked_non_matches: int
    num_background_non_matches: int
    num_hard_masked: int
    num_hard_background: int

    def logs(self) -> dict[str, float]:
        """Plain numbers for metric logging."""
        return {
            "loss": float(self.total.detach()),
            "match_loss": float(self.match_loss.detach()),
            "masked_non_match_loss": float(self.masked_non_match_loss.detach()),
            "background_non_match_loss": float(self.background_non_match_loss.detach()),
            "num_matches": float(self.num_matches),
            "num_hard_masked": float(self.num_hard_masked),
            "num_hard_background": float(self.num_hard_background),
            "fraction_hard_masked": self.num_hard_masked / max(self.num_masked_non_matches, 1),
            "fraction_hard_background": self.num_hard_background / max(self.num_background_non_matches, 1),
        }


def _flat_descriptors(des: Tensor) -> tuple[Tensor, int | None]:
    """(D, H, W) or (1, D, H, W) -> ((H*W, D), W); an already flat (N, D) -> ((N, D), None)."""
    if des.ndim == 4:
        if des.shape[0] != 1:
            raise ValueError(f"one image pair at a time: got a batch of {des.shape[0]}")
        des = des[0]
    if des.ndim == 3:
        d, _, w = des.shape
        return des.reshape(d, -1).t(), int(w)
    if des.ndim == 2:
        return des, None
    raise ValueError(f"expected descriptors (D, H, W), (1, D, H, W) or flat (N, D), got {tuple(des.shape)}")


def _gather(flat: Tensor, width: int | None, pixels: Tensor) -> Tensor:
    """Descriptors at `pixels`: (N, 2) uv for an image, or (N,) flat indices. -> (N, D)"""
    if pixels.ndim == 2:
        if width is None:
            raise ValueError("flat descriptors need flat pixel indices (N,), not uv (N, 2)")
        index = pixels[:, 1].long() * width + pixels[:, 0].long()
    else:
        index = pixels.long()
    return flat[index]


def match_loss(d_a: Tensor, d_b: Tensor) -> Tensor:
    """Mean squared L2 distance between matched descriptors (N, D); 0 for no matches."""
    if d_a.shape[0] == 0:
        return d_a.sum() * 0.0
    return (d_a - d_b).pow(2).sum(dim=1).mean()


def non_match_loss(
    d_a: Tensor, d_b: Tensor, margin: float, hard_negative_scaling: bool = True, squared_hinge: bool = True
) -> tuple[Tensor, int]:
    """Hinge loss pushing non-matched descriptors (N, D) at least `margin` apart; returns (loss, number hard).

    With hard-negative scaling the summed loss is divided by the number of non-matches with positive loss (at
    least 1), so easy non-matches do not dilute the gradient as training progresses.
    """
    if d_a.shape[0] == 0:
        return d_a.sum() * 0.0, 0
    distance = torch.linalg.vector_norm(d_a - d_b, dim=1)
    hinge = (margin - distance).clamp(min=0.0)
    per_pair = hinge.pow(2) if squared_hinge else hinge
    num_hard = int((per_pair > 0).sum())
    denominator = max(num_hard, 1) if hard_negative_scaling else d_a.shape[0]
    return per_pair.sum() / denominator, num_hard


def _resolve(pairs: tuple[Tensor, Tensor], matches: PixelPairs) -> PixelPairs:
    """Explicit pairs from NonMatches, PixelPairs or a plain tuple (match-index form when its first part is 1-D)."""
    if isinstance(pairs, PixelPairs):
        return pairs
    first, uv_b = pairs
    if isinstance(pairs, NonMatches) or first.ndim == 1:
        return NonMatches(first, uv_b).pairs(matches)
    return PixelPairs(first, uv_b)


def pixelwise_contrastive_loss(
    des_a: Tensor,
    des_b: Tensor,
    matches: tuple[Tensor, Tensor],
    non_matches_masked: tuple[Tensor, Tensor],
    non_matches_background: tuple[Tensor, Tensor],
    config: ContrastiveLossConfig | None = None,
) -> LossTerms:
    """PDC's pixelwise contrastive loss for one image pair.

    des_a, des_b: (D, H, W) or (1, D, H, W) descriptor images with pixels given as (N, 2) uv, or flat (H*W, D)
    with pixels given as (N,) flat indices. matches: (uv_a, uv_b). Non-matches: `NonMatches` from
    `sample_non_matches` (or a plain (match_index (N,), uv_b) tuple), or explicit `PixelPairs`.
    total = match_weight * match_loss + non_match_weight * (masked + background non-match loss).
    """
    config = config if config is not None else ContrastiveLossConfig()
    flat_a, width_a = _flat_descriptors(des_a)
    flat_b, width_b = _flat_descriptors(des_b)

    def gather_pairs(pairs: PixelPairs) -> tuple[Tensor, Tensor]:
        return _gather(flat_a, width_a, pairs.uv_a), _gather(flat_b, width_b, pairs.uv_b)

    match_pairs = PixelPairs(*matches)
    m_loss = match_loss(*gather_pairs(match_pairs))
    masked = _resolve(non_matches_masked, match_pairs)
    background = _resolve(non_matches_background, match_pairs)
    masked_loss, num_hard_masked = non_match_loss(
        *gather_pairs(masked), config.margin_masked, config.hard_negative_scaling, config.squared_hinge
    )
    background_loss, num_hard_background = non_match_loss(
        *gather_pairs(background), config.margin_background, config.hard_negative_scaling, config.squared_hinge
    )
    total = config.match_weight * m_loss + config.non_match_weight * (masked_loss + background_loss)
    return LossTerms(
        total=total,
        match_loss=m_loss,
        masked_non_match_loss=masked_loss,
        background_non_match_loss=background_loss,
        num_matches=int(match_pairs.uv_a.shape[0]),
        num_masked_non_matches=int(masked.uv_a.shape[0]),
        num_background_non_matches=int(background.uv_a.shape[0]),
        num_hard_masked=num_hard_masked,
        num_hard_background=num_hard_background,
    )


def _sample_from_pool(
    pool_uv: Tensor,
    uv_b_matches: Tensor,
    count: int,
    exclusion_radius_px: float,
    generator: torch.Generator | None,
    max_rounds: int = 8,
) -> NonMatches:
    """`count` pixels of `pool_uv` (K, 2) per match, none within the radius of the match's B pixel."""
    num_matches = uv_b_matches.shape[0]
    device = uv_b_matches.device
    empty = NonMatches(
        torch.zeros(0, dtype=torch.long, device=device), torch.zeros(0, 2, dtype=torch.long, device=device)
    )
    if count <= 0 or num_matches == 0 or pool_uv.shape[0] == 0:
        return empty
    pick = torch.randint(pool_uv.shape[0], (num_matches, count), generator=generator, device=pool_uv.device)
    target = uv_b_matches[:, None, :].to(pool_uv.device)  # (M, 1, 2)

    def too_close(p: Tensor) -> Tensor:
        return (pool_uv[p] - target).float().pow(2).sum(-1) <= exclusion_radius_px**2  # (M, count)

    bad = too_close(pick)
    for _ in range(max_rounds):
        if not bool(bad.any()):
            break
        redraw = torch.randint(pool_uv.shape[0], pick.shape, generator=generator, device=pool_uv.device)
        pick = torch.where(bad, redraw, pick)
        bad = too_close(pick)
    keep = ~bad  # pixels still too close after the redraws (tiny pools) are dropped
    match_index = torch.arange(num_matches, device=pool_uv.device)[:, None].expand(-1, count)[keep]
    return NonMatches(match_index.to(device), pool_uv[pick[keep]].to(device))


def sample_non_matches(
    uv_b_matches: Tensor,
    mask_b: Tensor,
    per_match: int = 150,
    fraction_on_mask: float = 0.5,
    generator: torch.Generator | None = None,
    exclusion_radius_px: float = 2.0,
) -> tuple[NonMatches, NonMatches]:
    """Draw non-matches in image B for each of M matches: (on the object mask, on the background).

    uv_b_matches: (M, 2) long, each match's pixel in B; mask_b: (H, W) bool object mask of B. Each match gets
    round(per_match * fraction_on_mask) uniform pixels on the mask and the rest on the background, excluding pixels
    within `exclusion_radius_px` of its true match. Pixels that cannot be drawn (an empty mask, say) are left out.
    Each result pairs `match_index` (the A pixel is `uv_a[match_index]`) with the non-match's B pixel.
    """
    if mask_b.ndim != 2:
        raise ValueError(f"mask_b must be (H, W), got {tuple(mask_b.shape)}")
    if not 0.0 <= fraction_on_mask <= 1.0:
        raise ValueError(f"fraction_on_mask must be in [0, 1], got {fraction_on_mask}")
    mask_b = mask_b.bool()
    on_mask = round(per_match * fraction_on_mask)
    pools = (torch.nonzero(mask_b).flip(1), torch.nonzero(~mask_b).flip(1))  # (row, col) -> (u, v)
    gen_device = generator.device if generator is not None else torch.device("cpu")
    pools = (pools[0].to(gen_device), pools[1].to(gen_device))
    masked = _sample_from_pool(pools[0], uv_b_matches, on_mask, exclusion_radius_px, generator)
    background = _sample_from_pool(pools[1], uv_b_matches, per_match - on_mask, exclusion_radius_px, generator)
    return masked, background
