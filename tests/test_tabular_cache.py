"""The tabular cache serves exactly LeRobot's items, and only when asked to."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from conftest import write_dataset

from lerobot_onestep import tabular_cache


@pytest.fixture(scope="module")
def state_dataset_root(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("tabular") / "state_ds", n_episodes=4, length=20, with_image=False)


def load(root, episodes=None, with_deltas=True):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # Past and future deltas, so the padding at both episode edges is exercised.
    deltas = {"observation.state": [-0.2, -0.1, 0.0], "action": [k / 10 for k in range(16)]} if with_deltas else None
    return LeRobotDataset(repo_id="local/onestep_test", root=root, episodes=episodes, delta_timestamps=deltas)


def assert_same_items(reference: dict, cached: dict) -> None:
    assert reference.keys() == cached.keys()
    for key, value in reference.items():
        if isinstance(value, torch.Tensor):
            assert cached[key].dtype == value.dtype and cached[key].shape == value.shape, key
            assert torch.equal(cached[key], value), key
        else:
            assert cached[key] == value, key


@pytest.mark.parametrize(("episodes", "with_deltas"), [(None, True), ([0, 2, 3], True), (None, False)])
def test_cached_items_equal_lerobots_for_every_frame(state_dataset_root, episodes, with_deltas):
    dataset = load(state_dataset_root, episodes, with_deltas)
    reader = dataset._ensure_reader()
    assert tabular_cache.cacheable(reader)
    for idx in range(len(dataset)):
        assert_same_items(dataset[idx], tabular_cache.cached_get_item(reader, idx))
    if with_deltas:
        first = tabular_cache.cached_get_item(reader, 0)
        assert first["observation.state_is_pad"].tolist() == [True, True, False]


def test_datasets_with_cameras_are_not_cached(image_dataset):
    reader = load(image_dataset)._ensure_reader()
    assert not tabular_cache.cacheable(reader)


def test_install_patches_only_when_the_variable_is_set(state_dataset_root, monkeypatch):
    from lerobot.datasets.dataset_reader import DatasetReader

    original = DatasetReader.get_item
    monkeypatch.delenv(tabular_cache.ENV_VAR, raising=False)
    assert tabular_cache.install() is False and DatasetReader.get_item is original
    monkeypatch.setenv(tabular_cache.ENV_VAR, "1")
    monkeypatch.setattr(DatasetReader, "get_item", original)  # restored after the test
    assert tabular_cache.install() is True
    patched = DatasetReader.get_item
    assert patched is not original and tabular_cache.install() is True and DatasetReader.get_item is patched
    dataset = load(state_dataset_root)
    item = dataset[5]
    assert "_onestep_tabular" in dataset._ensure_reader().__dict__
    monkeypatch.setattr(DatasetReader, "get_item", original)
    assert_same_items(load(state_dataset_root)[5], item)


@pytest.mark.parametrize("value", ["1", "0"])
def test_importing_the_plugin_installs_the_cache_as_lerobot_train_does(value):
    code = (
        "import lerobot_onestep\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "print(hasattr(DatasetReader.get_item, '_onestep_original'))\n"
    )
    env = {**os.environ, tabular_cache.ENV_VAR: value}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == str(value == "1")


def test_is_tabular_reads_the_dataset_features(state_dataset_root, image_dataset, tmp_path):
    assert tabular_cache.is_tabular(state_dataset_root)
    assert not tabular_cache.is_tabular(image_dataset)
    assert not tabular_cache.is_tabular(tmp_path / "missing")


@pytest.mark.parametrize(
    ("dataset", "frame_cache_var", "workers"), [("state", None, 0), ("image", None, 0), ("image", "0", 1)]
)
def test_bench_training_runs_use_the_caches_in_process(
    dataset, frame_cache_var, workers, state_dataset_root, image_dataset, monkeypatch, tmp_path
):
    from lerobot_onestep import frame_cache
    from lerobot_onestep.sim import train

    seen = {}

    class Stop(Exception):
        pass

    def fake_popen(command, env, **kwargs):
        seen.update(command=command, env=env)
        raise Stop

    monkeypatch.delenv(tabular_cache.ENV_VAR, raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    if frame_cache_var is None:
        monkeypatch.delenv(frame_cache.ENV_VAR, raising=False)
    else:
        monkeypatch.setenv(frame_cache.ENV_VAR, frame_cache_var)
    monkeypatch.setattr(train.subprocess, "Popen", fake_popen)
    root = state_dataset_root if dataset == "state" else image_dataset
    with pytest.raises(Stop):
        train.train_policy(root, tmp_path / "run", ["--policy.type=onestep_flow"], steps=10, batch_size=2)
    assert seen["env"][tabular_cache.ENV_VAR] == "1"
    assert seen["env"][frame_cache.ENV_VAR] == (frame_cache_var or "1")
    assert f"--num_workers={workers}" in seen["command"]
    assert seen["env"]["OMP_NUM_THREADS"] == str(max(1, (os.cpu_count() or 2) - workers))
