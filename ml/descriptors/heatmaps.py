"""Looking at descriptor images: correspondence heatmaps, best matches, overlays and false-colour pictures.

Pixels are (u, v) = (column, row); descriptor images are (D, H, W) tensors.
"""

from __future__ import annotations

import io
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch
from PIL import Image, ImageDraw
from torch import Tensor


class BestMatch(NamedTuple):
    uv: tuple[int, int]  # (u, v) = (col, row)
    distance: float  # L2 distance in descriptor space


def _check_image(des: Tensor) -> None:
    if des.ndim != 3:
        raise ValueError(f"expected a descriptor image (D, H, W), got {tuple(des.shape)}")


def descriptor_at(des: Tensor, uv: tuple[int, int] | Tensor) -> Tensor:
    """The descriptor (D,) at integer pixel uv = (u, v) of the descriptor image (D, H, W)."""
    _check_image(des)
    u, v = (int(x) for x in uv)
    _, h, w = des.shape
    if not (0 <= u < w and 0 <= v < h):
        raise IndexError(f"pixel (u={u}, v={v}) outside a {w}x{h} descriptor image")
    return des[:, v, u]


def squared_distance_image(des_target: Tensor, d: Tensor) -> Tensor:
    """||f(u, v) - d||^2 for every pixel of des_target (D, H, W) -> (H, W)."""
    _check_image(des_target)
    return (des_target - d.to(des_target)[:, None, None]).pow(2).sum(dim=0)


def heatmap(des_target: Tensor, d: Tensor, sigma: float) -> Tensor:
    """Correspondence heatmap exp(-||f(u, v) - d||^2 / sigma^2) over des_target (D, H, W) -> (H, W) in (0, 1]."""
    if sigma <= 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    return torch.exp(-squared_distance_image(des_target, d) / sigma**2)


def best_match(des_target: Tensor, d: Tensor) -> BestMatch:
    """The pixel of des_target (D, H, W) whose descriptor is nearest to d (D,), and that distance."""
    dist2 = squared_distance_image(des_target, d)
    flat = int(torch.argmin(dist2))
    w = dist2.shape[1]
    v, u = divmod(flat, w)
    return BestMatch((u, v), float(dist2[v, u].clamp(min=0).sqrt()))


def _as_numpy(x: Tensor | npt.ArrayLike) -> np.ndarray:
    if isinstance(x, Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _colormap(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (H, W) -> RGB uint8 (H, W, 3): matplotlib's 'jet' when installed, else a jet look-alike."""
    try:
        from matplotlib import colormaps
    except ImportError:
        x = values[..., None]
        # Piecewise-linear jet: blue -> cyan -> yellow -> red.
        rgb = np.clip(
            np.concatenate([1.5 - np.abs(4 * x - 3), 1.5 - np.abs(4 * x - 2), 1.5 - np.abs(4 * x - 1)], -1), 0, 1
        )
        return (rgb * 255).astype(np.uint8)
    return (colormaps["jet"](values)[..., :3] * 255).astype(np.uint8)


def _draw_reticle(draw: ImageDraw.ImageDraw, uv: tuple[int, int], radius: int) -> None:
    u, v = uv
    for colour, width in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        draw.ellipse((u - radius, v - radius, u + radius, v + radius), outline=colour, width=width)
        draw.line((u - 2 * radius, v, u - radius // 2, v), fill=colour, width=width)
        draw.line((u + radius // 2, v, u + 2 * radius, v), fill=colour, width=width)
        draw.line((u, v - 2 * radius, u, v - radius // 2), fill=colour, width=width)
        draw.line((u, v + radius // 2, u, v + 2 * radius), fill=colour, width=width)


def heatmap_overlay_png(
    rgb: npt.ArrayLike | Tensor,
    heat: npt.ArrayLike | Tensor,
    best_uv: tuple[int, int] | None,
    alpha: float = 0.5,
) -> bytes:
    """PNG bytes of the image (H, W, 3) uint8 blended with the colour-mapped heatmap (H, W), reticle at best_uv."""
    image = _as_numpy(rgb)
    values = _as_numpy(heat).astype(np.float64)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got {image.shape}")
    if values.shape != image.shape[:2]:
        raise ValueError(f"heatmap {values.shape} and image {image.shape[:2]} differ in size")
    values = np.nan_to_num(values, nan=0.0)
    low, high = float(values.min()), float(values.max())
    values = (values - low) / (high - low) if high > low else np.zeros_like(values)
    blended = (1 - alpha) * image.astype(np.float64) + alpha * _colormap(values).astype(np.float64)
    picture = Image.fromarray(np.clip(blended, 0, 255).astype(np.uint8), mode="RGB")
    if best_uv is not None:
        radius = max(3, min(picture.size) // 40)
        _draw_reticle(ImageDraw.Draw(picture), (int(best_uv[0]), int(best_uv[1])), radius)
    out = io.BytesIO()
    picture.save(out, format="PNG", compress_level=1)  # fast: overlays are made per click
    return out.getvalue()


def descriptor_image_rgb(des: Tensor) -> np.ndarray:
    """False-colour picture (H, W, 3) uint8 of a descriptor image (D, H, W).

    D <= 3: the channels (zero-padded to 3); D > 3: the first three principal components. Each channel is
    stretched to 0..255 on its own.
    """
    _check_image(des)
    d, h, w = des.shape
    x = des.detach().to(torch.float64).reshape(d, -1).t()  # (H*W, D)
    if d > 3:
        x = x - x.mean(dim=0, keepdim=True)
        _, _, v = torch.linalg.svd(x, full_matrices=False)
        x = x @ v[:3].t()  # (H*W, 3)
    elif d < 3:
        x = torch.cat([x, x.new_zeros(x.shape[0], 3 - d)], dim=1)
    low = x.min(dim=0).values
    span = (x.max(dim=0).values - low).clamp(min=1e-12)
    rgb = ((x - low) / span * 255).round().clamp(0, 255).to(torch.uint8)
    return rgb.reshape(h, w, 3).cpu().numpy()
