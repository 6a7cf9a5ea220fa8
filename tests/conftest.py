"""Shared fixtures: small LeRobot datasets written locally (no Hub access) and policy configs."""

from __future__ import annotations

import ctypes.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402

STATE_DIM, ACTION_DIM, IMAGE_SHAPE = 4, 3, (3, 32, 32)
TINY_MODEL = {"n_layers": 2, "n_heads": 2, "dim_model": 32, "timestep_embed_dim": 16, "device": "cpu"}


def write_dataset(root: Path, *, n_episodes: int = 3, length: int = 24, with_image: bool = True, seed: int = 0):
    """A small dataset with a smooth state/action signal (and one camera stored as PNG images)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"s{i}" for i in range(STATE_DIM)]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"a{i}" for i in range(ACTION_DIM)]},
    }
    if with_image:
        features["observation.images.top"] = {
            "dtype": "image",
            "shape": (IMAGE_SHAPE[1], IMAGE_SHAPE[2], IMAGE_SHAPE[0]),
            "names": ["height", "width", "channels"],
        }
    ds = LeRobotDataset.create(
        repo_id="local/onestep_test", fps=10, features=features, root=root, use_videos=False
    )
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        phase = rng.uniform(0, 2 * np.pi)
        for k in range(length):
            s = np.sin(phase + 0.3 * k + np.arange(STATE_DIM)).astype(np.float32)
            frame = {"observation.state": s, "action": s[:ACTION_DIM] * 0.5, "task": "reach"}
            if with_image:
                img = np.zeros((IMAGE_SHAPE[1], IMAGE_SHAPE[2], 3), dtype=np.uint8)
                img[..., 0] = int(127 + 120 * s[0])
                img[k % IMAGE_SHAPE[1], :, 1] = 255
                frame["observation.images.top"] = img
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="session")
def image_dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "image_ds")


@pytest.fixture
def features():
    return {
        "input_features": {
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.images.top": PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    }


@pytest.fixture
def state_features():
    return {
        "input_features": {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    }


def save_tiny_checkpoint(folder: Path, input_features: dict[str, PolicyFeature] | None = None, seed: int = 0) -> Path:
    """A `pretrained_model` folder as lerobot-train writes it (config, weights, both processors) for a tiny
    policy with `observation.state` (4,) and one 32x32 camera unless `input_features` says otherwise."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_onestep import OneStepFlowConfig
    from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

    input_features = input_features or {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        "observation.images.top": PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
    }
    output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    torch.manual_seed(seed)
    config = OneStepFlowConfig(input_features=input_features, output_features=output_features, **TINY_MODEL)
    stats = {"action": {"min": -torch.ones(ACTION_DIM), "max": torch.ones(ACTION_DIM)}}
    for key, ft in input_features.items():
        if ft.type is FeatureType.VISUAL:
            stats[key] = {"mean": torch.full((ft.shape[0], 1, 1), 0.5), "std": torch.full((ft.shape[0], 1, 1), 0.25)}
        else:
            stats[key] = {"min": -torch.ones(ft.shape), "max": torch.ones(ft.shape)}
    OneStepFlowPolicy(config).save_pretrained(folder)
    for processor in make_pre_post_processors(config, dataset_stats=stats):
        processor.save_pretrained(folder)
    return folder


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("checkpoint") / "pretrained_model")


def make_batch(batch_size: int = 8, n_obs: int = 2, horizon: int = 16, with_image: bool = True, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.state": torch.randn(batch_size, n_obs, STATE_DIM, generator=g),
        "action": torch.randn(batch_size, horizon, ACTION_DIM, generator=g),
        "action_is_pad": torch.zeros(batch_size, horizon, dtype=torch.bool),
    }
    if with_image:
        batch["observation.images.top"] = torch.rand(batch_size, n_obs, *IMAGE_SHAPE, generator=g)
    return batch


def require_offscreen_gl() -> None:
    """Skip the calling test, naming the system library, where MuJoCo's offscreen backend has none to load.

    The envs render through `MUJOCO_GL` (egl unless set; osmesa is the software fallback), whose shared
    library pip cannot install. Only that library's absence skips: once it is found, any error while
    rendering is the code's and fails the test.
    """
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    library = {"egl": "EGL", "osmesa": "OSMesa"}.get(backend)
    if library is not None and ctypes.util.find_library(library) is None:
        pytest.skip(f"lib{library} is not installed, so MuJoCo (MUJOCO_GL={backend}) cannot render offscreen")


def lerobot_cli(name: str) -> str:
    """Path of a LeRobot console script installed next to this interpreter."""
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if not found:
        pytest.fail(f"console script {name!r} is not installed next to {sys.executable}")
    return found


def run_cli(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "TOKENIZERS_PARALLELISM": "false"}
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        pytest.fail(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}")
    return proc
