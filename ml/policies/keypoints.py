"""The correspondence function f^C: descriptor set + descriptor image -> 2D or 3D keypoints, all differentiable.

For each descriptor d_i a softmax of -||f(u, v) - d_i||^2 / eta over the pixels gives a soft location; its spatial
expectation is the 2D keypoint (DD-2D) or, through depth, the 3D keypoint (DD-3D). Keypoints are in the pixel
coordinates of the descriptor image they were computed on ((u, v) = (column, row)); the paper uses the stride-8 map,
and `rescale_uv` / `rescale_intrinsics` / `resize_depth_nearest` move between that map and the full image.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _pixel_grid(h: int, w: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """Flat u (column) and v (row) coordinates of an (h, w) image, each (h*w,)."""
    v, u = torch.meshgrid(
        torch.arange(h, dtype=like.dtype, device=like.device),
        torch.arange(w, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return u.reshape(-1), v.reshape(-1)


def descriptor_logits(des: Tensor, descriptors: Tensor, eta: float | Tensor) -> Tensor:
    """-||f(u, v) - d_i||^2 / eta for des (B, D, H, W) and descriptors (P, D) or (B, P, D) -> (B, P, H*W)."""
    if des.ndim != 4:
        raise ValueError(f"expected descriptor images (B, D, H, W), got {tuple(des.shape)}")
    b, d = des.shape[:2]
    if descriptors.ndim == 2:
        descriptors = descriptors.unsqueeze(0).expand(b, -1, -1)
    if descriptors.ndim != 3 or descriptors.shape[0] != b or descriptors.shape[2] != d:
        raise ValueError(f"descriptors {tuple(descriptors.shape)} do not fit descriptor images {tuple(des.shape)}")
    flat = des.reshape(b, d, -1)  # (B, D, N)
    descriptors = descriptors.to(flat)
    # ||f||^2 - 2 f.d + ||d||^2 keeps memory at (B, P, N) instead of (B, P, D, N).
    dist2 = flat.pow(2).sum(dim=1, keepdim=True) - 2 * descriptors @ flat + descriptors.pow(2).sum(-1, keepdim=True)
    return -dist2 / eta


def correspondence_weights(des: Tensor, descriptors: Tensor, eta: float | Tensor) -> Tensor:
    """Per-descriptor softmax over pixels: des (B, D, H, W), descriptors (P, D) -> (B, P, H, W), summing to 1."""
    b, _, h, w = des.shape
    return torch.softmax(descriptor_logits(des, descriptors, eta), dim=-1).reshape(b, -1, h, w)


def _keep_out(logits: Tensor, excluded: Tensor | None) -> Tensor:
    """`logits` (B, P, N) with the pixels of `excluded` (B, H, W) bool set to -inf; an image whose pixels are all
    excluded keeps them all (a keypoint somewhere beats none)."""
    if excluded is None:
        return logits
    b = logits.shape[0]
    if excluded.shape[0] != b or excluded[0].numel() != logits.shape[-1]:
        raise ValueError(f"excluded pixels {tuple(excluded.shape)} do not fit {b} images of {logits.shape[-1]} pixels")
    out = excluded.reshape(b, 1, -1).bool()
    out = out & ~out.all(dim=-1, keepdim=True)
    return logits.masked_fill(out, float("-inf"))


def _kernel_weights(des: Tensor, descriptors: Tensor, eta: float | Tensor, excluded: Tensor | None) -> Tensor:
    """Each descriptor's softmax over the pixels of `des` (B, D, H, W), `excluded` left out -> (B, P, H*W)."""
    return torch.softmax(_keep_out(descriptor_logits(des, descriptors, eta), excluded), dim=-1)


def spatial_expectation_2d(
    des: Tensor, descriptors: Tensor, eta: float | Tensor, excluded: Tensor | None = None
) -> Tensor:
    """2D keypoints: expected (u, v) under softmax(-||f(u, v) - d_i||^2 / eta). -> (B, P, 2)

    Pixels of `excluded` (B, H, W) bool are left out of the softmax (the robot's, say).
    """
    weights = _kernel_weights(des, descriptors, eta, excluded)
    u, v = _pixel_grid(des.shape[-2], des.shape[-1], weights)
    return torch.stack([weights @ u, weights @ v], dim=-1)


def kernel_spread(des: Tensor, descriptors: Tensor, eta: float | Tensor, excluded: Tensor | None = None) -> Tensor:
    """How far each correspondence kernel spreads about its expectation, in map cells: sqrt(E|uv - E[uv]|^2) under
    the softmax of `spatial_expectation_2d` (pixels of `excluded` left out). -> (B, P)

    A kernel whose weight lies in one blob gives a keypoint on it; one spread over several places gives their mean,
    which may lie on none of them."""
    weights = _kernel_weights(des, descriptors, eta, excluded)
    u, v = _pixel_grid(des.shape[-2], des.shape[-1], weights)
    mean_u, mean_v = weights @ u, weights @ v
    second_moment = weights @ (u * u + v * v)
    return (second_moment - mean_u * mean_u - mean_v * mean_v).clamp_min(0).sqrt()


