"""Scenario configs: every path that builds a camera checks its size (16..4096 pixels per side)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from sim.scenario import D415_FOCAL_PX_AT_640, MAX_IMAGE_SIDE, MIN_IMAGE_SIDE, loads_scenario, scenario_for_task


def test_with_resolution_sets_every_camera_and_scales_the_focal_length() -> None:
    scenario = scenario_for_task("reach_tr").with_resolution(64, 48)
    assert [(c.width, c.height) for c in scenario.cameras] == [(64, 48), (64, 48)]
    assert scenario.cameras[0].focal == pytest.approx(D415_FOCAL_PX_AT_640 * 64 / 640)
    edge = scenario.with_resolution(MIN_IMAGE_SIDE, MAX_IMAGE_SIDE)
    assert (edge.cameras[1].width, edge.cameras[1].height) == (MIN_IMAGE_SIDE, MAX_IMAGE_SIDE)


@pytest.mark.parametrize(
    ("size", "field"),
    [((4100, 16), "width"), ((16, 15), "height"), ((100_000, 100_000), "width"), ((0, 480), "width")],
)
def test_with_resolution_refuses_sizes_outside_16_to_4096(size: tuple[int, int], field: str) -> None:
    """`model_copy(update=...)` validates nothing, so `with_resolution` must check the size itself."""
    with pytest.raises(ValidationError) as refused:
        scenario_for_task("reach_t").with_resolution(*size)
    assert field in {str(e["loc"][0]) for e in refused.value.errors()}


def test_scenario_numbers_are_finite() -> None:
    with pytest.raises(ValueError, match="finite"):
        loads_scenario("task: reach_t\nphysics_step_s: .nan\n")
    with pytest.raises(ValueError, match="time_limit_s"):
        scenario_for_task("reach_t").task.model_validate({"kind": "reach_t", "object": "plate", "time_limit_s": 1e9})
