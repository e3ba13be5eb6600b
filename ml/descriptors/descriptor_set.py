"""Sampling the descriptor set {d_i}, i = 1..P, from one masked reference descriptor image (the paper: P = 16)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def erode_keeping(mask: Tensor, cells: int, at_least: int) -> Tensor:
    """`mask` (H, W) without its `cells`-wide border, eroding less where that would leave under `at_least` pixels.

    On a coarse descriptor map a border cell mixes the object with what is around it, and its descriptor matches
    neither well: the descriptor set is sampled inside.
    """
    eroded = mask.bool()
    for _ in range(cells):
        # a pixel stays when its whole 3x3 neighbourhood is in the mask (outside the image counts as in)
        inner = -F.max_pool2d(-eroded[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0.5
        if int(inner.sum()) < at_least:
            break
        eroded = inner
    return eroded


def farthest_point_pixels(mask: Tensor, count: int, generator: torch.Generator | None = None) -> Tensor:
    """`count` masked pixels spread over the mask (H, W) by farthest point sampling -> (P, 2) long uv.

    The first pixel is uniform over the mask; each next one maximises the pixel distance to those already chosen.
    P = min(count, number of masked pixels).
    """
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {tuple(mask.shape)}")
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    uv = torch.nonzero(mask.bool()).flip(1)  # (K, 2) as (u, v)
    if uv.shape[0] == 0:
        raise ValueError("the mask has no pixels to sample descriptors from")
    count = min(count, uv.shape[0])
    points = uv.to(torch.float32)
    gen_device = generator.device if generator is not None else torch.device("cpu")
    first = int(torch.randint(uv.shape[0], (1,), generator=generator, device=gen_device))
    chosen = [first]
    nearest = (points - points[first]).pow(2).sum(dim=1)  # squared distance to the chosen set, (K,)
    for _ in range(count - 1):
        nxt = int(torch.argmax(nearest))
        chosen.append(nxt)
        nearest = torch.minimum(nearest, (points - points[nxt]).pow(2).sum(dim=1))
    return uv[torch.tensor(chosen, device=uv.device)]


def sample_descriptor_set(
    des: Tensor, mask: Tensor, count: int = 16, generator: torch.Generator | None = None
) -> Tensor:
    """Descriptors (P, D) of the reference image des (D, H, W) at P spread-out pixels of mask (H, W)."""
    if des.ndim != 3 or des.shape[1:] != mask.shape:
        raise ValueError(f"descriptor image {tuple(des.shape)} and mask {tuple(mask.shape)} do not match")
    uv = farthest_point_pixels(mask.to(des.device), count, generator)
    return des[:, uv[:, 1], uv[:, 0]].t().contiguous()
