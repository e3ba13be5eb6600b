"""Policy ensembles: the members' actions averaged, the members checked against each other and against their files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ml.policies.config import PolicyTrainingConfig
from ml.policies.ensemble import is_ensemble_file, save_ensemble
from ml.policies.runtime import PolicyFileError, load_policy
from ml.policies.training import train_policy
from sim.commands import action_from_setpoint, setpoint_from_action
from sim.scenario import scenario_for_task
from sim.simulation import StationSim
from sim.task_runtime import ObjectConfig


def _train(paths: list[Path], out: Path, **overrides: Any) -> Path:
    config = PolicyTrainingConfig(representation="gt_2d", steps=30, eval_every=10, **overrides)
    return Path(str(train_policy(config, paths[:1], paths[1:], out)["model_path"]))


@pytest.fixture(scope="module")
def members(reach_episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("members")
    return [_train(reach_episodes, out / f"seed{seed}", seed=seed) for seed in (0, 1)]


def test_an_ensemble_acts_as_the_mean_of_its_members(members: list[Path], tmp_path: Path) -> None:
    path = tmp_path / "ensemble.json"
    save_ensemble(members, path)
    assert is_ensemble_file(path) and not is_ensemble_file(members[0])
    ensemble = load_policy(path)
    assert len(ensemble.members) == 2
    sim = StationSim(scenario_for_task("reach_tr", render=False))
    obs = sim.reset(ObjectConfig(0.02, -0.05, 10.0))
    singles = [load_policy(p) for p in members]
    actions = [policy.decide(obs) for policy in singles]
    assert np.abs(actions[0] - actions[1]).max() > 1e-4  # two seeds, two policies
    np.testing.assert_allclose(ensemble.decide(obs), np.mean(actions, axis=0), atol=1e-9)
    # select_action commands what the mean action asks for.
    expected = action_from_setpoint(obs.X_WE, *setpoint_from_action(obs.X_WE, np.mean(actions, axis=0)))
    np.testing.assert_allclose(ensemble.select_action(obs), expected, atol=1e-9)
    assert ensemble.last_keypoints is not None and singles[0].last_keypoints is not None
    np.testing.assert_allclose(ensemble.last_keypoints, singles[0].last_keypoints)


def test_an_ensemble_refuses_members_that_see_other_inputs(
    reach_episodes: list[Path], members: list[Path], tmp_path: Path
) -> None:
    other_camera = _train(reach_episodes, tmp_path / "right", camera="right")
    with pytest.raises(PolicyFileError, match=r"differs .* in its camera"):
        save_ensemble([members[0], other_camera], tmp_path / "mixed.json")
    lstm = _train(reach_episodes, tmp_path / "lstm", policy="lstm", sequence_length=5)
    with pytest.raises(PolicyFileError, match="in its policy"):
        save_ensemble([members[0], lstm], tmp_path / "mixed.json")
    with pytest.raises(PolicyFileError, match="2 to 32"):
        save_ensemble(members[:1], tmp_path / "one.json")
    with pytest.raises(PolicyFileError, match="each policy once"):
        save_ensemble([members[0], members[0]], tmp_path / "twice.json")
    assert not (tmp_path / "mixed.json").exists()


def test_an_ensemble_refuses_a_member_changed_or_gone_since(
    reach_episodes: list[Path], members: list[Path], tmp_path: Path
) -> None:
    copies = []
    for i, member in enumerate(members):
        copies.append(tmp_path / f"member{i}.pt")
        copies[-1].write_bytes(member.read_bytes())
    path = tmp_path / "ensemble.json"
    save_ensemble(copies, path)
    copies[1].write_bytes(_train(reach_episodes, tmp_path / "again", seed=5).read_bytes())  # retrained in place
    with pytest.raises(PolicyFileError, match="changed since the ensemble"):
        load_policy(path)
    copies[1].unlink()
    with pytest.raises(PolicyFileError, match="which is missing"):
        load_policy(path)
    path.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(PolicyFileError, match="not a readable policy ensemble"):
        load_policy(path)


def test_an_ensemble_of_descriptor_keypoint_policies_describes_the_images_once(
    reach_episodes: list[Path], descriptor_model_file: Path, tmp_path: Path
) -> None:
    paths = []
    for seed in (0, 1):
        config = PolicyTrainingConfig(representation="dd_2d", steps=3, batch_size=2, seed=seed)
        result = train_policy(
            config, reach_episodes[:1], [], tmp_path / f"dd{seed}", descriptor_model_path=descriptor_model_file
        )
        paths.append(Path(str(result["model_path"])))
    path = tmp_path / "ensemble.json"
    save_ensemble(paths, path)
    sim = StationSim(scenario_for_task("reach_tr").with_resolution(160, 120))
    sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    obs = sim.observe(render=True)
    sim.close()
    for precision in ("float32", "int8"):
        ensemble = load_policy(path, precision=precision)
        assert ensemble.members[1].descriptor_net is None  # one network for all members
        singles = [load_policy(p, precision=precision) for p in paths]
        actions = [policy.decide(obs) for policy in singles]
        first, second = (np.asarray(policy.last_keypoints) for policy in singles)
        assert not np.allclose(first, second)  # each member's own descriptor set
        np.testing.assert_allclose(ensemble.decide(obs), np.mean(actions, axis=0), atol=1e-5)
        np.testing.assert_allclose(np.asarray(ensemble.last_keypoints), first, atol=1e-6)
