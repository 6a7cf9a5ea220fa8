"""End to end through LeRobot's own `lerobot-rollout` CLI on a simulated SO-101 follower.

A tiny onestep_flow checkpoint is trained with `lerobot-train` on a dataset laid out as `lerobot-record`
writes SO-101 data (six joint `.pos` values, one camera `front`), then deployed with
`lerobot-rollout --strategy.type=base` on `so101_follower_sim` (tests/so101_sim.py): LeRobot's real
SO101Follower over a fake motor bus that logs every goal position it is sent.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import lerobot_cli, run_cli
from so101_sim import GOAL_LOG_ENV, REST_POSE, STOP_AFTER_ENV

pytestmark = pytest.mark.slow

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
CAMERA = "front"
IMAGE_HW = (48, 64)
N_TICKS = 12  # more than n_action_steps (8), so the policy predicts a second chunk mid-run
TESTS_DIR = Path(__file__).parent


def write_so101_dataset(root: Path, *, n_episodes: int = 2, length: int = 24, seed: int = 0) -> Path:
    """Joint trajectories around the simulator's rest pose, with the feature names lerobot-record uses."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    joint_names = [f"{joint}.pos" for joint in JOINTS]
    features = {
        "observation.state": {"dtype": "float32", "shape": (len(JOINTS),), "names": joint_names},
        "action": {"dtype": "float32", "shape": (len(JOINTS),), "names": joint_names},
        f"observation.images.{CAMERA}": {
            "dtype": "image",
            "shape": (*IMAGE_HW, 3),
            "names": ["height", "width", "channels"],
        },
    }
    ds = LeRobotDataset.create(repo_id="local/so101", fps=30, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    rest = np.array([REST_POSE[joint] for joint in JOINTS], dtype=np.float32)
    for _ in range(n_episodes):
        phase = rng.uniform(0, 2 * np.pi)
        for k in range(length + 1):
            target = rest + 10 * np.sin(phase + 0.2 * (k + 1) + np.arange(len(JOINTS))).astype(np.float32)
            state = rest + 10 * np.sin(phase + 0.2 * k + np.arange(len(JOINTS))).astype(np.float32)
            image = np.full((*IMAGE_HW, 3), 64, dtype=np.uint8)
            image[k % IMAGE_HW[0]] = 255
            ds.add_frame(
                {"observation.state": state, "action": target, f"observation.images.{CAMERA}": image, "task": "reach"}
            )
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A 2-step onestep_flow checkpoint trained on the SO-101 dataset, with the camera as an input."""
    work = tmp_path_factory.mktemp("so101")
    data = write_so101_dataset(work / "data")
    out = work / "train"
    run_cli(
        [
            lerobot_cli("lerobot-train"),
            "--policy.type=onestep_flow",
            "--dataset.repo_id=local/so101",
            f"--dataset.root={data}",
            f"--output_dir={out}",
            "--steps=2",
            "--save_freq=2",
            "--batch_size=8",
            "--num_workers=0",
            "--policy.device=cpu",
            "--policy.n_layers=2",
            "--policy.n_heads=2",
            "--policy.dim_model=32",
            "--wandb.enable=false",
        ],
        cwd=work,
    )
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    inputs = json.loads((ckpt / "config.json").read_text())["input_features"]
    assert f"observation.images.{CAMERA}" in inputs, inputs
    return ckpt


def rollout_args(ckpt: Path, calibration_dir: Path, *, with_camera: bool) -> list[str]:
    """The `lerobot-rollout` command a user runs on the follower, with the simulated robot type."""
    args = [
        lerobot_cli("lerobot-rollout"),
        "--strategy.type=base",
        f"--policy.path={ckpt}",
        "--robot.type=so101_follower_sim",
        "--robot.discover_packages_path=so101_sim",
        "--robot.port=sim",
        "--robot.id=sim_follower",
        f"--robot.calibration_dir={calibration_dir}",
        "--task=reach",
        "--fps=30",
        "--duration=60",  # a safety net only: the simulated bus stops the run after N_TICKS goals
        # Teardown would otherwise replay ~3 s of goals back to the start pose into the log.
        "--return_to_initial_position=false",
    ]
    if with_camera:
        height, width = IMAGE_HW
        args.append(
            f"--robot.cameras={{ {CAMERA}: {{type: opencv, index_or_path: 0, width: {width}, height: {height}, fps: 30}}}}"
        )
    return args


def sim_env(goal_log: Path, stop_after: int | None) -> dict[str, str]:
    """Environment of the rollout subprocess: the simulator importable, its goal log and stop count."""
    env = {
        "PYTHONPATH": os.pathsep.join(filter(None, [str(TESTS_DIR), os.environ.get("PYTHONPATH")])),
        GOAL_LOG_ENV: str(goal_log),
    }
    if stop_after is not None:
        env[STOP_AFTER_ENV] = str(stop_after)
    return env


def read_goals(goal_log: Path) -> list[list[list]]:
    if not goal_log.exists():
        return []
    return [json.loads(line) for line in goal_log.read_text().splitlines()]


def test_rollout_sends_finite_goals_in_joint_order(checkpoint, tmp_path, monkeypatch):
    goal_log = tmp_path / "goals.jsonl"
    for key, value in sim_env(goal_log, stop_after=N_TICKS).items():
        monkeypatch.setenv(key, value)

    run_cli(rollout_args(checkpoint, tmp_path / "calibration", with_camera=True), cwd=tmp_path, timeout=300)

    goals = read_goals(goal_log)
    assert len(goals) == N_TICKS
    for tick, goal in enumerate(goals):
        assert [name for name, _ in goal] == list(JOINTS), f"tick {tick}: joint order {goal}"
        assert all(math.isfinite(value) for _, value in goal), f"tick {tick}: non-finite goal {goal}"


def test_rollout_without_the_trained_camera_fails_before_any_goal(checkpoint, tmp_path):
    goal_log = tmp_path / "goals.jsonl"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **sim_env(goal_log, stop_after=None)}

    proc = subprocess.run(
        rollout_args(checkpoint, tmp_path / "calibration", with_camera=False),
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )

    log = proc.stdout + proc.stderr
    assert proc.returncode != 0, f"lerobot-rollout ran without the camera the policy was trained on:\n{log[-4000:]}"
    assert "missing input feature 'observation.images.front'" in log, log[-4000:]
    assert read_goals(goal_log) == []
