"""The int8 copy of a frozen descriptor network: close to the float32 network, written beside every policy that
has a frozen network, run by `load_policy(..., precision="int8")`, refused when it is missing or changed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ml.descriptors.int8 import Int8DescriptorNet, calibration_frames, write_int8_net
from ml.descriptors.model import load_descriptor_model
from ml.policies.config import PolicyTrainingConfig
from ml.policies.representation_configs import DescriptorKeypoints
from ml.policies.runtime import PolicyFileError, load_policy
from ml.policies.training import INT8_FILE, train_policy
from sim.episode_reader import EpisodeReader
from sim.scenario import scenario_for_task
from sim.simulation import StationSim
from sim.task_runtime import ObjectConfig


def _rgb(path: Path) -> np.ndarray:
    reader = EpisodeReader(path)
    return np.stack([reader.frame(t, ["cameras/left/rgb"])["cameras/left/rgb"] for t in range(len(reader))])


def test_calibration_frames_spread_over_every_episode() -> None:
    a = np.zeros((10, 2, 2, 3), np.uint8)
    b = np.ones((5, 2, 2, 3), np.uint8)
    frames = calibration_frames([a, b], count=6)
    assert frames.shape == (6, 2, 2, 3)
    assert 0 < int(frames[:, 0, 0, 0].sum()) < 6  # frames of both episodes
    assert calibration_frames([b], count=32).shape[0] == 5  # no more frames than there are
    with pytest.raises(ValueError, match="no frames"):
        calibration_frames([])


def test_the_int8_network_describes_images_as_the_float32_network_does(
    reach_episodes: list[Path], descriptor_model_file: Path, tmp_path: Path
) -> None:
    net = load_descriptor_model(descriptor_model_file).net.eval()
    frames = np.concatenate([_rgb(p) for p in reach_episodes])
    path = write_int8_net(net, calibration_frames([frames], count=8), tmp_path / "int8.onnx")
    int8 = Int8DescriptorNet(path, net.config)
    images = torch.from_numpy(frames[[0, 7, 14]]).permute(0, 3, 1, 2).float() / 255.0  # a batch of three
    with torch.inference_mode():
        reference = net.forward_coarse(images)
    coarse = int8.forward_coarse(images)
    assert coarse.shape == reference.shape and coarse.dtype == torch.float32
    relative_rms = float(((coarse - reference) ** 2).mean().sqrt() / (reference**2).mean().sqrt())
    assert relative_rms < 0.1
    assert int8(images[:1]).shape == (1, net.descriptor_dim, 120, 160)  # upsampled to the image
    with pytest.raises(ValueError, match="image batch"):
        int8.forward_coarse(images[0])


def test_a_policy_runs_its_descriptor_network_in_bfloat16_or_in_int8(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path
) -> None:
    config = PolicyTrainingConfig(representation=DescriptorKeypoints(descriptor_mode="fixed"), steps=2, batch_size=2)
    result = train_policy(
        config, reach_episodes[:1], [], tmp_path, descriptor_model_path=descriptor_model_file, cache_dir=tmp_path
    )
    path = Path(str(result["model_path"]))
    assert (path.parent / INT8_FILE).is_file()
    sim = StationSim(scenario_for_task("reach_tr").with_resolution(160, 120))
    sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    obs = sim.observe(render=True)
    sim.close()
    keypoints: dict[str, np.ndarray] = {}
    for precision in ("float32", "bfloat16", "int8"):
        policy = load_policy(path, precision=precision)
        assert np.all(np.isfinite(policy.select_action(obs)))
        assert policy.last_keypoints is not None
        keypoints[precision] = policy.last_keypoints
    # [-1, 1] over 160 pixels: 0.05 is 4 pixels
    np.testing.assert_allclose(keypoints["bfloat16"], keypoints["float32"], atol=0.05)
    np.testing.assert_allclose(keypoints["int8"], keypoints["float32"], atol=0.05)
    with pytest.raises(ValueError, match="precision"):
        load_policy(path, precision="float16")  # type: ignore[arg-type]

    int8_file = path.parent / INT8_FILE
    original = int8_file.read_bytes()
    int8_file.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))
    with pytest.raises(PolicyFileError, match="changed since the policy was trained"):
        load_policy(path, precision="int8")
    int8_file.unlink()
    with pytest.raises(PolicyFileError, match="missing"):
        load_policy(path, precision="int8")
    assert np.all(np.isfinite(load_policy(path).select_action(obs)))  # float32 does not need it


def test_int8_is_refused_for_a_policy_without_a_frozen_descriptor_network(
    reach_episodes: list[Path], tmp_path: Path
) -> None:
    config = PolicyTrainingConfig(representation="gt_2d", steps=2, batch_size=2)
    result = train_policy(config, reach_episodes[:1], [], tmp_path)
    assert not (tmp_path / INT8_FILE).exists()
    with pytest.raises(PolicyFileError, match="frozen descriptor network; this policy has none"):
        load_policy(Path(str(result["model_path"])), precision="int8")


def test_a_policy_trained_without_the_int8_copy_runs_in_float32_and_refuses_int8(
    reach_episodes: list[Path], tmp_path: Path, descriptor_model_file: Path
) -> None:
    fixed = DescriptorKeypoints(descriptor_mode="fixed", int8_copy=False)
    config = PolicyTrainingConfig(representation=fixed, steps=2, batch_size=2)
    result = train_policy(
        config, reach_episodes[:1], [], tmp_path, descriptor_model_path=descriptor_model_file, cache_dir=tmp_path
    )
    path = Path(str(result["model_path"]))
    assert not (path.parent / INT8_FILE).exists()
    with pytest.raises(PolicyFileError, match="trained with int8_copy false"):
        load_policy(path, precision="int8")
    sim = StationSim(scenario_for_task("reach_tr").with_resolution(160, 120))
    sim.reset(ObjectConfig(0.0, 0.0, 0.0))
    obs = sim.observe(render=True)
    sim.close()
    assert np.all(np.isfinite(load_policy(path).select_action(obs)))
