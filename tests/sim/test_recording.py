"""Recorded episodes: every key a learner needs, ground truth kept apart, reproducible from the seed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim.episode_reader import EpisodeReader
from sim.episodes import run_episode
from sim.experts import expert_for
from sim.scenario import Scenario, scenario_for_task
from sim.simulation import StationSim
from sim.task_runtime import configurations


def _scenario() -> Scenario:
    base = scenario_for_task("reach_tr").with_resolution(64, 48)
    pushes = base.task.disturbances.model_copy(update={"enabled": True, "probability_per_s": 5.0, "max_force_n": 2.0})
    task = base.task.model_copy(update={"disturbances": pushes, "time_limit_s": 2.0})
    return base.model_copy(update={"task": task})


def _record(sim: StationSim, path: Path, seed: int) -> EpisodeReader:
    config = configurations(sim.scenario.task, "train", seed, 1)[0]
    expert = expert_for(sim.scenario.task, sim.scenario.object_nominal_W)
    result = run_episode(sim, config, expert, seed=seed, record_to=path, stop_when_done=False)
    assert result.path == path
    return EpisodeReader(path)


def test_an_episode_records_observations_actions_cameras_and_ground_truth(tmp_path: Path) -> None:
    sim = StationSim(_scenario())
    reader = _record(sim, tmp_path / "ep.zarr", seed=5)
    assert len(reader) == 20  # 2 s at 10 Hz
    keys = set(reader.keys())
    for key in ("o_robot", "X_WE", "X_WE_cmd", "action", "q", "gripper_width_m", "time"):
        assert key in keys
    for cam in ("left", "right"):
        assert {f"cameras/{cam}/{k}" for k in ("rgb", "depth_mm", "K", "X_WC")} <= keys
        assert f"ground_truth/cameras/{cam}/label" in keys and f"ground_truth/cameras/{cam}/object_points_uv" in keys
    frame = reader.frame(3)
    assert frame["cameras/left/rgb"].shape == (48, 64, 3) and frame["cameras/left/rgb"].dtype == np.uint8
    assert frame["cameras/left/depth_mm"].dtype == np.uint16
    assert frame["o_robot"].shape == (13,) and frame["action"].shape == (7,)
    assert reader.attrs["seed"] == 5 and "success" in reader.attrs and reader.attrs["pushes"]
    # The action is the step from the hand pose to the stored global setpoint.
    X_WE, X_cmd = frame["X_WE"], frame["X_WE_cmd"]
    np.testing.assert_allclose(frame["action"][:3], X_cmd[:3, 3] - X_WE[:3, 3], atol=1e-9)
    # The robot observation starts with the hand origin in world frame and ends with the gripper width.
    np.testing.assert_allclose(frame["o_robot"][:3], X_WE[:3, 3], atol=1e-9)
    np.testing.assert_allclose(frame["o_robot"][12], frame["gripper_width_m"], atol=1e-9)


def test_the_same_seed_gives_the_same_episode(tmp_path: Path) -> None:
    first = _record(StationSim(_scenario()), tmp_path / "a.zarr", seed=2)
    sim = StationSim(_scenario())
    _record(sim, tmp_path / "warmup.zarr", seed=9)  # a reused simulator must not remember the last episode
    second = _record(sim, tmp_path / "b.zarr", seed=2)
    keys = first.keys()
    assert keys == second.keys()
    for key in keys:
        np.testing.assert_array_equal(first.array(key), second.array(key), err_msg=key)
    other = _record(sim, tmp_path / "c.zarr", seed=3)
    assert not np.array_equal(first.array("ground_truth/X_WO"), other.array("ground_truth/X_WO"))


def test_recording_with_render_processes_gives_the_same_episode(tmp_path: Path) -> None:
    # The render processes run up to two steps behind physics; every frame must still hold its own images.
    here = _record(StationSim(_scenario()), tmp_path / "here.zarr", seed=4)
    pooled_sim = StationSim(_scenario(), parallel_render=True)
    try:
        assert pooled_sim.render_slots > 1
        pooled = _record(pooled_sim, tmp_path / "pooled.zarr", seed=4)
    finally:
        pooled_sim.close()
    keys = here.keys()
    assert keys == pooled.keys()
    robot = list(pooled_sim.station.label_robot)
    for key in keys:
        a, b = here.array(key), pooled.array(key)
        if key.endswith("/label"):
            # Two touching robot links may swap a boundary pixel (coplanar faces); which body is seen must agree.
            swapped = (a != b) & np.isin(a, robot) & np.isin(b, robot)
            assert swapped.sum() <= 1e-4 * a.size, key
            a, b = np.where(swapped, -1, a), np.where(swapped, -1, b)
        np.testing.assert_array_equal(a, b, err_msg=key)


def test_with_execution_noise_the_expert_is_recorded_correcting_from_where_the_noise_took_it(tmp_path: Path) -> None:
    """DART-style demonstrations: each executed step is the expert's plus noise, while each frame records the
    expert's own command for the state it saw, so the data shows corrections from beside the expert's path."""
    from pydrake.math import RigidTransform

    from sim.commands import ExecutionNoise, clamp_setpoint
    from sim.objects import object_dimensions
    from sim.task_runtime import reach_target

    scenario = _scenario().model_copy(update={"render": False})
    task = scenario.task.model_copy(
        update={"disturbances": scenario.task.disturbances.model_copy(update={"enabled": False})}
    )
    sim = StationSim(scenario.model_copy(update={"task": task}))
    config = configurations(task, "train", 5, 1)[0]
    expert = expert_for(task, scenario.object_nominal_W)
    clean = run_episode(sim, config, expert, seed=5, record_to=tmp_path / "clean.zarr", stop_when_done=False)
    noise = ExecutionNoise(translation_m=0.004, rotation_deg=1.0)
    noisy = run_episode(
        sim, config, expert, seed=5, record_to=tmp_path / "noisy.zarr", stop_when_done=False, execution_noise=noise
    )
    assert clean.path is not None and noisy.path is not None
    a, b = EpisodeReader(clean.path), EpisodeReader(noisy.path)
    hand_a, hand_b = a.array("X_WE")[:, :3, 3], b.array("X_WE")[:, :3, 3]
    assert np.abs(hand_a - hand_b).max() > 0.003  # the noise moved the hand off the clean path

    height = object_dimensions(task.object)[2]
    commands, poses, objects = b.array("X_WE_cmd"), b.array("X_WE"), b.array("ground_truth/X_WO")
    for k in range(len(b)):  # every recorded command is the expert's, from the state recorded with it
        X_WE, X_WO = RigidTransform(poses[k]), RigidTransform(objects[k])
        expected = clamp_setpoint(X_WE, reach_target(X_WO, height), 0.0, scenario.controller).X_WE_cmd
        np.testing.assert_allclose(commands[k][:3, 3], expected.translation(), atol=1e-6)


class _Stop(Exception):
    pass


def test_an_episode_stopped_between_steps_leaves_no_recording_and_the_station_runs_on(tmp_path: Path) -> None:
    """A job asked to stop mid-rollout: the episode is abandoned at once, its partial recording removed."""
    sim = StationSim(_scenario().model_copy(update={"render": False}))
    config = configurations(sim.scenario.task, "train", 5, 1)[0]
    expert = expert_for(sim.scenario.task, sim.scenario.object_nominal_W)
    calls: list[int] = []

    def stop_at_the_eighth_step() -> None:
        calls.append(len(calls))
        if len(calls) == 8:
            raise _Stop

    path = tmp_path / "stopped.zarr"
    with pytest.raises(_Stop):
        run_episode(
            sim, config, expert, seed=5, record_to=path, stop_when_done=False, between_steps=stop_at_the_eighth_step
        )
    assert len(calls) == 8 and not path.exists()
    assert len(_record(sim, tmp_path / "next.zarr", seed=5)) == 20
