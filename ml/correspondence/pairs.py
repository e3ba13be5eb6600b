"""Training pairs from demonstrations alone: two views of the same time step, their matches and non-matches.

Matches come from depth, intrinsics and camera poses (ml/correspondence/matches.py), object masks from 3D background
subtraction (ml/correspondence/masks.py); no label image is read. Frames are loaded once and kept in memory at
training size.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ml.correspondence.augment import AugmentConfig, random_affine, warp_image, warp_points
from ml.correspondence.loss import NonMatches, sample_non_matches
from ml.correspondence.masks import object_mask
from ml.correspondence.matches import find_correspondences, photometric_consistent, sample_pixels
from ml.frames import FrameImages, load_frame, open_episode


@dataclass
class TrainingPair:
    """Images A and B with matches (uv_a[i] <-> uv_b[i]) and non-matches on B's mask and background."""

    image_a: torch.Tensor  # (3, H, W)
    image_b: torch.Tensor  # (3, H, W)
    uv_a: torch.Tensor  # (M, 2) long
    uv_b: torch.Tensor  # (M, 2) long
    non_match_masked: NonMatches  # (index of the match, uv in B) on B's object mask
    non_match_background: NonMatches


@dataclass
class _View:
    frame: FrameImages
    mask: np.ndarray  # (H, W) bool, from depth alone


