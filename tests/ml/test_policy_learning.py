"""Policy learning: targets and noise augmentation, the loss, what trains, policy files, the runtime policy."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform

from ml.descriptors.cache import cached_descriptors, describe
from ml.descriptors.network import DenseDescriptorNet, DescriptorNetConfig
from ml.evaluation.rollouts import rollout_scenario
from ml.policies import representation_configs as rc
from ml.policies.config import NoiseConfig, PolicyTrainingConfig
from ml.policies.data import GT_2D, GT_3D, RGB, PolicyDataset, Z, load_policy_episode
from ml.policies.representations import DescriptorKeypoints, FeaturePoints
from ml.policies.runtime import Policy, PolicyFileError, load_policy, load_policy_model
from ml.policies.spatial_softmax import SpatialSoftmaxEncoder
from ml.policies.targets import actions_from_setpoints, bc_loss, keypoint_noise, perturb_hand, robot_observations
from ml.policies.training import train_policy
from ml.training_loop import TrainingHooks
from sim.commands import setpoint_from_action
from sim.episode_reader import EpisodeReader
from sim.object_points import project
from sim.scenario import scenario_for_task
from sim.simulation import StationSim
from sim.station import camera_spec
from sim.task_runtime import ObjectConfig
from tests.ml.conftest import record_blind_episode


def _dataset(paths: list[Path], stride: int = 1) -> PolicyDataset:
    return PolicyDataset([load_policy_episode(p, None, {GT_2D, GT_3D}) for p in paths], stride=stride)


def test_recomputed_observations_and_actions_match_the_recording(reach_episodes: list[Path]) -> None:
    data = _dataset(reach_episodes)
    o_robot, action = data.robot_and_action(np.arange(len(data)))
    recorded = np.concatenate([EpisodeReader(p).array("o_robot") for p in reach_episodes])
    recorded_action = np.concatenate([EpisodeReader(p).array("action") for p in reach_episodes])
    np.testing.assert_allclose(o_robot, recorded, atol=1e-6)
    np.testing.assert_allclose(action, recorded_action, atol=1e-6)


def test_noise_augmentation_keeps_the_global_setpoint(reach_episodes: list[Path]) -> None:
    data = _dataset(reach_episodes)
    rng = np.random.default_rng(0)
    X_noisy, width = perturb_hand(data.X_WE, data.width_m, rng, 0.001, 1.0, 0.01)
    assert np.abs(X_noisy[:, :3, 3] - data.X_WE[:, :3, 3]).max() > 1e-4
    actions = actions_from_setpoints(X_noisy, data.X_WE_cmd, data.width_cmd_m)
    for i in range(len(data)):
        X_cmd, width_cmd = setpoint_from_action(RigidTransform(X_noisy[i]), actions[i])
        np.testing.assert_allclose(X_cmd.GetAsMatrix4(), data.X_WE_cmd[i], atol=1e-9)
        assert width_cmd == pytest.approx(data.width_cmd_m[i])
    # The perturbed observation describes the perturbed hand.
    o_noisy = robot_observations(X_noisy, data.R_WE_start, width)
    np.testing.assert_allclose(o_noisy[:, :3], X_noisy[:, :3, 3])
    np.testing.assert_allclose(o_noisy[:, 12], width)


def test_keypoint_noise_is_as_wide_as_asked_in_camera_pixels() -> None:
    shift = keypoint_noise((20_000, 32), 320, 240, 1.5, np.random.default_rng(0))
    pixels = shift.reshape(-1, 16, 2) / 2 * np.array([320, 240])  # back from [-1, 1] units to pixels
    np.testing.assert_allclose(pixels.std(axis=(0, 1)), [1.5, 1.5], rtol=0.02)
    assert abs(pixels.mean()) < 0.01
    with pytest.raises(ValueError, match="even length"):
        keypoint_noise((4, 3), 320, 240, 1.0, np.random.default_rng(0))
    assert PolicyTrainingConfig(noise=NoiseConfig(keypoints_px=1.0)).method == "dd_2d[keypoint-noise-1px]/mlp"
    with pytest.raises(ValueError, match="keypoints_px is for 2D keypoints"):
        PolicyTrainingConfig(representation="dd_3d", noise=NoiseConfig(keypoints_px=1.0))


def test_training_batches_carry_the_keypoint_noise_and_held_out_batches_do_not(reach_episodes: list[Path]) -> None:
    from ml.policies.fitting import Fitter, Parts
    from ml.policies.representations import GroundTruthPoints
    from ml.policies.runtime import Normalization

    still_hand = NoiseConfig(translation_m=0.0, rotation_deg=0.0, gripper_m=0.0, keypoints_px=2.0)
    config = PolicyTrainingConfig(representation="gt_2d", noise=still_hand).resolve()
    data = _dataset(reach_episodes)
    representation = GroundTruthPoints(GT_2D, 16)
    everything = np.arange(len(data))
    o_robot, action = data.robot_and_action(everything)
    z = representation(data.features(everything)).numpy()
    norm = Normalization.fit(o_robot=o_robot, z=z, action=action)
    fitter = Fitter(config, Parts(representation, torch.nn.Linear(45, 7)), norm)
    noisy, target = fitter._inputs(data, everything, np.random.default_rng(0))
    clean, clean_target = fitter._inputs(data, everything, None)
    torch.testing.assert_close(noisy[:, 32:], clean[:, 32:])  # o_robot: the hand noise is off here
    torch.testing.assert_close(target, clean_target)
    _, z_std = norm.tensors("z", noisy)
    pixels = (
        ((noisy[:, :32] - clean[:, :32]) * z_std).reshape(-1, 16, 2)
        / 2
        * torch.tensor([data.camera.width, data.camera.height])
    )
    assert pixels.std().item() == pytest.approx(2.0, rel=0.05)


def test_the_loss_matches_a_hand_computation() -> None:
    predicted = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, 0.02, 0.05]])
    target = torch.tensor([[0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 0.05]])
    # Paper scale: translation x1, rotation x10, gripper x1 -> diff = (0.01, 0, 0.02, 0, 0, 0.2, 0).
    expected = (0.01**2 + 0.02**2 + 0.2**2) + 0.1 * (0.01 + 0.02 + 0.2)
    assert float(bc_loss(predicted, target)) == pytest.approx(expected)
    # 1 cm = 0.1 rad = 1 cm: diff = (1, 0, 2, 0, 0, 0.2, 0).
    expected = (1 + 4 + 0.04) + 0.1 * (1 + 2 + 0.2)
    assert float(bc_loss(predicted, target, scale=(100.0, 10.0, 100.0))) == pytest.approx(expected)
    # Masked samples do not count.
    both = bc_loss(torch.cat([predicted, target]), torch.cat([target, target]), torch.tensor([0.0, 1.0]))
    assert float(both) == pytest.approx(0.0)


def _small_net() -> DenseDescriptorNet:
    torch.manual_seed(0)
    return DenseDescriptorNet(DescriptorNetConfig(backbone="resnet18", descriptor_dim=3, pretrained="none"))


def test_descriptor_set_optimization_trains_the_descriptors_but_not_the_network() -> None:
    net = _small_net().requires_grad_(False)
    images = torch.rand(2, 3, 48, 64)
    des = net.forward_coarse(images)
    common: dict[str, Any] = {
        "eta": 0.05,
        "three_d": False,
        "camera_K": torch.eye(3),
        "camera_X_WC": torch.eye(4),
        "image_hw": (48, 64),
    }
    rep = DescriptorKeypoints(torch.randn(4, 3), mode="optimize", **common)
    rep({"des": des}).pow(2).sum().backward()
    assert rep.descriptors.grad is not None and rep.descriptors.grad.abs().sum() > 0
    assert all(p.grad is None for p in net.parameters())
    # Fixed: nothing trains. Dense: the network trains too.
    fixed = DescriptorKeypoints(torch.randn(4, 3), mode="fixed", **common)
    assert not any(p.requires_grad for p in fixed.parameters())
    dense_net = _small_net()
    dense = DescriptorKeypoints(torch.randn(4, 3), mode="dense", net=dense_net, **common)
    dense({"rgb": images}).pow(2).sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in dense_net.parameters())


def test_descriptor_images_are_computed_once_and_reused(reach_episodes: list[Path], tmp_path: Path) -> None:
    net = _small_net()
    rgb = EpisodeReader(reach_episodes[0]).array("cameras/left/rgb")[:3]
    first = cached_descriptors(net, "ab" * 32, reach_episodes[0], "left", rgb, tmp_path)
    files = list(tmp_path.rglob("*.npy"))
    assert len(files) == 1
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)  # a changed network would give other images: the cache must answer
    again = cached_descriptors(net, "ab" * 32, reach_episodes[0], "left", rgb, tmp_path)
    np.testing.assert_array_equal(first, again)


def test_episodes_of_two_recordings_with_the_same_name_get_their_own_descriptor_images(
    reach_episodes: list[Path], tmp_path: Path
) -> None:
    # Every batch of demonstrations names its episodes ep_00000.zarr, ep_00001.zarr, ...: a policy trained on a
    # second batch must get the descriptors of its own images, not those of the first batch's namesake.
    net = _small_net()
    first, second = (EpisodeReader(e).array("cameras/left/rgb")[:3] for e in reach_episodes[:2])
    assert not np.array_equal(first, second)
    same_name = [tmp_path / batch / "ep_00000.zarr" for batch in ("job_1", "job_2")]
    cache = tmp_path / "cache"
    from_first = cached_descriptors(net, "ab" * 32, same_name[0], "left", first, cache)
    from_second = cached_descriptors(net, "ab" * 32, same_name[1], "left", second, cache)
    np.testing.assert_allclose(from_second, cached_descriptors(net, "ab" * 32, same_name[1], "left", second, None))
    assert not np.allclose(from_first, from_second)


def test_descriptor_images_come_at_three_resolutions() -> None:
    net = _small_net().eval()
    images = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        coarse = describe(net, images, "coarse")
        fine = describe(net, images, "coarse_x2")
        full = describe(net, images, "image")
    assert coarse.shape[-2:] == (6, 8) and fine.shape[-2:] == (12, 16) and full.shape[-2:] == (48, 64)
    torch.testing.assert_close(fine, net.upsample(coarse, (12, 16)))  # the same map, interpolated
    with pytest.raises(ValueError, match="coarse_x2"):
        describe(net, images, "stride4")


def _dd(config: PolicyTrainingConfig) -> rc.DescriptorKeypoints:
    assert config.descriptor_keypoints is not None
    return config.descriptor_keypoints


def test_the_kernel_width_and_the_reference_erosion_come_from_the_preset() -> None:
    cpu = _dd(PolicyTrainingConfig().resolve())
    assert cpu.eta == 0.05 and cpu.reference_erosion == 1 and cpu.exclude_robot
    paper = _dd(PolicyTrainingConfig(preset="paper").resolve())
    assert paper.eta == 0.02 and paper.reference_erosion == 0 and not paper.exclude_robot
    asked = rc.DescriptorKeypoints(eta=0.2, reference_erosion=0, exclude_robot=False)
    resolved = _dd(PolicyTrainingConfig(representation=asked).resolve())
    assert resolved.eta == 0.2 and resolved.reference_erosion == 0 and not resolved.exclude_robot


def test_robot_cells_are_left_out_only_where_descriptor_images_are_cached() -> None:
    assert _dd(PolicyTrainingConfig(representation=rc.DescriptorKeypoints(exclude_robot=True))).exclude_robot
    dense = PolicyTrainingConfig(representation=rc.DescriptorKeypoints(descriptor_mode="dense"))
    assert _dd(dense).exclude_robot is False
    with pytest.raises(ValueError, match="exclude_robot goes with dd_2d / dd_3d"):
        rc.DescriptorKeypoints(descriptor_mode="dense", exclude_robot=True)
    with pytest.raises(ValueError, match="exclude_robot goes with representation dd_2d / dd_3d, not 'e2e'"):
        PolicyTrainingConfig.model_validate({"representation": "e2e", "exclude_robot": True})
    # The ground truth is the 16 points the recorder stored; another count would not match them in the loop.
    with pytest.raises(ValueError, match="keypoints goes with representation dd_2d / dd_3d / ae / e2e, not 'gt_2d'"):
        PolicyTrainingConfig.model_validate({"representation": "gt_2d", "keypoints": 8})


def _train(paths: list[Path], out: Path, **overrides: Any) -> dict[str, object]:
    config = PolicyTrainingConfig.model_validate(
        {"representation": "gt_2d", "steps": 30, "eval_every": 10, **overrides}
    )
    return train_policy(config, paths[:1], paths[1:], out)


def test_a_trained_policy_file_round_trips_and_needs_its_normalization(
    reach_episodes: list[Path], tmp_path: Path
) -> None:
    result = _train(reach_episodes, tmp_path / "run")
    path = Path(str(result["model_path"]))
    assert result["held_out_loss"] is not None and result["train_frames"] == len(EpisodeReader(reach_episodes[0]))
    policy = load_policy(path)
    sim = StationSim(scenario_for_task("reach_tr", render=False))
    obs = sim.reset(ObjectConfig(0.0, 0.0, 5.0))
    action = policy.select_action(obs)
    assert action.shape == (7,) and np.all(np.isfinite(action))
    assert policy.last_keypoints is not None and policy.last_keypoints.shape == (16, 2)
    again = load_policy(path).select_action(obs)
    np.testing.assert_allclose(action, again, atol=1e-6)

    payload = torch.load(path, weights_only=True)
    del payload["normalization"]
    broken = tmp_path / "broken.pt"
    torch.save(payload, broken)
    with pytest.raises(PolicyFileError, match="normalization"):
        load_policy_model(broken)
    with pytest.raises(PolicyFileError, match="no policy"):
        load_policy_model(tmp_path / "missing.pt")


def test_the_mlps_width_and_dropout_are_trained_saved_and_loaded_as_configured(
    reach_episodes: list[Path], tmp_path: Path
) -> None:
    result = _train(reach_episodes, tmp_path / "wide", mlp_hidden=48, mlp_dropout=0.0)
    model = load_policy_model(Path(str(result["model_path"])))
    linears = [m for m in model.net.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [48, 48, 7]
    assert all(m.p == 0.0 for m in model.net.modules() if isinstance(m, torch.nn.Dropout))
    assert (model.config.mlp_hidden, model.config.mlp_dropout) == (48, 0.0)


def test_lstm_windows_step_at_its_rate_and_the_policy_interpolates(reach_episodes: list[Path], tmp_path: Path) -> None:
    data = _dataset(reach_episodes, stride=2)
    idx, valid = data.sample_windows(np.random.default_rng(0), 4, 6)
    assert idx.shape == valid.shape == (4, 6)
    steps = np.diff(idx, axis=1)[valid[:, 1:]]
    assert set(steps.tolist()) <= {2}  # every other recorded frame, i.e. 5 Hz
    assert data.target_index(np.array([0]))[0] == 1  # the setpoint one policy step ahead

    result = _train(reach_episodes, tmp_path / "lstm", policy="lstm", sequence_length=5)
    policy = load_policy(Path(str(result["model_path"])))
    assert isinstance(policy, Policy) and policy.stride == 2
    sim = StationSim(scenario_for_task("reach_tr", render=False))
    obs = sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    first = policy.select_action(obs)
    second = policy.select_action(obs)  # same pose: the second half step reaches the same goal
    np.testing.assert_allclose(second[:3], 2 * first[:3], atol=1e-9)


class _Interrupt(Exception):
    pass


@pytest.mark.parametrize(
    ("policy", "representation", "noise"),
    [("mlp", "gt_3d", {}), ("lstm", "gt_3d", {}), ("mlp", "gt_2d", {"keypoints_px": 2.0})],
)
def test_an_interrupted_policy_run_resumes_exactly(
    reach_episodes: list[Path], tmp_path: Path, policy: str, representation: str, noise: dict[str, float]
) -> None:
    config = PolicyTrainingConfig(
        representation=representation, policy=policy, steps=12, sequence_length=4, noise=NoiseConfig(**noise)
    )
    straight = train_policy(config, reach_episodes[:1], [], tmp_path / "straight")
    saved: dict[str, Any] = {}

    def stop_at_7(checkpoint: Any) -> None:
        state = checkpoint()
        if state["step"] == 7:
            saved.update(state)  # what the job context stores when its worker is told to stop
            raise _Interrupt

    with pytest.raises(_Interrupt):
        train_policy(config, reach_episodes[:1], [], tmp_path / "cut", hooks=TrainingHooks(check=stop_at_7))
    resumed = train_policy(config, reach_episodes[:1], [], tmp_path / "cut", resume=saved)
    a = load_policy_model(Path(str(straight["model_path"]))).net.state_dict()
    b = load_policy_model(Path(str(resumed["model_path"]))).net.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=key)


@pytest.mark.parametrize(
    ("representation", "extra"),
    [
        ("gt_3d", {}),
        ("dd_2d", {"descriptor_mode": "fixed", "sharpest_fraction": 0.5}),
        ("dd_2d", {"descriptor_resolution": "coarse_x2", "reference_erosion": 1}),
        ("dd_2d", {"exclude_robot": True}),
        ("dd_3d", {"descriptor_mode": "fixed", "descriptor_resolution": "image", "exclude_robot": True}),
        ("dd_3d", {"descriptor_resolution": "image"}),  # 160x120: the stride-8 map has only 13 cells on the box
        ("dd_2d", {"descriptor_mode": "dense"}),
        ("dd_2d", {"descriptor_mode": "pretrained_channels"}),
        ("e2e", {}),
        ("ae", {"ae_masked": True, "ae_pretrain_steps": 2}),
    ],
)
def test_every_representation_trains_and_acts(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path, representation: str, extra: dict[str, Any]
) -> None:
    # The int8 copy has tests of its own (tests/ml/test_descriptor_int8.py); here it would only cost time.
    if rc.representation_of(representation).needs_descriptors:
        extra = {**extra, "int8_copy": False}
    config = PolicyTrainingConfig(representation={"kind": representation, **extra}, steps=2, batch_size=2)
    result = train_policy(
        config, reach_episodes[:1], [], tmp_path, descriptor_model_path=descriptor_model_file, cache_dir=tmp_path
    )
    policy = load_policy(Path(str(result["model_path"])))
    scenario = scenario_for_task("reach_tr", render=policy.uses_images).with_resolution(160, 120)
    sim = StationSim(scenario)
    obs = sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    if policy.uses_images:
        obs = sim.observe(render=True)
    action = policy.select_action(obs)
    assert action.shape == (7,) and np.all(np.isfinite(action))
    assert policy.last_keypoints is not None and np.all(np.isfinite(policy.last_keypoints))
    if representation == "dd_3d":
        assert policy.last_keypoints.shape == (16, 3)  # world points, near the table
        assert np.all(np.abs(policy.last_keypoints[:, 2]) < 1.0)
        z_std = policy.model.normalization.stats["z"][1]
        assert np.all((z_std == z_std[0]) | (z_std == 1.0))  # one scale for every coordinate that moved


def test_a_second_cameras_keypoints_follow_the_first_cameras_in_z(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path
) -> None:
    config = PolicyTrainingConfig(representation=rc.DescriptorKeypoints(second_camera="right"), steps=2, batch_size=2)
    assert _dd(config.resolve()).exclude_robot and config.method == "dd_2d[2-cameras]/mlp"
    result = train_policy(
        config, reach_episodes[:1], [], tmp_path, descriptor_model_path=descriptor_model_file, cache_dir=tmp_path
    )
    policy = load_policy(Path(str(result["model_path"])))
    assert policy.model.camera.name == "left"
    assert policy.model.second_camera is not None and policy.model.second_camera.name == "right"
    scenario = rollout_scenario(policy, "reach_tr")
    assert [c.name for c in scenario.cameras] == ["left", "right"]
    assert not scenario.render_labels  # rollouts render (and record) no label images: no policy sees them
    sim = StationSim(scenario_for_task("reach_tr").with_resolution(160, 120))
    sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    obs = sim.observe(render=True)
    policy.select_action(obs)
    both = policy.last_keypoints
    assert both is not None and both.shape == (32, 2) and np.all(np.abs(both) <= 1.0)

    # The right camera's image moves only the second half of z: show it the left image instead.
    policy.reset()
    policy.select_action(replace(obs, cameras={**obs.cameras, "right": obs.cameras["left"]}))
    swapped = policy.last_keypoints
    assert swapped is not None
    np.testing.assert_allclose(swapped[:16], both[:16], atol=1e-6)
    assert np.abs(swapped[16:] - both[16:]).max() > 0.01

    with pytest.raises(RuntimeError, match="camera 'right'"):
        policy.select_action(replace(obs, cameras={"left": obs.cameras["left"]}))


def test_a_two_camera_run_resumes_exactly(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path
) -> None:
    two_cameras = rc.DescriptorKeypoints(second_camera="right", int8_copy=False)
    config = PolicyTrainingConfig(representation=two_cameras, steps=6, batch_size=2)
    common: dict[str, Any] = {"descriptor_model_path": descriptor_model_file, "cache_dir": tmp_path / "cache"}
    straight = train_policy(config, reach_episodes[:1], [], tmp_path / "straight", **common)
    saved: dict[str, Any] = {}

    def stop_at_3(checkpoint: Any) -> None:
        state = checkpoint()
        if state["step"] == 3:
            saved.update(state)
            raise _Interrupt

    with pytest.raises(_Interrupt):
        train_policy(config, reach_episodes[:1], [], tmp_path / "cut", hooks=TrainingHooks(check=stop_at_3), **common)
    resumed = train_policy(config, reach_episodes[:1], [], tmp_path / "cut", resume=saved, **common)
    a, b = (load_policy_model(Path(str(r["model_path"]))) for r in (straight, resumed))
    for part in ("net", "representation"):
        sa, sb = getattr(a, part).state_dict(), getattr(b, part).state_dict()
        assert sa.keys() == sb.keys()
        for key in sa:
            torch.testing.assert_close(sa[key], sb[key], msg=f"{part}.{key}")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"representation": "gt_2d"}, "second_camera goes with representation dd_2d / dd_3d, not 'gt_2d'"),
        ({"representation": "dd_2d", "descriptor_mode": "dense"}, "second_camera goes with dd_2d / dd_3d"),
        ({"representation": "dd_2d", "camera": "right"}, "is the policy's camera"),
    ],
)
def test_a_second_camera_is_refused_where_it_cannot_work(extra: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PolicyTrainingConfig.model_validate({"second_camera": "right", **extra})


@pytest.mark.parametrize("frame", [0, -1])
def test_the_descriptor_set_is_sampled_from_the_reference_frame_asked_for(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path, frame: int
) -> None:
    rep = rc.DescriptorKeypoints(reference_frame=frame, int8_copy=False)
    config = PolicyTrainingConfig(representation=rep, steps=1, batch_size=2)
    result = train_policy(
        config, reach_episodes[:1], [], tmp_path, descriptor_model_path=descriptor_model_file, cache_dir=tmp_path
    )
    des = np.concatenate([np.load(f) for f in tmp_path.rglob("*.npy")])  # the one episode's cached images
    reference = des[frame].reshape(des.shape[1], -1).T  # (h*w, D)
    d_set = np.asarray(result["descriptor_set"], np.float32)
    distance = np.linalg.norm(d_set[:, None, :] - reference[None], axis=-1).min(axis=1)
    assert np.all(distance < 1e-5)  # the untrained set is made of that frame's descriptors
    other = des[-1 - frame].reshape(des.shape[1], -1).T
    assert np.linalg.norm(d_set[:, None, :] - other[None], axis=-1).min(axis=1).max() > 1e-4


def test_a_reference_frame_outside_the_episode_is_refused(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path
) -> None:
    config = PolicyTrainingConfig(
        representation=rc.DescriptorKeypoints(reference_frame=100_000, int8_copy=False), steps=1
    )
    with pytest.raises(ValueError, match="reference_frame 100000 is outside the reference episode"):
        train_policy(
            config, reach_episodes[:1], [], tmp_path, descriptor_model_path=descriptor_model_file, cache_dir=tmp_path
        )


def test_policies_train_on_resized_images_and_on_recordings_without_cameras(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path
) -> None:
    # Recorded at 160 x 120, the descriptor model trained at 80 x 60: images and intrinsics follow the model.
    from ml.descriptors.model import load_descriptor_model, save_descriptor_model

    model = load_descriptor_model(descriptor_model_file)
    model.config = model.config.model_copy(update={"image_size": (80, 60)})
    small = save_descriptor_model(model, tmp_path / "small.pt")
    config = PolicyTrainingConfig(
        representation=rc.DescriptorKeypoints(kind="dd_3d", int8_copy=False), steps=2, batch_size=2
    )
    result = train_policy(config, reach_episodes[:1], [], tmp_path / "dd", descriptor_model_path=small)
    camera = load_policy(Path(str(result["model_path"]))).model.camera
    assert (camera.width, camera.height) == (80, 60)
    recorded = EpisodeReader(reach_episodes[0]).camera_geometry("left", 0).K
    assert camera.K[0, 0] == pytest.approx(recorded[0, 0] / 2)

    # gt_2d and gt_3d need no images: a simulation run without rendering records each camera's geometry and the
    # object's points projected into it, so episodes recorded that way are enough, and rollouts render nothing.
    blind = record_blind_episode(tmp_path / "blind.zarr")
    reader = EpisodeReader(blind)
    assert reader.camera_names() == [] and reader.camera_names(images=False) == ["left", "right"]
    left = camera_spec(scenario_for_task("reach_tr").cameras[0])
    np.testing.assert_allclose(reader.camera_geometry("left", 0).K, left.K)
    truth = project(reader.array("ground_truth/object_points_W")[5], left.K, left.X_WC)
    np.testing.assert_allclose(reader.array("ground_truth/cameras/left/object_points_uv")[5], truth)
    flat = train_policy(PolicyTrainingConfig(representation="gt_2d", steps=2), [blind], [], tmp_path / "gt_2d")
    gt_2d = load_policy(Path(str(flat["model_path"])))
    assert (gt_2d.model.camera.name, gt_2d.model.camera.width, gt_2d.model.camera.height) == ("left", 640, 480)
    obs = StationSim(scenario_for_task("reach_tr", render=False)).reset(ObjectConfig(0.0, 0.0, 0.0))
    assert np.all(np.isfinite(gt_2d.select_action(obs))) and gt_2d.last_keypoints is not None
    result = train_policy(PolicyTrainingConfig(representation="gt_3d", steps=2), [blind], [], tmp_path / "gt")
    from ml.evaluation.rollouts import run_rollouts

    # A shard killed mid-rollout left a partial recording: the rollout is recorded again from its seed.
    record_dir = tmp_path / "rollouts"
    (record_dir / "rollout_00000.zarr.partial").mkdir(parents=True)
    records = run_rollouts(
        Path(str(result["model_path"])),
        "reach_tr",
        [(0, ObjectConfig(0.0, 0.0, 0.0), 0)],
        record_path=lambda i: record_dir / f"rollout_{i:05d}.zarr",
    )
    assert len(records) == 1 and records[0].steps == 100
    assert records[0].path == record_dir / "rollout_00000.zarr" and len(EpisodeReader(records[0].path)) == 100


def test_a_frozen_encoder_is_run_once_per_frame_not_every_step(reach_episodes: list[Path]) -> None:
    data = PolicyDataset([load_policy_episode(reach_episodes[0], None, {RGB})])
    torch.manual_seed(0)
    frozen = FeaturePoints(SpatialSoftmaxEncoder(feature_points=4), trainable=False).eval()
    idx = np.array([0, 3, len(data) - 1])
    with torch.no_grad():
        expected = frozen(data.features(idx))
    data.precompute_z(frozen)
    assert data.fields() == {Z}  # the images are no longer kept
    torch.testing.assert_close(data.features(idx)[Z], expected)


def test_normalization_treats_float_rounding_as_constant() -> None:
    from ml.policies.runtime import Normalization

    still = 0.3172 + 3e-8 * (np.arange(100)[:, None] % 2) * np.ones((1, 2))  # one float32 ulp of jitter
    norm = Normalization.fit(z=still, o_robot=np.zeros((100, 1)), action=np.zeros((100, 1)))
    moved = torch.tensor([[0.32, 0.32]], dtype=torch.float64)
    assert torch.all(norm.apply("z", moved).abs() < 1.0)  # not 0.0028 / 1.5e-8


def test_estimated_3d_points_keep_their_heights_noise_small_where_a_scale_per_column_would_not() -> None:
    from ml.policies.runtime import Normalization

    rng = np.random.default_rng(0)
    x = rng.uniform(-0.1, 0.1, 200)  # the object slides 20 cm in x; its points' heights hold 1 mm of noise
    points = np.stack([x, 0.02 + 0.001 * rng.standard_normal(200)], 1)
    rest = {"o_robot": np.zeros((200, 1)), "action": np.zeros((200, 1))}
    low, high = torch.tensor([[0.0, 0.020]], dtype=torch.float64), torch.tensor([[0.0, 0.021]], dtype=torch.float64)

    def one_mm_up(norm: Normalization) -> float:
        return float((norm.apply("z", high) - norm.apply("z", low))[0, 1])

    assert one_mm_up(Normalization.fit(z=points, **rest)) > 0.9  # as large as the object's motion
    assert one_mm_up(Normalization.fit(("z",), z=points, **rest)) < 0.03  # 1 mm against a shared 4 cm
    assert rc.DescriptorKeypoints(kind="dd_3d").z_one_scale and not rc.DescriptorKeypoints().z_one_scale


def test_the_autoencoder_baseline_reports_progress_through_its_pre_training(
    reach_episodes: list[Path], tmp_path: Path
) -> None:
    progress: list[tuple[str, float]] = []
    hooks = TrainingHooks(
        on_metrics=lambda _step, m: progress.append(("ae" if "ae_loss" in m else "policy", m["progress"]))
    )
    config = PolicyTrainingConfig(
        representation=rc.Autoencoder(ae_pretrain_steps=25), steps=25, batch_size=2
    )  # one report each
    train_policy(config, reach_episodes[:1], [], tmp_path, hooks=hooks)
    values = [p for _, p in progress]
    assert progress[0][0] == "ae" and 0 < progress[0][1] <= 0.5  # the pre-training moves the bar
    assert values == sorted(values) and values[-1] == pytest.approx(1.0)
