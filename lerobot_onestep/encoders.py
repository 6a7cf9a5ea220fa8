"""Observation encoders: turn a window of observations into DiTX conditioning tokens.

Each observation step contributes one token per state vector (`observation.state`,
`observation.environment_state`), one per camera (a ResNet-18 feature, globally pooled, or a small CNN's
spatial-softmax keypoints) and one for the point cloud (`observation.point_cloud`, DP3's max-pooled point
feature). Tokens get a learned embedding that tells the transformer which feature and which step they come
from.
"""

from __future__ import annotations

import torch
import torchvision
from torch import Tensor, nn

from lerobot.configs.types import FeatureType

from .configuration_onestep_flow import OneStepFlowConfig
from .pointcloud import OBS_POINT_CLOUD


def crop_images(
    images: Tensor, crop_shape: tuple[int, int], *, random: bool, generator: torch.Generator | None = None
) -> Tensor:
    """Crop (B, T, 3, H, W) images to (B, T, 3, h, w): at one random offset per sample (shared by its T steps)
    with `random`, as training augments; at the centre otherwise, as the policy acts."""
    h, w = crop_shape
    height, width = images.shape[-2:]
    if h > height or w > width:
        raise ValueError(f"crop_shape={crop_shape} does not fit images of shape {tuple(images.shape[-3:])}.")
    if not random:
        top, left = (height - h) // 2, (width - w) // 2
        return images[..., top : top + h, left : left + w]
    b = images.shape[0]
    tops = torch.randint(0, height - h + 1, (b,), generator=generator, device=generator.device if generator else None)
    lefts = torch.randint(0, width - w + 1, (b,), generator=generator, device=generator.device if generator else None)
    # One host read of the offsets (not two per sample: a GPU generator's tensors would sync each time).
    offsets = torch.stack([tops, lefts], dim=1).tolist()
    return torch.stack([images[i, ..., top : top + h, left : left + w] for i, (top, left) in enumerate(offsets)])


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

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) images (already cropped, see `crop_images`) -> (N, dim_model) tokens."""
        features = self.trunk(images).mean(dim=(-2, -1))
        return self.project(features)


SPATIAL_SOFTMAX_KEYPOINTS = 32
"""Keypoints (feature maps, each giving an (x, y) position) of `SpatialSoftmaxImageEncoder`."""


def spatial_softmax(features: Tensor) -> Tensor:
    """Soft-argmax keypoints: (N, K, h, w) feature maps -> (N, 2K) expected (x, y) positions in [-1, 1] under
    each channel's softmax over its h * w positions (Levine et al. 2016; Diffusion Policy's image head)."""
    n, k, h, w = features.shape
    attention = features.flatten(2).softmax(dim=-1).view(n, k, h, w)
    ys = torch.linspace(-1.0, 1.0, h, device=features.device, dtype=features.dtype)
    xs = torch.linspace(-1.0, 1.0, w, device=features.device, dtype=features.dtype)
    x = (attention.sum(dim=2) * xs).sum(dim=-1)  # marginal over rows, then E[x]
    y = (attention.sum(dim=3) * ys).sum(dim=-1)
    return torch.cat([x, y], dim=1)


class SpatialSoftmaxImageEncoder(nn.Module):
    """A small CNN with a spatial-softmax keypoint head, one token per image (`vision_backbone="spatial_softmax"`).

    Four 3x3 convolutions (32, 64, 64, 64 channels; the first and third of stride 2, so a 64 px image keeps a
    16 x 16 map) with GroupNorm (BatchNorm without `use_group_norm`) and ReLU, a 1x1 convolution to
    `SPATIAL_SOFTMAX_KEYPOINTS` maps, their soft-argmax positions (`spatial_softmax`) and a linear projection.
    Unlike the ResNet's global average pool, the token says *where* things are in the image; at 64 px it costs
    about a quarter of a ResNet-18's multiply-adds.
    """

    def __init__(self, config: OneStepFlowConfig):
        super().__init__()

        def norm(channels: int) -> nn.Module:
            return nn.GroupNorm(max(1, channels // 16), channels) if config.use_group_norm else nn.BatchNorm2d(channels)

        layers: list[nn.Module] = []
        width = 3
        for channels, stride in ((32, 2), (64, 1), (64, 2), (64, 1)):
            layers += [nn.Conv2d(width, channels, 3, stride=stride, padding=1), norm(channels), nn.ReLU()]
            width = channels
        layers.append(nn.Conv2d(width, SPATIAL_SOFTMAX_KEYPOINTS, 1))
        self.trunk = nn.Sequential(*layers)
        self.project = nn.Linear(2 * SPATIAL_SOFTMAX_KEYPOINTS, config.dim_model)

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) images (already cropped, see `crop_images`) -> (N, dim_model) tokens."""
        return self.project(spatial_softmax(self.trunk(images)))


IMAGE_ENCODERS = {"spatial_softmax": SpatialSoftmaxImageEncoder}
"""Image encoders by `vision_backbone`, besides torchvision's ResNets ("resnet18", ...)."""


def image_encoder(config: OneStepFlowConfig) -> nn.Module:
    """The encoder `config.vision_backbone` names."""
    return IMAGE_ENCODERS.get(config.vision_backbone, ResNetImageEncoder)(config)