def back_project(depth_m: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points p_C (B, H*W, 3) of every pixel of depth_m (B, H, W) with intrinsics K (B, 3, 3)."""
    b, h, w = depth_m.shape
    u, v = _pixel_grid(h, w, depth_m)
    K = K.to(depth_m).expand(b, 3, 3)
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]  # (B, 1)
    z = depth_m.reshape(b, -1)
    return torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=-1)


def spatial_expectation_3d(
    des: Tensor,
    descriptors: Tensor,
    eta: float | Tensor,
    depth_m: Tensor,
    K: Tensor,
    X_WC: Tensor | None = None,
    excluded: Tensor | None = None,
) -> Tensor:
    """3D keypoints: expected back-projected point under the descriptor softmax. -> (B, P, 3)

    depth_m (B, H, W) in metres at the descriptor image's resolution, K (B, 3, 3) or (3, 3) its intrinsics. Pixels
    with no depth (<= 0 or not finite) and those of `excluded` (B, H, W) bool are left out of the softmax. Points
    are in the camera frame, or in the world frame when the camera pose X_WC (B, 4, 4) or (4, 4) is given. A
    keypoint whose image has no depth at all comes out as the camera origin.
    """
    b, _, h, w = des.shape
    if depth_m.shape != (b, h, w):
        raise ValueError(f"depth {tuple(depth_m.shape)} must be (B, H, W) = {(b, h, w)} like the descriptors")
    logits = _keep_out(descriptor_logits(des, descriptors, eta), excluded)  # (B, P, N)
    valid = (torch.isfinite(depth_m) & (depth_m > 0)).reshape(b, 1, -1)
    depth = torch.where(valid.reshape(b, h, w), depth_m, torch.zeros_like(depth_m))
    # A softmax restricted to the valid pixels; an image with none gives all-zero weights instead of NaN.
    shift = logits.masked_fill(~valid, float("-inf")).amax(dim=-1, keepdim=True)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift)).detach()
    expo = torch.exp((logits - shift).masked_fill(~valid, float("-inf")))
    weights = expo / expo.sum(dim=-1, keepdim=True).clamp(min=torch.finfo(expo.dtype).tiny)
    p_C = weights @ back_project(depth, K.to(des))  # (B, P, 3)
    if X_WC is None:
        return p_C
    X_WC = X_WC.to(p_C).expand(b, 4, 4)
    return p_C @ X_WC[:, :3, :3].transpose(1, 2) + X_WC[:, None, :3, 3]


def channel_spatial_expectation_2d(features: Tensor, temperature: float | Tensor = 1.0) -> Tensor:
    """Spatial softmax per channel (Levine et al. 2016): expected (u, v) of each channel of (B, C, H, W) -> (B, C, 2).

    The softmax is over softmax(features / temperature); coordinates are pixels of the feature map.
    """
    if features.ndim != 4:
        raise ValueError(f"expected features (B, C, H, W), got {tuple(features.shape)}")
    b, c, h, w = features.shape
    weights = torch.softmax(features.reshape(b, c, -1) / temperature, dim=-1)  # (B, C, N)
    u, v = _pixel_grid(h, w, weights)
    return torch.stack([weights @ u, weights @ v], dim=-1)


def rescale_uv(uv: Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> Tensor:
    """Map pixel coordinates (..., 2) between two resolutions of the same view (pixel centres, align_corners=False).

    This is the geometry of DenseDescriptorNet's bilinear upsampling: coarse pixel j sits at (j + 0.5) * s - 0.5.
    """
    sx = to_hw[1] / from_hw[1]
    sy = to_hw[0] / from_hw[0]
    scale = torch.tensor([sx, sy], dtype=uv.dtype, device=uv.device)
    return (uv + 0.5) * scale - 0.5


def rescale_intrinsics(K: Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> Tensor:
    """Intrinsics (..., 3, 3) of an image of size from_hw re-expressed for the same view at to_hw."""
    sx = to_hw[1] / from_hw[1]
    sy = to_hw[0] / from_hw[0]
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def resize_depth_nearest(depth_m: Tensor, to_hw: tuple[int, int]) -> Tensor:
    """Depth (B, H, W) sampled at the pixel centres of a to_hw grid of the same view (never mixes in missing depth)."""
    h, w = depth_m.shape[-2:]
    rows = ((torch.arange(to_hw[0], device=depth_m.device) + 0.5) * (h / to_hw[0])).long().clamp(max=h - 1)
    cols = ((torch.arange(to_hw[1], device=depth_m.device) + 0.5) * (w / to_hw[1])).long().clamp(max=w - 1)
    return depth_m[:, rows[:, None], cols[None, :]]
