"""Correspondences from depth and camera poses, checked against the simulator's ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ml.correspondence.matches import (
    Matches,
    all_pixels,
    backproject,
    depth_at,
    find_correspondences,
    photometric_consistent,
    project,
    sample_pixels,
    transform_points,
)
from sim.episode_reader import EpisodeReader
from tests.ml.conftest import CLOSE_FRAMES, HIGH_FRAMES


@dataclass(frozen=True)
class View:
    depth_mm: np.ndarray
    K: np.ndarray
    X_WC: np.ndarray
    rgb: np.ndarray
    label: np.ndarray
    X_WO: np.ndarray
    object_label: int
    robot_labels: tuple[int, ...]

    @property
    def geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.depth_mm, self.K, self.X_WC

    def labels_at(self, uv: np.ndarray) -> np.ndarray:
        return self.label[uv[:, 1], uv[:, 0]]

    def object_pixels(self) -> np.ndarray:
        uv = all_pixels(*self.label.shape)
        return uv[self.labels_at(uv) == self.object_label]

    def table_pixels(self) -> np.ndarray:
        """Pixels with depth on neither the object nor the robot: the table, the only other body in view."""
        uv = all_pixels(*self.label.shape)
        labels = self.labels_at(uv)
        table = (labels != self.object_label) & ~np.isin(labels, self.robot_labels)
        return uv[table & (depth_at(self.depth_mm, uv) > 0)]


def view(reader: EpisodeReader, index: int, camera: str) -> View:
    f = reader.frame(index)
    return View(
        depth_mm=f[f"cameras/{camera}/depth_mm"],
        K=f[f"cameras/{camera}/K"],
        X_WC=f[f"cameras/{camera}/X_WC"],
        rgb=f[f"cameras/{camera}/rgb"],
        label=f[f"ground_truth/cameras/{camera}/label"],
        X_WO=f["ground_truth/X_WO"],
        object_label=int(reader.attrs["labels"]["object"]),
        robot_labels=tuple(int(x) for x in reader.attrs["labels"]["robot"]),
    )


def match(a: View, b: View, uv_a: np.ndarray, **kwargs: float | None) -> Matches:
    return find_correspondences(*a.geometry, *b.geometry, uv_a, **kwargs)  # type: ignore[arg-type]


PAIRS = [(e, t, ca, cb) for e in (0, 1) for t in (*HIGH_FRAMES, *CLOSE_FRAMES) for ca, cb in [("left", "right")]]
PAIRS += [(0, 8, "right", "left"), (1, 14, "right", "left")]


# ---- geometry primitives -------------------------------------------------------------------------------------


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, rng.uniform(-2, 2, 3)
    return X


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    width=st.integers(16, 200),
    height=st.integers(16, 200),
    focal=st.floats(50.0, 800.0),
)
def test_project_inverts_backproject(seed: int, width: int, height: int, focal: float) -> None:
    rng = np.random.default_rng(seed)
    K = np.array([[focal, 0, (width - 1) / 2 + rng.uniform(-5, 5)], [0, focal * rng.uniform(0.9, 1.1), 0], [0, 0, 1]])
    K[1, 2] = (height - 1) / 2 + rng.uniform(-5, 5)
    X_WC = random_pose(rng)
    depth_mm = rng.integers(100, 5000, size=(height, width)).astype(np.uint16)
    depth_mm[rng.random((height, width)) < 0.2] = 0
    uv = np.column_stack([rng.integers(0, width, 64), rng.integers(0, height, 64)])

    p_W, valid = backproject(depth_mm, K, X_WC, uv)
    uv_back, z_C = project(p_W, K, X_WC)

    np.testing.assert_array_equal(valid, depth_mm[uv[:, 1], uv[:, 0]] > 0)
    np.testing.assert_allclose(uv_back[valid], uv[valid], atol=1e-6)
    np.testing.assert_allclose(z_C[valid], depth_at(depth_mm, uv)[valid], atol=1e-9)


def test_transform_points_matches_matrix_product() -> None:
    rng = np.random.default_rng(3)
    X = random_pose(rng)
    p = rng.normal(size=(5, 7, 3))
    np.testing.assert_allclose(transform_points(X, p), p @ X[:3, :3].T + X[:3, 3], atol=1e-12)


def test_table_pixels_backproject_onto_the_table_plane(reach_readers: list[EpisodeReader]) -> None:
    # Depth is along the optical axis (not the range) and X_WC is the camera's pose: the whole table, out to
    # the image corners, comes back at z = 0.
    for camera in ("left", "right"):
        v = view(reach_readers[0], 0, camera)
        H, W = v.label.shape
        uv = v.table_pixels()
        p_W, valid = backproject(*v.geometry, uv)
        assert valid.all() and len(uv) > 0.5 * H * W
        heights = np.abs(p_W[:, 2])
        assert np.percentile(heights, 99) < 0.006, f"{camera}: table heights p99 {np.percentile(heights, 99):.4f}"


# ---- matches against ground truth ----------------------------------------------------------------------------


@pytest.mark.parametrize(("episode", "frame", "cam_a", "cam_b"), PAIRS)
def test_object_matches_are_the_same_object_point(
    reach_readers: list[EpisodeReader], episode: int, frame: int, cam_a: str, cam_b: str
) -> None:
    a = view(reach_readers[episode], frame, cam_a)
    b = view(reach_readers[episode], frame, cam_b)
    uv_obj = a.object_pixels()
    m = match(a, b, uv_obj)
    assert m.p_W is not None

    assert len(m) > 0.3 * len(uv_obj), f"only {len(m)} of {len(uv_obj)} object pixels matched"
    on_object_b = np.mean(b.labels_at(m.uv_b) == b.object_label)
    assert on_object_b >= 0.97, f"{on_object_b:.3f} of the matches land on the object in B"
    # Both pixels back-projected with their own depth, in the object's frame: the same point, within the
    # footprint of a pixel (depth / focal) up to rounding to pixel centres on slanted faces.
    p_b_W, valid_b = backproject(*b.geometry, m.uv_b)
    assert valid_b.all()
    X_OW = np.linalg.inv(a.X_WO)
    gap = np.linalg.norm(transform_points(X_OW, m.p_W) - transform_points(X_OW, p_b_W), axis=1)
    footprint = depth_at(a.depth_mm, m.uv_a) / a.K[0, 0]
    ratio = gap / footprint
    assert np.median(ratio) <= 1.0 and np.percentile(ratio, 99) <= 3.0, (np.median(ratio), ratio.max())
    # p_W is the point seen from A.
    p_a_W, _ = backproject(*a.geometry, m.uv_a)
    np.testing.assert_allclose(m.p_W, p_a_W, atol=1e-9)


def test_same_camera_at_another_time_matches_the_static_box_in_place(reach_readers: list[EpisodeReader]) -> None:
    # The box does not move in reach_tr; the hand comes down in front of it between frame 0 and frame 14.
    a = view(reach_readers[0], 0, "left")
    b = view(reach_readers[0], 14, "left")
    uv_obj = a.object_pixels()
    m = match(a, b, uv_obj)
    np.testing.assert_array_equal(m.uv_a, m.uv_b)
    hidden = b.labels_at(uv_obj) != b.object_label  # behind the fingers at frame 14
    assert hidden.sum() > 10
    assert len(m) <= (~hidden).sum() and len(m) >= 0.95 * (~hidden).sum()


@pytest.mark.parametrize(("episode", "frame"), [(0, 0), (1, 8)])
def test_table_points_hidden_behind_the_box_are_pruned(
    reach_readers: list[EpisodeReader], episode: int, frame: int
) -> None:
    a = view(reach_readers[episode], frame, "left")
    b = view(reach_readers[episode], frame, "right")
    H, W = a.label.shape
    uv_table = a.table_pixels()
    # Table pixels of A whose point projects onto the box in B: hidden from B by the box.
    p_W, _ = backproject(*a.geometry, uv_table)
    uv_in_b, _ = project(p_W, b.K, b.X_WC)
    r = np.rint(uv_in_b).astype(int)
    inside = (r[:, 0] >= 0) & (r[:, 0] < W) & (r[:, 1] >= 0) & (r[:, 1] < H)
    behind_box = np.zeros(len(uv_table), dtype=bool)
    behind_box[inside] = b.labels_at(r[inside]) == b.object_label
    assert behind_box.sum() > 50, "the test needs table points hidden by the box"

    for tolerance in (2.0, None):  # the occlusion test alone prunes them too
        m = match(a, b, uv_table, surface_tolerance_px=tolerance)
        kept_behind = np.mean(b.labels_at(m.uv_b) == b.object_label) * len(m)
        assert kept_behind <= 0.03 * behind_box.sum(), (tolerance, kept_behind, behind_box.sum())
        assert len(m) > 0.5 * (~behind_box).sum()


def test_occluder_closer_than_the_margin_prunes_and_within_it_keeps() -> None:
    H, W = 40, 50
    K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
    X_WC = np.eye(4)
    depth_a = np.full((H, W), 800, dtype=np.uint16)
    depth_b = depth_a.copy()
    depth_b[10:20, 10:20] = 750  # 5 cm in front: an occluder only B sees
    depth_b[25:30, 30:40] = 798  # 2 mm in front: within the 3 mm margin
    depth_b[0:5, 0:5] = 0  # no reading in B
    uv = all_pixels(H, W)
    m = find_correspondences(depth_a, K, X_WC, depth_b, K, X_WC, uv)

    kept = np.zeros((H, W), dtype=bool)
    kept[m.uv_a[:, 1], m.uv_a[:, 0]] = True
    np.testing.assert_array_equal(m.uv_a, m.uv_b)
    assert not kept[10:20, 10:20].any() and not kept[0:5, 0:5].any()
    assert kept[25:30, 30:40].all()
    assert kept.sum() == H * W - 100 - 25
    # Tightening the margin below 2 mm prunes the second patch as well.
    tight = find_correspondences(depth_a, K, X_WC, depth_b, K, X_WC, uv, occlusion_margin_m=0.001)
    assert len(tight) == len(m) - 50


def test_points_outside_or_behind_view_b_are_pruned() -> None:
    H, W = 30, 40
    K = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
    depth = np.full((H, W), 1000, dtype=np.uint16)
    uv = all_pixels(H, W)
    X_WA = np.eye(4)
    X_WB = np.eye(4)
    X_WB[0, 3] = 0.4  # B shifted right by 0.4 m: at 1 m depth, A's left 20 columns fall outside B
    m = find_correspondences(depth, K, X_WA, depth, K, X_WB, uv)
    assert len(m) == H * (W - 20)
    assert (m.uv_b[:, 0] >= 0).all() and (m.uv_b[:, 0] < W).all()
    np.testing.assert_array_equal(m.uv_b[:, 0], m.uv_a[:, 0] - 20)

    X_WB_back = np.eye(4)
    X_WB_back[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # looking the other way
    X_WB_back[2, 3] = 0.5
    assert len(find_correspondences(depth, K, X_WA, depth, K, X_WB_back, uv)) == 0


# ---- sampling and photometric rejection ----------------------------------------------------------------------


def test_sample_pixels_draws_distinct_pixels_from_the_mask() -> None:
    rng = np.random.default_rng(0)
    mask = np.zeros((20, 30), dtype=bool)
    mask[5:10, 3:7] = True  # 20 pixels
    uv = sample_pixels(mask, 12, rng)
    assert uv.shape == (12, 2) and uv.dtype == np.int64
    assert mask[uv[:, 1], uv[:, 0]].all()
    assert len({tuple(p) for p in uv}) == 12
    assert len(sample_pixels(mask, 50, rng)) == 20
    assert sample_pixels(mask, 50, rng, replace=True).shape == (50, 2)
    assert sample_pixels(np.zeros((4, 4), dtype=bool), 5, rng).shape == (0, 2)


def test_photometric_consistency_drops_matches_whose_colours_disagree(reach_readers: list[EpisodeReader]) -> None:
    rng = np.random.default_rng(1)
    rgb_a = rng.integers(0, 256, (10, 12, 3)).astype(np.uint8)
    rgb_b = rgb_a.copy()
    rgb_a[2, 3], rgb_b[2, 3] = (0, 0, 0), (200, 200, 200)  # mean difference 200
    rgb_a[4, 5], rgb_b[4, 5] = (100, 100, 100), (120, 90, 110)  # mean difference 13.3
    uv = all_pixels(10, 12)
    keep = photometric_consistent(rgb_a, rgb_b, uv, uv)
    expected = np.ones(len(uv), dtype=bool)
    expected[3 + 2 * 12] = False
    np.testing.assert_array_equal(keep, expected)
    expected[5 + 4 * 12] = False
    np.testing.assert_array_equal(photometric_consistent(rgb_a, rgb_b, uv, uv, max_diff=10.0), expected)

    # True matches in the rendered views nearly all agree in colour; paired at random, many more disagree (not
    # all: most of the view is the evenly coloured table).
    a = view(reach_readers[0], 8, "left")
    b = view(reach_readers[0], 8, "right")
    m = match(a, b, all_pixels(*a.label.shape))
    true_keep = photometric_consistent(a.rgb, b.rgb, m.uv_a, m.uv_b).mean()
    shuffled = photometric_consistent(a.rgb, b.rgb, m.uv_a, m.uv_b[rng.permutation(len(m))]).mean()
    assert true_keep >= 0.95 and 1 - shuffled >= 5 * (1 - true_keep), (true_keep, shuffled)
