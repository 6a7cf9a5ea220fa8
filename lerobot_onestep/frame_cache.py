"""An in-memory copy of a camera LeRobotDataset's decoded frames, so an item costs tensor indexing.

LeRobot 0.6 reads a camera item by decoding: a PNG per image key and observation step, or a seek and a
decode in each camera's video file (lerobot-record's AV1) per observation step, on top of the `datasets`
queries the tabular cache (`tabular_cache`) removes for state. A small demonstration set fits in memory
decoded: 60 SO-101 episodes of ~50 frames from two 64 px cameras are 74 MB of uint8.

With `LEROBOT_ONESTEP_FRAME_CACHE=1` in the environment, importing this package (LeRobot does so through
plugin discovery before it builds a dataset) wraps `DatasetReader.get_item` with a version that, for a
dataset with camera features (images or RGB videos; no depth) whose frames fit in
`LEROBOT_ONESTEP_FRAME_CACHE_MB` (default 4096), decodes every frame once, with LeRobot's own decoders
(the `datasets` Image feature; `decode_video_frames` at each frame's timestamp, the video backend and
tolerance of the reader), keeps them as uint8, and builds each item by indexing those frames and the
tabular columns. Frames become float32 in [0, 1] as LeRobot makes them (`x.to(float32) / 255`), the
reader's image transforms are applied after, as LeRobot applies them. The item equals LeRobot's key by key
(`tests/test_frame_cache.py` checks every frame of an image and a video dataset). Other datasets go to
the `get_item` underneath (the tabular cache's, or LeRobot's).

As for the tabular cache, lerobot-train's data loader workers do not import this package: the cache serves
items in the training process (`--num_workers=0`), which `sim.train.train_policy` passes for a dataset
it caches. The measured speed-up is in docs/so101.md.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from .tabular_cache import TabularColumns, cached_get_item, wrap_get_item

ENV_VAR = "LEROBOT_ONESTEP_FRAME_CACHE"
MAX_MB_ENV_VAR = "LEROBOT_ONESTEP_FRAME_CACHE_MB"
DEFAULT_MAX_MB = 4096
# Rows of PNG frames decoded per `datasets` query while the cache is built.
_IMAGE_CHUNK = 256


def max_bytes() -> int:
    """The most decoded frame bytes the cache holds for one dataset (`LEROBOT_ONESTEP_FRAME_CACHE_MB`)."""
    return int(float(os.environ.get(MAX_MB_ENV_VAR, DEFAULT_MAX_MB)) * 2**20)


def frame_bytes(features: dict, camera_keys: list[str], n_frames: int) -> int:
    """Bytes of `n_frames` uint8 frames of every camera in `camera_keys` (shapes from the features)."""
    return n_frames * sum(math.prod(features[key]["shape"]) for key in camera_keys)


class FrameColumns(TabularColumns):
    """The tabular columns of a camera dataset plus every camera's frames, decoded, (N, C, H, W) uint8."""

    def __init__(self, reader) -> None:
        from lerobot.datasets.io_utils import hf_transform_to_torch

        meta = reader._meta
        hf_dataset = reader.hf_dataset
        image_keys = [key for key in meta.image_keys if key in hf_dataset.column_names]
        self.video_keys = list(meta.video_keys)
        self.uint8_keys = set(self.video_keys) if reader._return_uint8 else set()
        tabular = hf_dataset.select_columns([c for c in hf_dataset.column_names if c not in image_keys])
        tabular.set_transform(hf_transform_to_torch)  # the transform LeRobot's reader sets
        super().__init__(tabular, meta.episodes)
        self.source = hf_dataset
        self.frames: dict[str, torch.Tensor] = {}
        raw = hf_dataset.with_format(None)
        for key in image_keys:
            chunks = []
            for start in range(0, len(raw), _IMAGE_CHUNK):
                images = raw[start : start + _IMAGE_CHUNK][key]
                chunks.append(torch.from_numpy(np.stack([np.asarray(image) for image in images])))
            self.frames[key] = torch.cat(chunks).permute(0, 3, 1, 2).contiguous()
        for key in self.video_keys:
            self.frames[key] = self._decode_video(reader, key)

    def _decode_video(self, reader, key: str) -> torch.Tensor:
        """Every row's frame of video `key`, decoded as `DatasetReader._query_videos` does."""
        from lerobot.datasets.video_utils import decode_video_frames

        episodes = self.columns["episode_index"]
        timestamps = self.columns["timestamp"]
        frames: torch.Tensor | None = None
        for ep_idx in torch.unique(episodes).tolist():
            rows = torch.nonzero(episodes == ep_idx).squeeze(1)
            from_timestamp = reader._meta.episodes[ep_idx][f"videos/{key}/from_timestamp"]
            decoded = decode_video_frames(
                reader.root / reader._meta.get_video_file_path(ep_idx, key),
                [from_timestamp + ts for ts in timestamps[rows].tolist()],
                reader._tolerance_s,
                reader._video_backend,
                return_uint8=True,
            )
            if frames is None:
                frames = torch.empty((len(episodes), *decoded.shape[1:]), dtype=torch.uint8)
            frames[rows] = decoded
        assert frames is not None
        return frames

    def keys(self) -> list[str]:
        return [*self.columns, *self.frames]

    def rows(self, key: str, indices: int | list[int]) -> torch.Tensor:
        if key not in self.frames:
            return super().rows(key, indices)
        frames = self.frames[key][indices]
        if key not in self.uint8_keys:
            frames = frames.to(torch.float32) / 255
        # LeRobot squeezes the first dimension of decoded video frames: one query step gives (C, H, W).
        return frames.squeeze(0) if key in self.video_keys and isinstance(indices, list) else frames


def cacheable(reader) -> bool:
    """Whether the reader's dataset has cameras (no depth) whose decoded frames fit in `max_bytes()`."""
    meta = reader._meta
    if not meta.camera_keys or getattr(meta, "depth_keys", None):
        return False
    return frame_bytes(meta.features, meta.camera_keys, len(reader.hf_dataset)) <= max_bytes()


def cached_frame_item(reader, idx: int) -> dict:
    """LeRobot's `DatasetReader.get_item(idx)` for a camera dataset, from the reader's decoded frames."""
    cache = reader.__dict__.get("_onestep_frames")
    if cache is None or cache.source is not reader.hf_dataset:
        cache = FrameColumns(reader)
        reader._onestep_frames = cache
    item = cached_get_item(reader, idx, cache)
    if reader._image_transforms is not None:
        for key in reader._meta.camera_keys:
            item[key] = reader._image_transforms(item[key])
    return item


def is_cached(dataset_root: str | Path) -> bool:
    """Whether the LeRobotDataset at `dataset_root` has cameras whose frames the cache would hold (from
    `meta/info.json`; False when it cannot tell)."""
    try:
        info = json.loads((Path(dataset_root) / "meta" / "info.json").read_text())
        features = info["features"]
        cameras = [key for key, ft in features.items() if ft.get("dtype") in ("image", "video")]
        depth = any(ft.get("info", {}).get("is_depth_map") for ft in features.values() if ft.get("dtype") == "video")
        return bool(cameras) and not depth and frame_bytes(features, cameras, info["total_frames"]) <= max_bytes()
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


def install() -> bool:
    """Wrap `DatasetReader.get_item` when `LEROBOT_ONESTEP_FRAME_CACHE=1`; return whether it is wrapped."""
    if os.environ.get(ENV_VAR, "0") != "1":
        return False
    wrap_get_item("_onestep_frames_underneath", cached_frame_item, cacheable)
    return True
