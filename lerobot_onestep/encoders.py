"""Observation encoders: turn a window of observations into DiTX conditioning tokens.

Each observation step contributes one token per state vector (`observation.state`,
`observation.environment_state`) and one per camera (a ResNet-18 feature, globally pooled). Tokens get
a learned embedding that tells the transformer which feature and which step they come from.
"""

from __future__ import annotations

import torch
import torchvision
from torch import Tensor, nn
from torchvision.transforms import CenterCrop, RandomCrop

from lerobot.configs.types import FeatureType

from .configuration_onestep_flow import OneStepFlowConfig


def replace_batchnorm_with_groupnorm(module: nn.Module, channels_per_group: int = 16) -> nn.Module:
    """Swap every BatchNorm2d for a GroupNorm with about `channels_per_group` channels a group."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            groups = max(1, child.num_features // channels_per_group)
            setattr(module, name, nn.GroupNorm(groups, child.num_features))
        else:
            replace_batchnorm_with_groupnorm(child, channels_per_group)
    return module


class ResNetImageEncoder(nn.Module):
    """ResNet trunk (GroupNorm by default) + global average pool + linear projection to one token."""

    def __init__(self, config: OneStepFlowConfig):
        super().__init__()
        weights = config.pretrained_backbone_weights
        backbone = getattr(torchvision.models, config.vision_backbone)(weights=weights)
        if config.use_group_norm:
            replace_batchnorm_with_groupnorm(backbone)
        feature_dim = backbone.fc.in_features
        self.trunk = nn.Sequential(*list(backbone.children())[:-2])  # drop avgpool and fc
        self.project = nn.Linear(feature_dim, config.dim_model)
        if config.crop_shape is not None:
            self.train_crop = RandomCrop(config.crop_shape) if config.crop_is_random else CenterCrop(config.crop_shape)
            self.eval_crop = CenterCrop(config.crop_shape)
        else:
            self.train_crop = self.eval_crop = None

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) images -> (N, dim_model) tokens."""
        crop = self.train_crop if self.training else self.eval_crop
        if crop is not None:
            images = crop(images)
        features = self.trunk(images).mean(dim=(-2, -1))
        return self.project(features)


class ObservationEncoder(nn.Module):
    """Encode a window of n_obs_steps observations into (B, n_obs_steps * n_features, dim_model) tokens."""

    def __init__(self, config: OneStepFlowConfig):
        super().__init__()
        self.config = config
        d = config.dim_model
        self.vector_keys: list[str] = []
        self.vector_proj = nn.ModuleDict()
        for key, ft in (config.input_features or {}).items():
            if ft.type in (FeatureType.STATE, FeatureType.ENV):
                self.vector_keys.append(key)
                self.vector_proj[_module_key(key)] = nn.Linear(ft.shape[0], d)
        self.image_keys = list(config.image_features)
        if self.image_keys:
            n_encoders = len(self.image_keys) if config.use_separate_rgb_encoder_per_camera else 1
            self.image_encoders = nn.ModuleList(ResNetImageEncoder(config) for _ in range(n_encoders))
        n_tokens = config.n_obs_steps * (len(self.vector_keys) + len(self.image_keys))
        self.token_embed = nn.Parameter(torch.zeros(1, n_tokens, d))
        nn.init.normal_(self.token_embed, std=0.02)
        self.norm = nn.LayerNorm(d)

    @property
    def input_keys(self) -> list[str]:
        return self.vector_keys + self.image_keys

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """Expects each input key with a time axis: vectors (B, T, F), images (B, T, 3, H, W)."""
        per_feature: list[Tensor] = []  # each (B, T, d)
        for key in self.vector_keys:
            per_feature.append(self.vector_proj[_module_key(key)](batch[key]))
        for i, key in enumerate(self.image_keys):
            images = batch[key]
            b, t = images.shape[:2]
            encoder = self.image_encoders[i if len(self.image_encoders) > 1 else 0]
            per_feature.append(encoder(images.flatten(0, 1)).view(b, t, -1))
        tokens = torch.stack(per_feature, dim=2).flatten(1, 2)  # (B, T * n_features, d), step-major
        return self.norm(tokens + self.token_embed)


def _module_key(key: str) -> str:
    # ModuleDict keys may not contain dots.
    return key.replace(".", "__")
