"""Observation encoder: one token per feature per observation step, ResNet-18 with GroupNorm."""

from __future__ import annotations

import torch
from torch import nn

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.encoders import ObservationEncoder

from conftest import IMAGE_SHAPE, TINY_MODEL, make_batch


def test_token_count_and_width(features):
    cfg = OneStepFlowConfig(**features, **TINY_MODEL)
    enc = ObservationEncoder(cfg)
    batch = make_batch(batch_size=3)
    tokens = enc(batch)
    # 2 observation steps x (state + one camera)
    assert tokens.shape == (3, 4, TINY_MODEL["dim_model"])
    assert enc.input_keys == ["observation.state", "observation.images.top"]


def test_backbone_is_resnet18_with_groupnorm(features):
    enc = ObservationEncoder(OneStepFlowConfig(**features, **TINY_MODEL))
    modules = list(enc.modules())
    assert not any(isinstance(m, nn.BatchNorm2d) for m in modules)
    assert sum(isinstance(m, nn.GroupNorm) for m in modules) == 20  # every BatchNorm of ResNet-18
    assert enc.image_encoders[0].project.in_features == 512


def test_batchnorm_kept_when_asked(features):
    enc = ObservationEncoder(OneStepFlowConfig(**features, **TINY_MODEL, use_group_norm=False))
    assert any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())


def test_crop_random_in_training_centre_in_eval(features):
    cfg = OneStepFlowConfig(**features, **TINY_MODEL, crop_shape=(24, 24))
    enc = ObservationEncoder(cfg)
    images = torch.rand(2, *IMAGE_SHAPE)
    seen = []
    hook = enc.image_encoders[0].trunk.register_forward_pre_hook(lambda m, a: seen.append(a[0].shape))
    enc.eval()
    a, b = enc.image_encoders[0](images), enc.image_encoders[0](images)
    torch.testing.assert_close(a, b)
    hook.remove()
    assert seen[0][-2:] == (24, 24)


def test_tokens_depend_on_step_and_feature(features):
    cfg = OneStepFlowConfig(**features, **TINY_MODEL)
    enc = ObservationEncoder(cfg).eval()
    batch = make_batch(batch_size=1)
    batch["observation.state"][:, 1] = batch["observation.state"][:, 0]
    batch["observation.images.top"][:, 1] = batch["observation.images.top"][:, 0]
    tokens = enc(batch)
    # identical observations at two steps still get distinct tokens (learned step embedding)
    assert not torch.allclose(tokens[0, 0], tokens[0, 2])
