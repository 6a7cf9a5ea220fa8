"""Observation encoder: one token per feature per observation step, ResNet-18 with GroupNorm, DP3 for clouds."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.encoders import (
    SPATIAL_SOFTMAX_KEYPOINTS,
    DP3Encoder,
    ObservationEncoder,
    SpatialSoftmaxImageEncoder,
    crop_images,
    spatial_softmax,
)

from conftest import ACTION_DIM, IMAGE_SHAPE, STATE_DIM, TINY_MODEL, make_batch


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


def positions(batch_size: int, steps: int, height: int, width: int) -> torch.Tensor:
    """(B, T, 3, H, W) images whose pixel (y, x) holds 1000 y + x, so a crop's corner names its offset."""
    grid = 1000 * torch.arange(height)[:, None] + torch.arange(width)[None, :]
    return grid.float().expand(batch_size, steps, 3, height, width).clone()


def offsets(crops: torch.Tensor) -> list[tuple[int, int]]:
    """(top, left) of each sample's crop of `positions` images, checked to be shared by its steps and channels."""
    corner = crops[..., 0, 0]  # (B, T, 3)
    assert (corner == corner[:, :1, :1]).all(), "one offset per sample, shared by its steps and channels"
    return [divmod(int(value), 1000) for value in corner[:, 0, 0]]


def test_crop_images_draws_one_random_offset_per_sample_from_the_generator():
    images = positions(16, 2, 32, 32)
    crops = crop_images(images, (24, 20), random=True, generator=torch.Generator().manual_seed(0))
    assert crops.shape == (16, 2, 3, 24, 20)
    drawn = offsets(crops)
    assert all(0 <= top <= 8 and 0 <= left <= 12 for top, left in drawn)
    # Each crop is the window of its sample's image at that offset.
    for i, (top, left) in enumerate(drawn):
        assert torch.equal(crops[i], images[i, ..., top : top + 24, left : left + 20])
    assert len(set(drawn)) > 1  # the samples of a batch are augmented differently
    again = crop_images(images, (24, 20), random=True, generator=torch.Generator().manual_seed(0))
    other = crop_images(images, (24, 20), random=True, generator=torch.Generator().manual_seed(1))
    assert torch.equal(again, crops) and not torch.equal(other, crops)  # the seed decides the crops


@pytest.mark.parametrize(("size", "crop", "corner"), [(32, (24, 24), (4, 4)), (33, (24, 20), (4, 6))])
def test_crop_images_centre_crop_is_the_middle_window(size, crop, corner):
    images = positions(3, 2, size, size)
    centre = crop_images(images, crop, random=False)
    top, left = corner
    assert torch.equal(centre, images[..., top : top + crop[0], left : left + crop[1]])
    assert offsets(centre) == [corner] * 3


def test_crop_images_refuses_a_crop_larger_than_the_image():
    images = torch.rand(2, 2, 3, 32, 32)
    for crop in ((33, 24), (24, 40)):
        with pytest.raises(ValueError, match=r"crop_shape=\(\d+, \d+\) does not fit images of shape \(3, 32, 32\)"):
            crop_images(images, crop, random=True, generator=torch.Generator().manual_seed(0))
    assert torch.equal(crop_images(images, (32, 32), random=True), images)  # a full-size crop is the image


def test_encoder_centre_crops_its_images_unless_they_are_already_cropped(features):
    cfg = OneStepFlowConfig(**features, **TINY_MODEL, crop_shape=(24, 24))
    enc = ObservationEncoder(cfg)
    batch = make_batch(batch_size=3)
    seen = []
    enc.image_encoders[0].trunk.register_forward_pre_hook(lambda m, a: seen.append(a[0].shape[-2:]))
    centre = {**batch, "observation.images.top": batch["observation.images.top"][..., 4:28, 4:28]}
    for mode in (True, False):  # in training mode too: only the policy's training step crops at random
        enc.train(mode)
        torch.testing.assert_close(enc(batch), enc(centre, cropped=True), rtol=0, atol=0)
    assert set(seen) == {(24, 24)}
    # `crop` gives the training step its random view, which `cropped=True` then encodes as it is.
    view = enc.crop(batch, random=True, generator=torch.Generator().manual_seed(0))
    assert view["observation.images.top"].shape == (3, 2, 3, 24, 24)
    assert torch.equal(view["observation.state"], batch["observation.state"])
    assert not torch.allclose(enc(view, cropped=True), enc(batch))
    # Without crop_shape the images are encoded whole.
    uncropped = ObservationEncoder(OneStepFlowConfig(**features, **TINY_MODEL))
    assert uncropped.crop(batch, random=True) is batch


def test_tokens_depend_on_step_and_feature(features):
    cfg = OneStepFlowConfig(**features, **TINY_MODEL)
    enc = ObservationEncoder(cfg).eval()
    batch = make_batch(batch_size=1)
    batch["observation.state"][:, 1] = batch["observation.state"][:, 0]
    batch["observation.images.top"][:, 1] = batch["observation.images.top"][:, 0]
    tokens = enc(batch)
    # identical observations at two steps still get distinct tokens (learned step embedding)
    assert not torch.allclose(tokens[0, 0], tokens[0, 2])


# ========= point clouds (DP3) =========


