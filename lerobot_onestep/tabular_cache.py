"""An in-memory copy of a state-only LeRobotDataset's columns, so an item costs tensor indexing.

LeRobot 0.6 reads every training item through a `datasets` query: the frame's row, then one query
per delta-timestamp key (the 16-step action chunk, ...), each of which copies the feature schema and
runs the torch transform row by row. On a state-only dataset that is 4-7 ms of CPU an item, so at
batch 32 the data worker needs 0.15-0.2 s a batch while a small model's update takes 0.05 s: a
benchmark run at DiTX 2 x 64 spent three quarters of its CPU reading parquet rows it had already read.

With `LEROBOT_ONESTEP_TABULAR_CACHE=1` in the environment, importing this package (LeRobot does so
through plugin discovery before it builds a dataset) replaces `DatasetReader.get_item` with a version
that, for a dataset with no camera or video features, converts every column to one tensor once (through
LeRobot's own `hf_transform_to_torch`, so values and dtypes are the same) and builds each item by
indexing those tensors. The item it returns equals LeRobot's key by key, padding masks and task string
included (`tests/test_tabular_cache.py` checks every frame of a dataset against the original). Datasets
with cameras go through LeRobot's code unchanged.

lerobot-train's data loader workers are spawned processes that do not import this package, so the cache
serves items only in the training process itself: `--num_workers=0`, which is what `bench success` and
`lerobot-onestep demo` pass for a state-only dataset (`sim.train.train_policy` sets the variable for the
runs it starts). Measured on reach-wall-v3-multiroute at DiTX 2 x 64, batch 32, 600 steps on 2 cores:
110 s with LeRobot's loader and one worker (two busy cores), 42 s with the cache and no worker (one
core), the same losses to the last digit. A user can set the variable for their own state-only runs.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

ENV_VAR = "LEROBOT_ONESTEP_TABULAR_CACHE"


class TabularColumns:
    """Every column of a loaded `hf_dataset` as one stacked tensor, with the episodes' index bounds."""

    def __init__(self, hf_dataset, episodes) -> None:
        rows = hf_dataset[:]  # the dataset's torch transform, applied to all rows at once
        self.columns = {key: torch.stack(list(values)) for key, values in rows.items()}
        self.source = hf_dataset
        self._episodes = episodes
        self._bounds: dict[int, tuple[int, int]] = {}

    def keys(self) -> list[str]:
        """The keys of an item's features (`frame_cache.FrameColumns` adds its cameras)."""
        return list(self.columns)

    def rows(self, key: str, indices: int | list[int]) -> torch.Tensor:
        """Feature `key` at relative row `indices` (one row for an int, stacked rows for a list)."""
        return self.columns[key][indices]

    def episode_bounds(self, ep_idx: int) -> tuple[int, int]:
        """`(dataset_from_index, dataset_to_index)` of episode `ep_idx`, read once from the metadata."""
        if ep_idx not in self._bounds:
            ep = self._episodes[ep_idx]
            self._bounds[ep_idx] = (int(ep["dataset_from_index"]), int(ep["dataset_to_index"]))
        return self._bounds[ep_idx]


def is_tabular(dataset_root: str | Path) -> bool:
    """Whether the LeRobotDataset at `dataset_root` has no image or video feature (`meta/info.json`);
    False when it cannot tell."""
    try:
        features = json.loads((Path(dataset_root) / "meta" / "info.json").read_text())["features"]
    except (OSError, ValueError, KeyError):
        return False
    return all(feature.get("dtype") not in ("image", "video") for feature in features.values())


def cacheable(reader) -> bool:
    """Whether the reader's items come from tabular columns only (no camera, video or depth features)."""
    meta = reader._meta
    return not meta.video_keys and not meta.camera_keys and reader._image_transforms is None


def cached_get_item(reader, idx: int, cache: TabularColumns | None = None) -> dict:
    """LeRobot's `DatasetReader.get_item(idx)` for a tabular dataset, from the reader's column tensors
    (or from `cache`, which `frame_cache` passes with the decoded camera frames in it)."""
    if cache is None:
        cache = reader.__dict__.get("_onestep_tabular")
        if cache is None or cache.source is not reader.hf_dataset:
            cache = TabularColumns(reader.hf_dataset, reader._meta.episodes)
            reader._onestep_tabular = cache
    item = {key: cache.rows(key, idx) for key in cache.keys()}
    if reader.delta_indices is not None:
        abs_idx = int(item["index"])
        ep_start, ep_end = cache.episode_bounds(int(item["episode_index"]))
        to_relative = reader._absolute_to_relative_idx
        # LeRobot's `_get_query_indices`, with the episode bounds cached: its metadata row read per item
        # costs about 0.1 ms, as much as the rest of this item (the tests pin the two equal).
        for key, deltas in reader.delta_indices.items():
            absolute = [min(ep_end - 1, max(ep_start, abs_idx + delta)) for delta in deltas]
            relative = absolute if to_relative is None else [to_relative[i] for i in absolute]
            item[key] = cache.rows(key, relative)
            item[f"{key}_is_pad"] = torch.BoolTensor(
                [(abs_idx + delta < ep_start) or (abs_idx + delta >= ep_end) for delta in deltas]
            )
    item["task"] = reader._meta.tasks.iloc[int(item["task_index"])].name
    return item


def wrap_get_item(marker: str, serve, serves) -> None:
    """Make `DatasetReader.get_item` answer with `serve(reader, idx)` for the readers `serves(reader)` accepts
    and with the method underneath otherwise; the wrapper keeps that method as its attribute `marker`, so
    wrapping twice under one marker is a no-op (the tabular and the frame cache each wrap once)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    underneath = DatasetReader.get_item
    if getattr(underneath, marker, None) is not None:
        return

    def get_item(self, idx):
        return serve(self, idx) if serves(self) else underneath(self, idx)

    setattr(get_item, marker, underneath)
    get_item.__doc__ = underneath.__doc__
    DatasetReader.get_item = get_item


def install() -> bool:
    """Patch `DatasetReader.get_item` when `LEROBOT_ONESTEP_TABULAR_CACHE=1`; return whether it is patched."""
    if os.environ.get(ENV_VAR, "0") != "1":
        return False
    wrap_get_item("_onestep_original", cached_get_item, cacheable)
    return True
