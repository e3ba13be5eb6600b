"""Which representation module and policy network a config asks for, for training and for loading a file."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ml.descriptors.network import DenseDescriptorNet, DescriptorNetConfig
from ml.policies.config import PolicyTrainingConfig
from ml.policies.data import GT_2D, GT_3D, camera_from_json, camera_to_json
from ml.policies.networks import LSTMPolicy, MLPPolicy, make_policy_net
from ml.policies.representations import (
    ChannelKeypoints,
    DescriptorKeypoints,
    FeaturePoints,
    GroundTruthPoints,
    TwoCameraKeypoints,
)
from ml.policies.spatial_softmax import SpatialSoftmaxEncoder
from sim.commands import O_ROBOT_DIM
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
    if rep in ("gt_3d", "gt_2d"):
        module = GroundTruthPoints(GT_3D if rep == "gt_3d" else GT_2D, config.keypoints)
    elif rep in ("dd_2d", "dd_3d"):
        if descriptor_net is None:
            raise ValueError(f"{rep} needs a trained descriptor network")
        init["network"] = descriptor_net.config.model_dump(mode="json")
        if config.descriptor_mode == "pretrained_channels":
            module = ChannelKeypoints(descriptor_net)
        else:
            if descriptor_set is None:
                raise ValueError(f"{rep} needs a descriptor set")
            init["descriptor_set_shape"] = list(descriptor_set.shape)
            module = _descriptor_keypoints(config, camera, descriptor_net, descriptor_set)
            if config.second_camera is not None:
                if second_camera is None or second_descriptor_set is None:
                    raise ValueError(f"second_camera {config.second_camera!r} needs that camera and its descriptor set")
                init["second_camera"] = camera_to_json(second_camera)
                init["second_descriptor_set_shape"] = list(second_descriptor_set.shape)
                second = _descriptor_keypoints(config, second_camera, descriptor_net, second_descriptor_set)
                module = TwoCameraKeypoints(module, second)
    elif rep == "e2e_resnet34":
        module = ChannelKeypoints(DenseDescriptorNet(_e2e_resnet_config("auto")))
    elif rep == "e2e":
        module = FeaturePoints(SpatialSoftmaxEncoder(feature_points=config.keypoints), trainable=True)
    elif rep == "ae":
        if encoder is None:
            raise ValueError("ae needs the pre-trained autoencoder's encoder")
        module = FeaturePoints(encoder, trainable=config.ae_finetune)
    else:
        raise ValueError(f"unknown representation {rep!r}")
    module.init_args = init
    return module


def _descriptor_keypoints(
    config: PolicyTrainingConfig, camera: CameraSpec, net: DenseDescriptorNet, descriptor_set: torch.Tensor
) -> DescriptorKeypoints:
    if config.eta is None:
        raise ValueError("eta is unset: resolve the config first")
    return DescriptorKeypoints(
        descriptor_set,
        config.eta,
        config.descriptor_mode,
        three_d=config.representation == "dd_3d",
        camera_K=torch.as_tensor(camera.K),
        camera_X_WC=torch.as_tensor(camera.X_WC),
        image_hw=(camera.height, camera.width),
        net=net if config.descriptor_mode == "dense" else None,
        resolution=config.descriptor_resolution,
        exclude_robot=bool(config.exclude_robot),  # None in policies saved before the option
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
    if config.uses_descriptors:
        if "network" in init and (net is None or config.descriptor_mode in ("dense", "pretrained_channels")):
            net = DenseDescriptorNet(DescriptorNetConfig.model_validate({**init["network"], "pretrained": "none"}))
        if "descriptor_set_shape" in init:
            descriptor_set = torch.zeros(*init["descriptor_set_shape"])
    second_camera = camera_from_json(init["second_camera"]) if "second_camera" in init else None
    second_set = torch.zeros(*init["second_descriptor_set_shape"]) if "second_descriptor_set_shape" in init else None
    encoder = SpatialSoftmaxEncoder(feature_points=config.keypoints) if config.representation == "ae" else None
    if config.representation == "e2e_resnet34":
        rep: nn.Module = ChannelKeypoints(DenseDescriptorNet(_e2e_resnet_config("none")))
    else:
        rep = make_representation(config, camera, net, descriptor_set, encoder, second_camera, second_set)
    return rep, make_net(config, z_dim)
