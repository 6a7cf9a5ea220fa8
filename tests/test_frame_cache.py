"""The frame cache serves exactly LeRobot's items for image and video datasets, and only when asked to."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import write_dataset
from test_tabular_cache import assert_same_items

from lerobot_onestep import frame_cache, tabular_cache


def write_video_dataset(root, n_episodes: int = 3, length: int = 12):
    """Two 32 px cameras stored as AV1 videos (as lerobot-record stores them), 6-d state and action."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    camera = {"dtype": "video", "shape": (32, 32, 3), "names": ["height", "width", "channels"]}
    features = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"s{i}" for i in range(6)]},
        "action": {"dtype": "float32", "shape": (6,), "names": [f"a{i}" for i in range(6)]},
        "observation.images.front": camera,
        "observation.images.wrist": camera,
    }
    ds = LeRobotDataset.create(repo_id="local/onestep_video", fps=10, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    for _ in range(n_episodes):
        for k in range(length):
            image = np.zeros((32, 32, 3), dtype=np.uint8)
            image[: 2 + 2 * k] = rng.integers(0, 255, 3, dtype=np.uint8)
            state = rng.normal(size=6).astype(np.float32)
            ds.add_frame({
                "observation.state": state, "action": state, "task": "pick",
                "observation.images.front": image, "observation.images.wrist": 255 - image,
            })  # fmt: skip
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def video_dataset_root(tmp_path_factory):
    return write_video_dataset(tmp_path_factory.mktemp("frames") / "video_ds")


def load(root, episodes=None, deltas=None, repo_id="local/onestep_test"):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id=repo_id, root=root, episodes=episodes, delta_timestamps=deltas)


CAMERA_DELTAS = {  # two observation steps (padding at the episode start) and a 16-step action chunk
    "observation.state": [-0.1, 0.0],
    "observation.images.front": [-0.1, 0.0],
    "observation.images.wrist": [-0.1, 0.0],
    "action": [k / 10 for k in range(16)],
}


@pytest.mark.parametrize(
    ("episodes", "deltas"),
    [
        (None, CAMERA_DELTAS),
        ([0, 2], CAMERA_DELTAS),
        (None, None),
        (None, {"observation.images.front": [0.0], "action": [0.0, 0.1]}),  # one step: LeRobot squeezes it
    ],
)
def test_cached_items_equal_lerobots_for_every_frame_of_a_video_dataset(video_dataset_root, episodes, deltas):
    dataset = load(video_dataset_root, episodes, deltas, repo_id="local/onestep_video")
    reader = dataset._ensure_reader()
    assert frame_cache.cacheable(reader) and not tabular_cache.cacheable(reader)
    for idx in range(len(dataset)):
        assert_same_items(dataset[idx], frame_cache.cached_frame_item(reader, idx))
    assert reader._onestep_frames.frames["observation.images.front"].dtype == torch.uint8


def test_cached_items_equal_lerobots_for_every_frame_of_an_image_dataset(image_dataset):
    deltas = {"observation.state": [-0.1, 0.0], "observation.images.top": [-0.1, 0.0], "action": [0.0, 0.1, 0.2]}
    for with_deltas in (deltas, None):
        dataset = load(image_dataset, deltas=with_deltas)
        reader = dataset._ensure_reader()
        assert frame_cache.cacheable(reader)
        for idx in range(len(dataset)):
            assert_same_items(dataset[idx], frame_cache.cached_frame_item(reader, idx))
        assert frame_cache.cached_frame_item(reader, 0)["observation.images.top_is_pad" if with_deltas else "index"].numel()


def test_image_transforms_are_applied_after_the_cache(image_dataset):
    def darken(image):
        return image * 0.5

    reference = load(image_dataset)
    reference._ensure_reader().set_image_transforms(darken)
    cached = load(image_dataset)
    reader = cached._ensure_reader()
    reader.set_image_transforms(darken)
    for idx in (0, 7, len(cached) - 1):
        assert_same_items(reference[idx], frame_cache.cached_frame_item(reader, idx))


def test_state_only_and_oversized_datasets_are_left_to_the_loader_underneath(
    video_dataset_root, tmp_path, monkeypatch
):
    state_root = write_dataset(tmp_path / "state_ds", n_episodes=1, length=5, with_image=False)
    assert not frame_cache.cacheable(load(state_root)._ensure_reader())
    assert not frame_cache.is_cached(state_root) and frame_cache.is_cached(video_dataset_root)
    reader = load(video_dataset_root, repo_id="local/onestep_video")._ensure_reader()
    needed = frame_cache.frame_bytes(reader._meta.features, reader._meta.camera_keys, len(reader.hf_dataset))
    assert needed == 36 * 2 * 32 * 32 * 3
    monkeypatch.setenv(frame_cache.MAX_MB_ENV_VAR, str((needed - 1) / 2**20))
    assert not frame_cache.cacheable(reader) and not frame_cache.is_cached(video_dataset_root)


def test_install_wraps_the_reader_only_when_the_variable_is_set(video_dataset_root, monkeypatch):
    from lerobot.datasets.dataset_reader import DatasetReader

    original = DatasetReader.get_item
    monkeypatch.setattr(DatasetReader, "get_item", original)  # restored after the test
    monkeypatch.delenv(frame_cache.ENV_VAR, raising=False)
    assert frame_cache.install() is False and DatasetReader.get_item is original
    monkeypatch.setenv(frame_cache.ENV_VAR, "1")
    assert frame_cache.install() is True and frame_cache.install() is True
    item = load(video_dataset_root, deltas=CAMERA_DELTAS, repo_id="local/onestep_video")[5]
    monkeypatch.setattr(DatasetReader, "get_item", original)
    assert_same_items(load(video_dataset_root, deltas=CAMERA_DELTAS, repo_id="local/onestep_video")[5], item)


@pytest.mark.parametrize("value", ["1", "0"])
def test_importing_the_plugin_installs_the_cache_as_lerobot_train_does(value):
    code = (
        "import lerobot_onestep\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "print(hasattr(DatasetReader.get_item, '_onestep_frames_underneath'))\n"
    )
    env = {**os.environ, frame_cache.ENV_VAR: value}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == str(value == "1")
