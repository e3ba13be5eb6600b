"""Affine augmentation: images and their correspondences warp together."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ml.correspondence.augment import (
    AugmentConfig,
    affine_matrix,
    invert_affine,
    random_affine,
    warp_image,
    warp_matches,
    warp_points,
)
from ml.correspondence.matches import Matches, all_pixels, find_correspondences
from sim.episode_reader import EpisodeReader
from tests.ml.conftest import CLOSE_FRAMES

H, W = 48, 64
BLOCK = 8  # the test image is constant on BLOCK x BLOCK squares


def block_image() -> torch.Tensor:
    """(3, H, W) uint8, a different colour on every BLOCK x BLOCK square."""
    v, u = np.mgrid[0:H, 0:W]
    index = (v // BLOCK) * (W // BLOCK) + u // BLOCK
    rgb = np.stack([index * 5 % 256, index * 37 % 256, 255 - index * 3], axis=0).astype(np.uint8)
    return torch.from_numpy(rgb)


def block_interior(uv: np.ndarray, margin: float) -> np.ndarray:
    """Pixels at least `margin` from a block edge: nearest-neighbour warps keep their colour."""
    offset = uv % BLOCK
    return np.all((offset >= margin - 0.5) & (offset <= BLOCK - 0.5 - margin), axis=1)


configs = st.builds(
    AugmentConfig,
    rotation_deg=st.floats(0, 30),
    scale_range=st.tuples(st.floats(0.7, 1.0), st.floats(1.0, 1.3)),
    shear_deg=st.floats(0, 15),
    translate_fraction=st.floats(0, 0.2),
)


@settings(max_examples=30, deadline=None)
@given(config=configs, seed=st.integers(0, 2**32 - 1))
def test_a_pixel_keeps_its_colour_where_its_point_is_warped(config: AugmentConfig, seed: int) -> None:
    rng = np.random.default_rng(seed)
    M = random_affine(config, rng, (W, H))
    image = block_image()
    warped = warp_image(image, M, "nearest")
    uv = all_pixels(H, W)
    uv_w, inside = warp_points(uv, M, (W, H))
    # Rounding the warped point moves it up to 0.71 px; mapped back that is at most 0.71 / smallest singular
    # value of M, which bounds how close to a block edge a pixel may be.
    reach = 0.71 / np.linalg.svd(M[:, :2], compute_uv=False).min()
    sel = inside & block_interior(uv, reach + 0.01)
    assert sel.sum() > 100
    r = np.rint(uv_w[sel]).astype(int)
    np.testing.assert_array_equal(
        warped[:, r[:, 1], r[:, 0]].numpy(), image[:, uv[sel, 1], uv[sel, 0]].numpy(), err_msg=str(M)
    )


@settings(max_examples=15, deadline=None)
@given(config=configs, seed=st.integers(0, 2**32 - 1))
def test_bilinear_warp_of_a_linear_image_is_exact(config: AugmentConfig, seed: int) -> None:
    # Bilinear interpolation reproduces an affine function exactly, so the warped image at every output pixel
    # equals the function at the source point M^-1 (u', v'): the image warp is the inverse of warp_points.
    rng = np.random.default_rng(seed)
    M = random_affine(config, rng, (W, H))
    a, b, c = rng.uniform(-2, 2, 3)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    warped = warp_image(torch.from_numpy(a * u + b * v + c)[None], M, "bilinear")[0].numpy()
    out_uv = all_pixels(H, W)
    src, inside = warp_points(out_uv, invert_affine(M), (W, H))
    strictly = inside & np.all((src >= 0) & (src <= [W - 1, H - 1]), axis=1)
    expected = a * src[:, 0] + b * src[:, 1] + c
    np.testing.assert_allclose(warped[out_uv[strictly, 1], out_uv[strictly, 0]], expected[strictly], atol=1e-9)
    np.testing.assert_array_equal(warped[out_uv[~inside, 1], out_uv[~inside, 0]], 0.0)  # filled


def test_warp_keeps_dtypes_and_nearest_copies_values() -> None:
    rng = np.random.default_rng(0)
    M = random_affine(AugmentConfig(), rng, (W, H))
    depth = torch.from_numpy(rng.integers(1, 60000, (1, H, W)).astype(np.uint16))
    warped = warp_image(depth, M, "nearest")
    assert warped.dtype == torch.uint16 and warped.shape == depth.shape
    assert set(np.unique(warped.numpy())) <= set(np.unique(depth.numpy())) | {0}
    mask = torch.from_numpy(rng.random((1, H, W)) > 0.5)
    assert warp_image(mask, M, "nearest").dtype == torch.bool
    rgb = block_image()
    identity = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    assert torch.equal(warp_image(rgb, identity, "bilinear"), rgb)
    assert torch.equal(warp_image(rgb, identity, "nearest"), rgb)
    np.testing.assert_allclose(invert_affine(M) @ np.append(M @ [3.0, 4.0, 1.0], 1.0), [3.0, 4.0])


def test_random_affine_stays_in_its_ranges() -> None:
    rng = np.random.default_rng(5)
    config = AugmentConfig(rotation_deg=15, scale_range=(0.8, 1.2), shear_deg=0)
    for _ in range(50):
        M = random_affine(config, rng, (W, H))
        s = np.linalg.svd(M[:, :2], compute_uv=False)
        assert s.min() >= 0.8 - 1e-9 and s.max() <= 1.2 + 1e-9 and np.isclose(s.min(), s.max())  # no shear
        angle = np.degrees(np.arctan2(M[0, 1], M[0, 0]))
        assert abs(angle) <= 15 + 1e-9
        centre = np.array([(W - 1) / 2, (H - 1) / 2])
        np.testing.assert_allclose(M[:, :2] @ centre + M[:, 2], centre, atol=1e-9)  # about the centre
    # Positive angles turn the content counter-clockwise on screen: a point right of the centre moves up.
    M = affine_matrix((W, H), rotation_deg=90)
    np.testing.assert_allclose(M @ [(W - 1) / 2 + 10, (H - 1) / 2, 1], [(W - 1) / 2, (H - 1) / 2 - 10], atol=1e-9)
    with pytest.raises(ValueError, match="scale_range"):
        AugmentConfig(scale_range=(1.2, 0.8))


def test_warped_matches_still_correspond(reach_readers: list[EpisodeReader]) -> None:
    f = reach_readers[0].frame(CLOSE_FRAMES[0])
    views = {c: (f[f"cameras/{c}/depth_mm"], f[f"cameras/{c}/K"], f[f"cameras/{c}/X_WC"]) for c in ("left", "right")}
    label_a = f["ground_truth/cameras/left/label"]
    label_b = f["ground_truth/cameras/right/label"]
    size = label_a.shape  # (H, W)
    size_wh = (size[1], size[0])
    matches = find_correspondences(*views["left"], *views["right"], all_pixels(*size))
    rng = np.random.default_rng(7)
    M_a, M_b = random_affine(AugmentConfig(), rng, size_wh), random_affine(AugmentConfig(), rng, size_wh)
    warped = warp_matches(matches, M_a, M_b, size_wh, size_wh)
    assert 0.5 * len(matches) < len(warped) < len(matches)
    assert warped.p_W is not None and len(warped.p_W) == len(warped)

    # Each warped pixel samples (nearest) a source pixel next to the original match, in both views.
    def source_pixels(uv: np.ndarray, M: np.ndarray) -> np.ndarray:
        index = torch.from_numpy(np.arange(size[0] * size[1], dtype=np.int64).reshape(1, *size))
        sampled = warp_image(index, M, "nearest")[0].numpy()[uv[:, 1], uv[:, 0]]
        return np.column_stack([sampled % size[1], sampled // size[1]])

    kept = np.zeros(len(matches), dtype=bool)
    _, in_a = warp_points(matches.uv_a, M_a, size_wh)
    _, in_b = warp_points(matches.uv_b, M_b, size_wh)
    kept = in_a & in_b
    original = Matches(uv_a=matches.uv_a[kept], uv_b=matches.uv_b[kept])
    for uv_w, uv_0, M in ((warped.uv_a, original.uv_a, M_a), (warped.uv_b, original.uv_b, M_b)):
        reach = 0.71 / np.linalg.svd(M[:, :2], compute_uv=False).min()
        assert np.abs(source_pixels(uv_w, M) - uv_0).max() <= np.ceil(reach)

    # The warped label images still agree at the warped matches, as the originals did.
    lab_a = warp_image(torch.from_numpy(label_a)[None], M_a, "nearest")[0].numpy()
    lab_b = warp_image(torch.from_numpy(label_b)[None], M_b, "nearest")[0].numpy()
    agree_before = np.mean(
        label_a[original.uv_a[:, 1], original.uv_a[:, 0]] == label_b[original.uv_b[:, 1], original.uv_b[:, 0]]
    )
    agree_after = np.mean(lab_a[warped.uv_a[:, 1], warped.uv_a[:, 0]] == lab_b[warped.uv_b[:, 1], warped.uv_b[:, 0]])
    assert agree_before > 0.98 and agree_after > agree_before - 0.03, (agree_before, agree_after)