class CorrespondencePairs:
    """Samples training pairs from a set of recorded episodes."""

    def __init__(
        self,
        episode_paths: list[Path],
        size: tuple[int, int],
        *,
        matches_per_pair: int,
        non_matches_per_match: int,
        fraction_on_mask: float,
        augment: bool,
        photometric_max_diff: float | None,
        static_scene_pairs: bool = False,
        crop_size: tuple[int, int] | None = None,
    ) -> None:
        if not episode_paths:
            raise ValueError("no episodes to train on")
        self.size = size
        self.matches_per_pair = matches_per_pair
        self.non_matches_per_match = non_matches_per_match
        self.fraction_on_mask = fraction_on_mask
        self.augment = AugmentConfig() if augment else None
        self.photometric_max_diff = photometric_max_diff
        self.static_scene_pairs = static_scene_pairs
        if crop_size is not None and (crop_size[0] > size[0] or crop_size[1] > size[1]):
            raise ValueError(f"crop_size {crop_size} is larger than the training image size {size}")
        self.crop_size = None if crop_size is None or tuple(crop_size) == tuple(size) else crop_size
        self.views: list[list[dict[str, _View]]] = []  # episode -> frame -> camera -> view
        for path in episode_paths:
            reader = open_episode(path)
            cameras = sorted(reader.camera_names())
            if len(cameras) < 2:
                raise ValueError(f"episode {path} has {len(cameras)} camera(s); pairs need two views")
            frames = []
            for index in range(len(reader)):
                frames.append({c: self._view(load_frame(reader, index, c, size)) for c in cameras})
            self.views.append(frames)
        self.cameras = cameras

    @staticmethod
    def _view(frame: FrameImages) -> _View:
        return _View(frame, object_mask(frame.depth_mm, frame.K, frame.X_WC, frame.X_WE))

    @property
    def frame_count(self) -> int:
        return sum(len(e) for e in self.views)

    def _pick(self, rng: np.random.Generator) -> tuple[_View, _View]:
        episode = self.views[int(rng.integers(len(self.views)))]
        t = int(rng.integers(len(episode)))
        cam_a, cam_b = rng.choice(self.cameras, size=2, replace=False)
        if self.static_scene_pairs and rng.random() < 0.5:
            return episode[t][cam_a], episode[int(rng.integers(len(episode)))][cam_a]
        return episode[t][cam_a], episode[t][cam_b]

    def sample(self, rng: np.random.Generator, generator: torch.Generator) -> TrainingPair | None:
        """One pair, or None when this draw has no usable matches (e.g. the object is out of view)."""
        a, b = self._pick(rng)
        if a.mask.sum() < 10 or b.mask.sum() < 10:
            return None
        uv = sample_pixels(a.mask, self.matches_per_pair * 2, rng)
        fa, fb = a.frame, b.frame
        m = find_correspondences(fa.depth_mm, fa.K, fa.X_WC, fb.depth_mm, fb.K, fb.X_WC, uv)
        uv_a, uv_b = m.uv_a, m.uv_b
        if self.photometric_max_diff is not None and len(uv_a):
            keep = photometric_consistent(fa.rgb, fb.rgb, uv_a, uv_b, self.photometric_max_diff)
            uv_a, uv_b = uv_a[keep], uv_b[keep]
        image_a, image_b = fa.rgb_tensor(), fb.rgb_tensor()
        mask_b = torch.from_numpy(b.mask)
        if self.augment is not None:
            h, w = mask_b.shape
            M_a, M_b = random_affine(self.augment, rng, (w, h)), random_affine(self.augment, rng, (w, h))
            image_a, image_b = warp_image(image_a, M_a, "bilinear"), warp_image(image_b, M_b, "bilinear")
            mask_b = warp_image(mask_b[None].float(), M_b, "nearest")[0] > 0.5
            uv_a, in_a = warp_points(uv_a, M_a, (w, h))
            uv_b, in_b = warp_points(uv_b, M_b, (w, h))
            keep = in_a & in_b
            uv_a, uv_b = np.round(uv_a[keep]).astype(np.int64), np.round(uv_b[keep]).astype(np.int64)
        if self.crop_size is not None and len(uv_a):
            image_a, image_b, mask_b, uv_a, uv_b = self._crop(rng, image_a, image_b, mask_b, uv_a, uv_b)
        if len(uv_a) == 0:
            return None
        if len(uv_a) > self.matches_per_pair:
            pick = rng.choice(len(uv_a), self.matches_per_pair, replace=False)
            uv_a, uv_b = uv_a[pick], uv_b[pick]
        ua, ub = torch.as_tensor(uv_a, dtype=torch.long), torch.as_tensor(uv_b, dtype=torch.long)
        masked, background = sample_non_matches(
            ub,
            mask_b,
            per_match=self.non_matches_per_match,
            fraction_on_mask=self.fraction_on_mask,
            generator=generator,
        )
        return TrainingPair(image_a, image_b, ua, ub, masked, background)

    def _crop(
        self,
        rng: np.random.Generator,
        image_a: torch.Tensor,
        image_b: torch.Tensor,
        mask_b: torch.Tensor,
        uv_a: np.ndarray,
        uv_b: np.ndarray,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
        """Cut each view to a `crop_size` window around its matches; keep the matches inside both windows."""
        assert self.crop_size is not None
        origin_a = _window(uv_a, self.crop_size, image_a.shape[-2:], rng)
        origin_b = _window(uv_b, self.crop_size, image_b.shape[-2:], rng)
        uv_a, uv_b = uv_a - origin_a, uv_b - origin_b
        cw, ch = self.crop_size
        keep = _inside(uv_a, cw, ch) & _inside(uv_b, cw, ch)
        (ua, va), (ub, vb) = origin_a, origin_b
        return (
            image_a[:, va : va + ch, ua : ua + cw],
            image_b[:, vb : vb + ch, ub : ub + cw],
            mask_b[vb : vb + ch, ub : ub + cw],
            uv_a[keep],
            uv_b[keep],
        )


def _window(
    uv: np.ndarray, crop_wh: tuple[int, int], image_hw: tuple[int, ...], rng: np.random.Generator
) -> np.ndarray:
    """The top-left pixel (u, v) of a random crop_wh window inside the image that holds as much of the points'
    bounding box as fits (the box sits anywhere in the window)."""
    size = np.array(crop_wh)
    limit = np.array([image_hw[1], image_hw[0]]) - size  # largest origin
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    # Origins that keep the box inside: hi - size + 1 <= origin <= lo; a box wider than the window is centred.
    first, last = hi - size + 1, lo
    centre = (lo + hi) // 2 - size // 2
    origin = [int(rng.integers(a, b + 1)) if a <= b else int(c) for a, b, c in zip(first, last, centre, strict=True)]
    return np.clip(np.array(origin), 0, limit).astype(np.int64)


def _inside(uv: np.ndarray, w: int, h: int) -> np.ndarray:
    return (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
