"""Success rates with Wilson intervals and the success maps of Fig. 3, as data and as PNG files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from ml.evaluation.intervals import wilson_interval
from ml.evaluation.success_map import success_map_data, success_map_png

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _rollout(index: int, x: float, y: float, yaw_deg: float, score: float) -> dict[str, Any]:
    return {
        "index": index,
        "x": x,
        "y": y,
        "yaw_deg": yaw_deg,
        "success": score >= 0.0,
        "score": score,
        "translation_error_m": 0.004 if score >= 0.0 else None,
        "rotation_error_deg": 1.5 if score >= 0.0 else None,
    }


# A square of training configurations (yaw -20..20 deg, y -5..5 cm) with one inside, and test rollouts around it.
TRAIN = [
    {"x": 0.01, "y": -0.05, "yaw_deg": -20.0},
    {"x": 0.02, "y": -0.05, "yaw_deg": 20.0},
    {"x": -0.01, "y": 0.05, "yaw_deg": 20.0},
    {"x": 0.00, "y": 0.05, "yaw_deg": -20.0},
    {"x": 0.00, "y": 0.00, "yaw_deg": 0.0},
]
ROLLOUTS = [
    _rollout(0, 0.0, 0.0, 0.0, 0.0),
    _rollout(1, 0.03, 0.02, 10.0, -0.5),
    _rollout(2, -0.02, 0.08, 35.0, -7.0),  # clipped to -2
    _rollout(3, 0.01, -0.03, -15.0, 0.0),
]


@pytest.mark.parametrize(
    ("successes", "n", "confidence", "expected"),
    [
        (8, 10, 0.95, (0.4902, 0.9433)),
        (5, 10, 0.95, (0.2366, 0.7634)),
        (0, 10, 0.95, (0.0, 0.2775)),
        (10, 10, 0.95, (0.7225, 1.0)),
        (45, 50, 0.95, (0.7864, 0.9565)),
    ],
)
def test_wilson_interval_matches_known_values(
    successes: int, n: int, confidence: float, expected: tuple[float, float]
) -> None:
    assert wilson_interval(successes, n, confidence) == pytest.approx(expected, abs=1e-4)


def test_wilson_interval_edges_and_shape() -> None:
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(10, 10)[1] == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(3, 7)
    assert 0.0 < low < 3 / 7 < high < 1.0
    assert wilson_interval(4, 7) == pytest.approx((1.0 - high, 1.0 - low))  # k/n mirrors (n-k)/n
    low99, high99 = wilson_interval(3, 7, confidence=0.99)
    assert low99 < low and high < high99  # more confidence, wider interval


@pytest.mark.parametrize(
    ("successes", "n", "confidence", "message"),
    [
        (11, 10, 0.95, "exceed"),
        (-1, 10, 0.95, "non-negative"),
        (0, -3, 0.95, "non-negative"),
        (5, 10, 1.0, "confidence"),
        (5, 10, 0.0, "confidence"),
        (5, 10, float("nan"), "confidence"),
    ],
)
def test_wilson_interval_rejects_bad_input(successes: int, n: int, confidence: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        wilson_interval(successes, n, confidence)


def test_points_sit_at_yaw_and_y_in_centimetres_with_clipped_scores() -> None:
    data = success_map_data("reach_tr", ROLLOUTS, TRAIN)
    assert data["axes"] == {"x": {"key": "yaw_deg", "label": "yaw (deg)"}, "y": {"key": "y", "label": "y (cm)"}}
    by_index = {p["index"]: p for p in data["points"]}
    assert (by_index[1]["u"], by_index[1]["v"]) == pytest.approx((10.0, 2.0))
    assert (by_index[2]["u"], by_index[2]["v"]) == pytest.approx((35.0, 8.0))
    assert [p["score"] for p in data["points"]] == [0.0, -0.5, -2.0, 0.0]
    assert by_index[2]["translation_error_m"] is None
    assert (by_index[1]["x"], by_index[1]["y"], by_index[1]["yaw_deg"]) == (0.03, 0.02, 10.0)  # metres kept
    assert data["train"][0] == pytest.approx({"u": -20.0, "v": -5.0})
    assert (data["success_count"], data["rollout_count"]) == (2, 4)
    assert data["score_range"] == [-2.0, 0.0]


def test_a_nan_score_is_refused() -> None:
    with pytest.raises(ValueError, match="NaN"):
        success_map_data("reach_tr", [{**ROLLOUTS[0], "score": float("nan")}], TRAIN)


def test_hull_is_the_closed_square_of_training_corners() -> None:
    hull = success_map_data("reach_tr", ROLLOUTS, TRAIN)["hull"]
    assert hull[0] == hull[-1]
    corners = {(-20.0, -5.0), (20.0, -5.0), (20.0, 5.0), (-20.0, 5.0)}
    assert {(round(u, 9), round(v, 9)) for u, v in hull} == corners  # the centre point is not a vertex


def _assert_encloses(hull: list[list[float]], uv: np.ndarray) -> None:
    ring = np.asarray(hull)  # (K + 1, 2), closed, counter-clockwise
    edges = ring[1:] - ring[:-1]  # (K, 2)
    rel = uv[:, None, :] - ring[None, :-1, :]  # (N, K, 2)
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]  # (N, K)
    scale = max(1.0, float(np.abs(uv).max()))
    assert np.all(cross >= -1e-9 * scale**2), "a training point lies outside the hull"


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-45.0, 45.0)),
        min_size=1,
        max_size=12,
    )
)
def test_hull_encloses_every_training_configuration(configs: list[tuple[float, float, float]]) -> None:
    train = [{"x": x, "y": y, "yaw_deg": yaw} for x, y, yaw in configs]
    data = success_map_data("push_box", [], train)
    uv = np.array([[t["u"], t["v"]] for t in data["train"]])
    hull = data["hull"]
    if not hull:
        return  # fewer than three points, or all on a line
    vertices = {tuple(vertex) for vertex in hull}
    assert vertices <= {tuple(point) for point in uv.tolist()}
    _assert_encloses(hull, uv)


def test_collinear_or_too_few_training_points_have_no_hull() -> None:
    line = [{"x": 0.0, "y": 0.01 * i, "yaw_deg": 10.0 * i} for i in range(4)]
    assert success_map_data("reach_tr", ROLLOUTS, line)["hull"] == []
    assert success_map_data("reach_tr", ROLLOUTS, TRAIN[:2])["hull"] == []
    assert success_map_data("reach_tr", ROLLOUTS, [])["hull"] == []


def test_a_task_without_yaw_variation_maps_x_against_y() -> None:
    rollouts = [{**r, "yaw_deg": 0.0} for r in ROLLOUTS]
    train = [{**c, "yaw_deg": 1e-6} for c in TRAIN]
    data = success_map_data("reach_t", rollouts, train)
    assert data["axes"] == {"x": {"key": "x", "label": "x (cm)"}, "y": {"key": "y", "label": "y (cm)"}}
    assert (data["points"][1]["u"], data["points"][1]["v"]) == pytest.approx((3.0, 2.0))
    assert data["train"][1] == pytest.approx({"u": 2.0, "v": -5.0})
    assert len(data["hull"]) == 5  # four x-y corners, closed


def test_data_survives_a_json_round_trip() -> None:
    data = success_map_data("reach_tr", ROLLOUTS, TRAIN)
    assert json.loads(json.dumps(data, allow_nan=False)) == data


def test_png_is_a_decodable_picture(tmp_path: Path) -> None:
    data = success_map_data("reach_tr", ROLLOUTS, TRAIN)
    path = success_map_png(data, tmp_path / "success_map.png")
    assert path == tmp_path / "success_map.png"
    assert path.read_bytes().startswith(PNG_SIGNATURE)
    with Image.open(path) as image:
        image.load()
        width, height = image.size
    assert 300 <= width <= 2000 and 200 <= height <= 2000
    assert [p.name for p in tmp_path.iterdir()] == ["success_map.png"]  # no temporary file left behind


def test_png_of_an_empty_evaluation_without_yaw(tmp_path: Path) -> None:
    data = success_map_data("reach_t", [], [{"x": 0.0, "y": 0.0, "yaw_deg": 0.0}])
    path = success_map_png(data, tmp_path / "empty.png", title="reach_t, no rollouts yet")
    with Image.open(path) as image:
        image.verify()


def test_a_long_method_name_puts_the_count_on_its_own_title_line() -> None:
    from ml.evaluation.success_map import _title

    data = success_map_data("reach_tr", ROLLOUTS, TRAIN)
    k, n = data["success_count"], data["rollout_count"]
    assert _title(data, None) == f"reach_tr: success {k}/{n} ({100 * k / n:.0f}%)"
    long = "dd_2d[2-cameras][ensemble-3]/mlp on reach_tr"
    assert _title(data, long).split("\n") == [long, f"success {k}/{n} ({100 * k / n:.0f}%)"]