def point_cloud_features(num_points: int = 64, channels: int = 3) -> dict:
    return {
        "input_features": {
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.point_cloud": PolicyFeature(FeatureType.STATE, (num_points, channels)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    }


def test_dp3_encoder_layers_and_shapes():
    enc = DP3Encoder(in_channels=3, out_dim=32)
    linears = [m for m in enc.point_mlp if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 64), (64, 128), (128, 256)]
    assert [type(m) for m in enc.point_mlp[:3]] == [nn.Linear, nn.LayerNorm, nn.ReLU]
    assert [type(m) for m in enc.project] == [nn.Linear, nn.LayerNorm]
    assert enc(torch.randn(5, 100, 3)).shape == (5, 32)


def test_dp3_token_is_invariant_to_point_order_and_repeats():
    torch.manual_seed(0)
    enc = DP3Encoder(in_channels=6, out_dim=16)
    cloud = torch.rand(2, 50, 6)
    shuffled = cloud[:, torch.randperm(50)]
    repeated = torch.cat([cloud, cloud[:, :7]], dim=1)  # FPS pads a small cloud this way
    torch.testing.assert_close(enc(shuffled), enc(cloud))
    torch.testing.assert_close(enc(repeated), enc(cloud))
    assert not torch.allclose(enc(cloud[:, :25]), enc(cloud))  # but it does depend on the points


def test_dp3_centres_and_scales_xyz_only():
    torch.manual_seed(0)
    plain = DP3Encoder(in_channels=6, out_dim=16)
    centred = DP3Encoder(in_channels=6, out_dim=16, center=(0.1, 0.6, 0.2), scale=0.5)
    centred.load_state_dict(plain.state_dict())  # center/scale are config, not weights
    cloud = torch.rand(3, 40, 6)
    expected_input = cloud.clone()
    expected_input[..., :3] = (cloud[..., :3] - torch.tensor([0.1, 0.6, 0.2])) / 0.5
    torch.testing.assert_close(centred(cloud), plain(expected_input))


def test_observation_encoder_adds_one_point_cloud_token_per_step():
    cfg = OneStepFlowConfig(**point_cloud_features(), point_cloud_num_points=64, **TINY_MODEL)
    enc = ObservationEncoder(cfg)
    assert enc.vector_keys == ["observation.state"]  # the cloud is not a state vector
    assert enc.input_keys == ["observation.state", "observation.point_cloud"]
    batch = {"observation.state": torch.randn(3, 2, STATE_DIM), "observation.point_cloud": torch.rand(3, 2, 64, 3)}
    assert enc(batch).shape == (3, 4, TINY_MODEL["dim_model"])  # 2 steps x (state + cloud)


def test_colour_channels_are_used_only_when_asked():
    batch = {"observation.state": torch.zeros(1, 2, STATE_DIM), "observation.point_cloud": torch.rand(1, 2, 64, 6)}
    recoloured = {**batch, "observation.point_cloud": batch["observation.point_cloud"].clone()}
    recoloured["observation.point_cloud"][..., 3:] = torch.rand(1, 2, 64, 3)
    for use_color in (False, True):
        torch.manual_seed(0)
        cfg = OneStepFlowConfig(
            **point_cloud_features(channels=6), point_cloud_num_points=64, use_point_cloud_color=use_color, **TINY_MODEL
        )
        enc = ObservationEncoder(cfg).eval()
        assert enc.point_cloud_encoder.point_mlp[0].in_features == (6 if use_color else 3)
        assert torch.allclose(enc(batch), enc(recoloured)) is not use_color


# ========= the spatial-softmax encoder =========


def test_spatial_softmax_returns_each_maps_expected_position():
    maps = torch.full((2, 3, 5, 9), -1e4)
    maps[0, 0, 0, 0] = 0.0  # top-left: (x, y) = (-1, -1)
    maps[0, 1, 4, 8] = 0.0  # bottom-right: (1, 1)
    maps[0, 2, 2, 6] = 0.0  # row 2 of 5 (y = 0), column 6 of 9 (x = 0.5)
    maps[1] = 0.0  # flat: the centre
    keypoints = spatial_softmax(maps)
    assert keypoints.shape == (2, 6)  # x of the K maps, then their y
    torch.testing.assert_close(keypoints[0], torch.tensor([-1.0, 1.0, 0.5, -1.0, 1.0, 0.0]))
    torch.testing.assert_close(keypoints[1], torch.zeros(6), atol=1e-6, rtol=0)


def test_spatial_softmax_encoder_gives_one_token_per_image_from_keypoints(features):
    cfg = OneStepFlowConfig(**features, **TINY_MODEL, vision_backbone="spatial_softmax")
    enc = ObservationEncoder(cfg)
    image_encoder = enc.image_encoders[0]
    assert isinstance(image_encoder, SpatialSoftmaxImageEncoder)
    assert image_encoder.project.in_features == 2 * SPATIAL_SOFTMAX_KEYPOINTS
    assert not any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    tokens = enc(make_batch(batch_size=3))
    assert tokens.shape == (3, 4, TINY_MODEL["dim_model"])
    # Its parameters: under a fiftieth of the ResNet-18 encoder's.
    resnet = ObservationEncoder(OneStepFlowConfig(**features, **TINY_MODEL)).image_encoders[0]
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(image_encoder) * 50 < count(resnet)