class DP3Encoder(nn.Module):
    """3D Diffusion Policy's point encoder (Ze et al. 2024): one token for an unordered point cloud.

    Each point p (xyz, optionally + rgb) is normalised as ((xyz - c) / s, rgb) with the fixed centre c
    and scale s of the config, mapped by a shared per-point MLP of Linear + LayerNorm + ReLU layers, and
    the cloud is max-pooled over its points before a Linear + LayerNorm projection:
        token = LN(W max_i MLP(p_i) + b)
    The max over points makes the token invariant to the order of the points (and to repeated points).
    """

    def __init__(
        self,
        in_channels: int,
        out_dim: int,
        hidden_dims: tuple[int, ...] = (64, 128, 256),
        center: tuple[float, float, float] = (0.0, 0.0, 0.0),
        scale: float = 1.0,
    ):
        super().__init__()
        if in_channels not in (3, 6):
            raise ValueError(f"DP3Encoder in_channels={in_channels!r} is invalid: expected 3 (xyz) or 6 (xyz + rgb).")
        self.in_channels = in_channels
        layers: list[nn.Module] = []
        width = in_channels
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.ReLU()]
            width = hidden
        self.point_mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))
        # Fixed by the config (not learned, not saved): the checkpoint's config.json carries them.
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32), persistent=False)
        self.scale = float(scale)

    def forward(self, points: Tensor) -> Tensor:
        """(N, num_points, C >= in_channels) clouds -> (N, out_dim) tokens; extra channels are ignored."""
        xyz = (points[..., :3] - self.center.to(points.dtype)) / self.scale
        features = xyz if self.in_channels == 3 else torch.cat([xyz, points[..., 3:6]], dim=-1)
        return self.project(self.point_mlp(features).amax(dim=-2))


class ObservationEncoder(nn.Module):
    """Encode a window of n_obs_steps observations into (B, n_obs_steps * n_features, dim_model) tokens."""

    def __init__(self, config: OneStepFlowConfig):
        super().__init__()
        self.config = config
        d = config.dim_model
        self.vector_keys: list[str] = []
        self.vector_proj = nn.ModuleDict()
        for key, ft in (config.input_features or {}).items():
            if key != OBS_POINT_CLOUD and ft.type in (FeatureType.STATE, FeatureType.ENV):
                self.vector_keys.append(key)
                self.vector_proj[_module_key(key)] = nn.Linear(ft.shape[0], d)
        self.image_keys = list(config.image_features)
        if self.image_keys:
            n_encoders = len(self.image_keys) if config.use_separate_rgb_encoder_per_camera else 1
            self.image_encoders = nn.ModuleList(image_encoder(config) for _ in range(n_encoders))
        self.point_cloud_keys = [OBS_POINT_CLOUD] if config.point_cloud_feature is not None else []
        if self.point_cloud_keys:
            self.point_cloud_encoder = DP3Encoder(
                in_channels=6 if config.use_point_cloud_color else 3,
                out_dim=d,
                hidden_dims=config.point_cloud_hidden_dims,
                center=config.point_cloud_center,
                scale=config.point_cloud_scale,
            )
        n_tokens = config.n_obs_steps * len(self.input_keys)
        self.token_embed = nn.Parameter(torch.zeros(1, n_tokens, d))
        nn.init.normal_(self.token_embed, std=0.02)
        self.norm = nn.LayerNorm(d)

    @property
    def input_keys(self) -> list[str]:
        return self.vector_keys + self.image_keys + self.point_cloud_keys

    def crop(self, batch: dict[str, Tensor], *, random: bool, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """`batch` with every camera's images cropped to `crop_shape` (`crop_images`); unchanged without it.
        Training crops once and encodes the same view with the student and the teacher."""
        if self.config.crop_shape is None or not self.image_keys:
            return batch
        out = dict(batch)
        for key in self.image_keys:
            out[key] = crop_images(batch[key], self.config.crop_shape, random=random, generator=generator)
        return out

    def forward(self, batch: dict[str, Tensor], cropped: bool = False) -> Tensor:
        """Expects each input key with a time axis: vectors (B, T, F), images (B, T, 3, H, W), point
        clouds (B, T, num_points, 3 or 6). Images are centre-cropped to `crop_shape` unless `cropped` says
        the caller has cropped them already (`crop`)."""
        if not cropped:
            batch = self.crop(batch, random=False)
        per_feature: list[Tensor] = []  # each (B, T, d)
        for key in self.vector_keys:
            per_feature.append(self.vector_proj[_module_key(key)](batch[key]))
        for i, key in enumerate(self.image_keys):
            images = batch[key]
            b, t = images.shape[:2]
            encoder = self.image_encoders[i if len(self.image_encoders) > 1 else 0]
            per_feature.append(encoder(images.flatten(0, 1)).view(b, t, -1))
        for key in self.point_cloud_keys:
            clouds = batch[key]
            b, t = clouds.shape[:2]
            per_feature.append(self.point_cloud_encoder(clouds.flatten(0, 1)).view(b, t, -1))
        tokens = torch.stack(per_feature, dim=2).flatten(1, 2)  # (B, T * n_features, d), step-major
        return self.norm(tokens + self.token_embed)


def _module_key(key: str) -> str:
    # ModuleDict keys may not contain dots.
    return key.replace(".", "__")
