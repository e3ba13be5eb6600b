"""Which representation module and policy network a config asks for, for training and for loading a file."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ml.descriptors.network import DenseDescriptorNet, DescriptorNetConfig
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import GT_2D, GT_3D, camera_from_json, camera_to_json
from ml.policies.networks import LSTMPolicy, MLPPolicy, make_policy_net
from ml.policies.representation_configs import Autoencoder, EndToEnd, EndToEndResNet, GroundTruth
from ml.policies.representation_configs import DescriptorKeypoints as DescriptorKeypointsConfig
from ml.policies.representations import (
    ChannelKeypoints,
    DescriptorKeypoints,
    FeaturePoints,
    GroundTruthPoints,
    TwoCameraKeypoints,
)
from ml.policies.spatial_softmax import SpatialSoftmaxEncoder
from sim.commands import O_ROBOT_DIM
from sim.object_points import POINTS_PER_OBJECT
from sim.station import CameraSpec

E2E_RESNET_CHANNELS = 16  # E2E on the DD architecture: ResNet-34, D = 16 (PAPER)


def _e2e_resnet_config(pretrained: str) -> DescriptorNetConfig:
    return DescriptorNetConfig(
        backbone="resnet34", descriptor_dim=E2E_RESNET_CHANNELS, output_stride=8, pretrained=pretrained
    )


def make_representation(
    config: PolicyTrainingConfig,
    camera: CameraSpec,
    descriptor_net: DenseDescriptorNet | None = None,
    descriptor_set: torch.Tensor | None = None,
    encoder: SpatialSoftmaxEncoder | None = None,
    second_camera: CameraSpec | None = None,
    second_descriptor_set: torch.Tensor | None = None,
) -> nn.Module:
    """The representation module a (resolved) config trains, with `init_args` recording how to rebuild it.

    dd_* need the descriptor network (and, except for pretrained_channels, the descriptor set; with
    `second_camera` also that camera and its descriptor set); ae needs the pre-trained encoder.
    """
    rep = config.representation
    init: dict[str, Any] = {}
    module: nn.Module
    match rep:
        case GroundTruth():
            module = GroundTruthPoints(GT_3D if rep.three_d else GT_2D, POINTS_PER_OBJECT)
        case DescriptorKeypointsConfig():
            second = (second_camera, second_descriptor_set)
            module = _descriptor_module(rep, camera, descriptor_net, descriptor_set, second, init)
        case EndToEndResNet():
            module = ChannelKeypoints(DenseDescriptorNet(_e2e_resnet_config("auto")))
        case EndToEnd():
            module = FeaturePoints(SpatialSoftmaxEncoder(feature_points=rep.keypoints), trainable=True)
        case Autoencoder():
            if encoder is None:
                raise ValueError("ae needs the pre-trained autoencoder's encoder")
            module = FeaturePoints(encoder, trainable=rep.ae_finetune)
    module.init_args = init
    return module


def _descriptor_module(
    rep: DescriptorKeypointsConfig,
    camera: CameraSpec,
    descriptor_net: DenseDescriptorNet | None,
    descriptor_set: torch.Tensor | None,
    second: tuple[CameraSpec | None, torch.Tensor | None],
    init: dict[str, Any],
) -> nn.Module:
    """dd_2d / dd_3d's module (one camera's keypoints, both cameras', or the network's channels); `second` is the
    second camera and its descriptor set; what rebuilds the module goes into `init`."""
    if descriptor_net is None:
        raise ValueError(f"{rep.kind} needs a trained descriptor network")
    init["network"] = descriptor_net.config.model_dump(mode="json")
    if rep.descriptor_mode == "pretrained_channels":
        return ChannelKeypoints(descriptor_net)
    if descriptor_set is None:
        raise ValueError(f"{rep.kind} needs a descriptor set")
    init["descriptor_set_shape"] = list(descriptor_set.shape)
    module = _descriptor_keypoints(rep, camera, descriptor_net, descriptor_set)
    if rep.second_camera is None:
        return module
    second_camera, second_descriptor_set = second
    if second_camera is None or second_descriptor_set is None:
        raise ValueError(f"second_camera {rep.second_camera!r} needs that camera and its descriptor set")
    init["second_camera"] = camera_to_json(second_camera)
    init["second_descriptor_set_shape"] = list(second_descriptor_set.shape)
    return TwoCameraKeypoints(module, _descriptor_keypoints(rep, second_camera, descriptor_net, second_descriptor_set))


def _descriptor_keypoints(
    rep: DescriptorKeypointsConfig, camera: CameraSpec, net: DenseDescriptorNet, descriptor_set: torch.Tensor
) -> DescriptorKeypoints:
    if rep.eta is None:
        raise ValueError("eta is unset: resolve the config first")
    return DescriptorKeypoints(
        descriptor_set,
        rep.eta,
        rep.descriptor_mode,
        three_d=rep.three_d,
        camera_K=torch.as_tensor(camera.K),
        camera_X_WC=torch.as_tensor(camera.X_WC),
        image_hw=(camera.height, camera.width),
        net=net if rep.descriptor_mode == "dense" else None,
        resolution=rep.descriptor_resolution,
        exclude_robot=bool(rep.exclude_robot),  # None in policies saved before the option
    )


def make_net(config: PolicyTrainingConfig, z_dim: int) -> MLPPolicy | LSTMPolicy:
    """The policy network for inputs [z, o_robot]."""
    return make_policy_net(config.policy, z_dim + O_ROBOT_DIM, config.mlp_hidden, config.mlp_dropout)


def build_policy_parts(
    config: PolicyTrainingConfig,
    camera: CameraSpec,
    init: dict[str, Any],
    frozen_net: DenseDescriptorNet | None,
    z_dim: int,
) -> tuple[nn.Module, MLPPolicy | LSTMPolicy]:
    """Empty modules of the right shapes for a saved policy (its weights are loaded next)."""
    net: DenseDescriptorNet | None = frozen_net
    descriptor_set = None
    dd = config.descriptor_keypoints
    if dd is not None:
        if "network" in init and (net is None or not dd.frozen_descriptors):
            net = DenseDescriptorNet(DescriptorNetConfig.model_validate({**init["network"], "pretrained": "none"}))
        if "descriptor_set_shape" in init:
            descriptor_set = torch.zeros(*init["descriptor_set_shape"])
    second_camera = camera_from_json(init["second_camera"]) if "second_camera" in init else None
    second_set = torch.zeros(*init["second_descriptor_set_shape"]) if "second_descriptor_set_shape" in init else None
    rep = config.representation
    encoder = SpatialSoftmaxEncoder(feature_points=rep.keypoints) if isinstance(rep, Autoencoder) else None
    if isinstance(rep, EndToEndResNet):
        module: nn.Module = ChannelKeypoints(DenseDescriptorNet(_e2e_resnet_config("none")))
    else:
        module = make_representation(config, camera, net, descriptor_set, encoder, second_camera, second_set)
    return module, make_net(config, z_dim)
