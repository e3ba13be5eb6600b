"""Training pairs cut to a window: the network learns at the full image's scale on a smaller, cheaper view, and every
match still joins the two pixels that see the same point."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ml.correspondence.matches import find_correspondences
from ml.correspondence.pairs import CorrespondencePairs


def _origin_of(window: torch.Tensor, image: torch.Tensor) -> np.ndarray:
    """Where `window` (3, h, w) was cut from `image` (3, H, W), as (u, v)."""
    h, w = window.shape[-2:]
    H, W = image.shape[-2:]
    offsets = [(u, v) for v in range(H - h + 1) for u in range(W - w + 1)]
    hits = [(u, v) for u, v in offsets if torch.equal(image[:, v : v + h, u : u + w], window)]
    assert len(hits) == 1
    return np.array(hits[0])


def _pairs(paths: list[Path], crop: tuple[int, int]) -> CorrespondencePairs:
    """Un-augmented 160x120 pairs cut to `crop` windows."""
    return CorrespondencePairs(
        paths,
        (160, 120),
        matches_per_pair=200,
        non_matches_per_match=5,
        fraction_on_mask=0.5,
        augment=False,
        photometric_max_diff=None,
        crop_size=crop,
    )


def test_cropped_pairs_are_windows_of_the_views_and_their_matches_still_correspond(
    reach_episodes: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    crop = (96, 72)
    pairs = _pairs(reach_episodes, crop)
    rng, generator = np.random.default_rng(3), torch.Generator().manual_seed(3)
    a, b = (pairs.views[-1][10][c] for c in pairs.cameras)  # the hand is close above the box: matches on both
    monkeypatch.setattr(pairs, "_pick", lambda _rng: (a, b))
    for _ in range(4):
        pair = pairs.sample(rng, generator)
        assert pair is not None
        assert pair.image_a.shape == (3, crop[1], crop[0]) and pair.image_b.shape == (3, crop[1], crop[0])
        assert len(pair.uv_a) > 50
        for uv in (pair.uv_a, pair.uv_b):
            assert (uv[:, 0] >= 0).all() and (uv[:, 0] < crop[0]).all()
            assert (uv[:, 1] >= 0).all() and (uv[:, 1] < crop[1]).all()
        origin_a = _origin_of(pair.image_a, a.frame.rgb_tensor())
        origin_b = _origin_of(pair.image_b, b.frame.rgb_tensor())
        fa, fb = a.frame, b.frame
        full_a = pair.uv_a.numpy() + origin_a
        again = find_correspondences(fa.depth_mm, fa.K, fa.X_WC, fb.depth_mm, fb.K, fb.X_WC, full_a)
        assert len(again) == len(full_a)
        np.testing.assert_array_equal(again.uv_b, pair.uv_b.numpy() + origin_b)
        # Non-matches are drawn inside B's window.
        for non_matches in (pair.non_match_masked, pair.non_match_background):
            uv_nm = non_matches.uv_b
            assert (uv_nm[:, 0] < crop[0]).all() and (uv_nm[:, 1] < crop[1]).all()


def test_a_window_larger_than_the_images_is_refused(reach_episodes: list[Path]) -> None:
    with pytest.raises(ValueError, match="crop_size"):
        _pairs(reach_episodes[:1], (200, 100))
