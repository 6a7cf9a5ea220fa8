"""Meta-World env for LeRobot, scripted demonstrations and closed-loop evaluation (lerobot_onestep.sim)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from lerobot.configs.types import FeatureType
from lerobot.envs import make_env, preprocess_observation
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env_config
from lerobot.envs.utils import env_to_policy_features
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from conftest import require_offscreen_gl
from lerobot_onestep.sim import OneStepMetaworldEnvConfig
from lerobot_onestep.sim.demos import generate_demos, read_demo_info
from lerobot_onestep.sim.evaluate import (
    ChunkLatency,
    check_disjoint_seeds,
    evaluate_loaded_policy,
    evaluate_policy,
    wilson_interval,
)
from lerobot_onestep.sim.metaworld_env import MetaWorldEnv, ScriptedExpert, join_observation, split_observation

TASK = "reach-v3"
# The reach expert needs 36 to 52 steps on seeds 0-9, so a 45-step limit makes some seeds fail.
DEMO_MAX_STEPS = 45


class ExpertPolicy(nn.Module):
    """Meta-World's scripted expert behind LeRobot's policy interface (one action per chunk)."""

    def __init__(self, task: str):
        super().__init__()
        self.expert = ScriptedExpert(task)

    def reset(self):
        pass

    def predict_action_chunk(self, batch):
        actions = [
            self.expert(join_observation(s, e))
            for s, e in zip(batch[OBS_STATE].numpy(), batch[OBS_ENV_STATE].numpy(), strict=True)
        ]
        return torch.from_numpy(np.stack(actions))[:, None]

    def select_action(self, batch):
        return self.predict_action_chunk(batch)[:, 0]


class StillPolicy(ExpertPolicy):
    """Never moves, so never reaches the goal."""

    def predict_action_chunk(self, batch):
        return torch.zeros(batch[OBS_STATE].shape[0], 1, 4)


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos") / "reach"
    return generate_demos(TASK, 3, root, seed_start=0, max_steps=DEMO_MAX_STEPS, progress=False)


# ========= env and EnvConfig =========


def test_env_config_is_registered_and_make_env_builds_it():
    assert EnvConfig.get_choice_class("onestep_metaworld") is OneStepMetaworldEnvConfig
    cfg = make_env_config("onestep_metaworld", task=TASK, episode_length=20)
    assert env_to_policy_features(cfg) == {
        ACTION: cfg.features[ACTION],
        OBS_STATE: cfg.features["agent_pos"],
        OBS_ENV_STATE: cfg.features["environment_state"],
    }
    assert cfg.features["environment_state"].type is FeatureType.ENV

    envs = make_env(cfg, n_envs=1, use_async_envs=False)
    vec_env = envs["onestep_metaworld"][0]
    try:
        observation, _ = vec_env.reset(seed=[3])
        batch = preprocess_observation(observation)
        assert batch[OBS_STATE].shape == (1, 4) and batch[OBS_ENV_STATE].shape == (1, 17)
        assert vec_env.call("_max_episode_steps")[0] == 20
        assert vec_env.call("task")[0] == TASK
    finally:
        vec_env.close()


def test_seed_fixes_the_initial_configuration_and_the_goal_is_observed():
    env = MetaWorldEnv(TASK)
    try:
        first, _ = env.reset(seed=7)
        again, _ = env.reset(seed=7)
        other, _ = env.reset(seed=8)
        np.testing.assert_array_equal(first["environment_state"], again["environment_state"])
        assert not np.allclose(first["environment_state"][-3:], other["environment_state"][-3:])
        assert np.abs(other["environment_state"][-3:]).sum() > 0  # MT1 goals are observable
        agent_pos, env_state = split_observation(env.raw_observation)
        np.testing.assert_array_equal(agent_pos, other["agent_pos"])
        np.testing.assert_allclose(join_observation(agent_pos, env_state)[36:], env.raw_observation[36:], rtol=1e-6)
    finally:
        env.close()


def test_episode_terminates_on_success_and_truncates_at_episode_length():
    env = MetaWorldEnv(TASK, episode_length=10)
    try:
        env.reset(seed=0)
        for step in range(10):
            _, _, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
            assert not terminated and not info["is_success"]
        assert truncated and step == 9
    finally:
        env.close()

    env, expert = MetaWorldEnv(TASK), ScriptedExpert(TASK)
    try:
        env.reset(seed=0)
        for _ in range(200):
            _, _, terminated, truncated, info = env.step(expert(env.raw_observation))
            if terminated:
                break
        assert terminated and info["is_success"] and not truncated
    finally:
        env.close()


def test_pixels_state_adds_small_camera_images():
    cfg = OneStepMetaworldEnvConfig(task=TASK, obs_type="pixels_state", image_size=32)
    assert env_to_policy_features(cfg)["observation.images.corner2"].shape == (3, 32, 32)
    require_offscreen_gl()
    env = MetaWorldEnv(TASK, obs_type="pixels_state", image_size=32)
    try:
        observation, _ = env.reset(seed=0)
    finally:
        env.close()
    image = observation["pixels"]["corner2"]
    assert image.shape == (32, 32, 3) and image.dtype == np.uint8 and image.std() > 0


@pytest.mark.parametrize(
    ("field", "value"), [("obs_type", "pixels"), ("episode_length", 501), ("task", "push-v2"), ("camera_name", " ,")]
)
def test_invalid_env_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        OneStepMetaworldEnvConfig(**{field: value})


# ========= demonstrations =========


def test_demos_hold_only_successful_episodes_and_record_their_seeds(demo_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = read_demo_info(demo_root)
    assert len(info["seeds"]) == 3 and info["failed_seeds"], "a 45-step limit should make some seeds fail"
    assert not set(info["seeds"]) & set(info["failed_seeds"])
    assert sorted(info["seeds"] + info["failed_seeds"]) == list(range(max(info["seeds"]) + 1))

    dataset = LeRobotDataset("local/metaworld_reach-v3", root=demo_root)
    assert dataset.num_episodes == 3 and dataset.fps == 80
    assert {OBS_STATE, OBS_ENV_STATE, ACTION} <= set(dataset.features)
    actions = torch.stack([dataset[i][ACTION] for i in range(dataset.num_frames)])
    assert actions.abs().max() <= 1.0

    # Replaying each episode's recorded actions from its recorded seed reaches the goal.
    env = MetaWorldEnv(TASK, episode_length=DEMO_MAX_STEPS)
    try:
        for episode, seed in enumerate(info["seeds"]):
            env.reset(seed=seed)
            frames = [i for i in range(dataset.num_frames) if int(dataset[i]["episode_index"]) == episode]
            successes = [env.step(dataset[i][ACTION].numpy())[4]["is_success"] for i in frames]
            assert any(successes)
            assert len(frames) == info["episode_lengths"][episode]
    finally:
        env.close()


def test_demos_refuse_an_existing_dataset(demo_root):
    with pytest.raises(FileExistsError, match="overwrite"):
        generate_demos(TASK, 1, demo_root, progress=False)


# ========= evaluation =========


def test_wilson_interval_matches_hand_computed_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27754), abs=1e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.72246, 1.0), abs=1e-5)
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.23659, abs=1e-5) and high == pytest.approx(0.76341, abs=1e-5)
    # Fifty episodes: half, all and none succeed.
    assert wilson_interval(25, 50) == pytest.approx((0.36644, 0.63356), abs=1e-5)
    assert wilson_interval(50, 50) == pytest.approx((0.92865, 1.0), abs=1e-5)
    assert wilson_interval(0, 50) == pytest.approx((0.0, 0.07135), abs=1e-5)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    # All or none: the bound at that end is exact, so an error bar is never negative (100/100 gave
    # 0.9999999999999999 before, and matplotlib refused the plot).
    for n in (7, 50, 100, 300):
        assert wilson_interval(n, n)[1] == 1.0 and wilson_interval(0, n)[0] == 0.0


def test_policy_that_never_succeeds_scores_zero():
    cfg = OneStepMetaworldEnvConfig(task=TASK, episode_length=15)
    result = evaluate_loaded_policy(StillPolicy(TASK), cfg, [1000, 1001, 1002], progress=False)
    assert result["successes"] == 0 and result["success_rate"] == 0.0
    assert result["success_ci95"][0] == 0.0 and result["success_ci95"][1] < 1.0
    assert result["mean_episode_length"] == 15
    assert result["n_chunks"] == 3 * 15  # one chunk per step for this policy, all timed
    assert [e["seed"] for e in result["per_episode"]] == [1000, 1001, 1002]


def test_scripted_expert_as_a_policy_scores_one():
    cfg = OneStepMetaworldEnvConfig(task=TASK, episode_length=150)
    result = evaluate_loaded_policy(ExpertPolicy(TASK), cfg, range(1000, 1005), batch_size=2, progress=False)
    assert result["n_episodes"] == 5 and result["success_rate"] == 1.0
    assert result["mean_episode_length"] < 100
    assert result["success_ci95"][1] == 1.0 and result["success_ci95"][0] > 0.5
    assert math.isfinite(result["median_chunk_latency_ms"])


def test_chunk_latency_times_calls_and_restores_the_method():
    policy = StillPolicy(TASK)
    with ChunkLatency(policy) as latency:
        policy.select_action({OBS_STATE: torch.zeros(1, 4)})
        policy.select_action({OBS_STATE: torch.zeros(1, 4)})
    assert len(latency.ms) == 2
    assert "predict_action_chunk" not in vars(policy)


def test_evaluation_refuses_demo_seeds(demo_root, tmp_path):
    with pytest.raises(ValueError, match="demonstration seeds"):
        check_disjoint_seeds([5, 6, 7], [7, 8])
    # A checkpoint whose train_config.json names the demo dataset: its seeds are refused before loading.
    checkpoint = tmp_path / "pretrained_model"
    checkpoint.mkdir()
    (checkpoint / "train_config.json").write_text(json.dumps({"dataset": {"root": str(demo_root)}}))
    demo_seed = read_demo_info(demo_root)["seeds"][0]
    with pytest.raises(ValueError, match=rf"demonstration seeds \({demo_seed}, "):
        evaluate_policy(checkpoint, TASK, n_episodes=3, seed_start=demo_seed)
    with pytest.raises(ValueError, match="demonstration seeds"):
        evaluate_policy(checkpoint, TASK, n_episodes=2, seed_start=2000, exclude_seeds=[2001])


def test_pointcloud_observations_reach_the_dataset_and_the_lerobot_batch(tmp_path):
    from lerobot.envs.utils import preprocess_observation
    from lerobot_onestep.sim.pointcloud_camera import METAWORLD_WORKSPACE_HIGH, METAWORLD_WORKSPACE_LOW

    require_offscreen_gl()  # the cloud is back-projected from rendered depth images
    cfg = OneStepMetaworldEnvConfig(task=TASK, obs_type="pointcloud_state", num_points=64, point_cloud_image_size=48)
    assert cfg.features["point_cloud"].shape == (64, 3)
    assert cfg.features_map["point_cloud"] == "observation.point_cloud"
    env = MetaWorldEnv(TASK, **{k: v for k, v in cfg.gym_kwargs.items() if k != "task"})
    observation, _ = env.reset(seed=0)
    cloud = observation["point_cloud"]
    assert cloud.shape == (64, 3) and cloud.dtype == np.float32
    assert (cloud >= np.array(METAWORLD_WORKSPACE_LOW) - 1e-6).all()
    assert (cloud <= np.array(METAWORLD_WORKSPACE_HIGH) + 1e-6).all()
    batch = preprocess_observation({k: v[None] for k, v in observation.items()})
    assert batch["observation.point_cloud"].shape == (1, 64, 3)
    env.close()

    root = generate_demos(
        TASK, 1, tmp_path / "pc", obs_type="pointcloud_state", max_steps=DEMO_MAX_STEPS, progress=False
    )
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frame = LeRobotDataset("local/pc", root=root)[0]
    assert frame["observation.point_cloud"].shape == (512, 3)
    assert read_demo_info(root)["num_points"] == 512

    # A smaller cloud (cheaper to load) goes through the same path, and its size is recorded.
    small = generate_demos(
        TASK, 1, tmp_path / "pc64", obs_type="pointcloud_state", num_points=64, max_steps=DEMO_MAX_STEPS, progress=False
    )
    assert LeRobotDataset("local/pc64", root=small)[0]["observation.point_cloud"].shape == (64, 3)
    assert read_demo_info(small)["num_points"] == 64
    with pytest.raises(ValueError, match="num_points=64 needs obs_type='pointcloud_state'"):
        generate_demos(TASK, 1, tmp_path / "state64", num_points=64, progress=False)


def test_benchmark_matches_the_policy_point_count_to_the_demos():
    from lerobot_onestep.sim.methods import observation_flags, resolve_method

    onestep, diffusion = resolve_method("onestep_flow", "bench"), resolve_method("diffusion_ddim10", "bench")
    assert observation_flags(onestep, "pointcloud_state", 256) == ("--policy.point_cloud_num_points=256",)
    assert observation_flags(onestep, "state", 256) == ()
    assert observation_flags(diffusion, "pointcloud_state", 256) == ()
    assert (onestep.policy_type, diffusion.policy_type) == ("onestep_flow", "diffusion")


def test_pointcloud_obs_type_is_metaworld_only_and_validated():
    with pytest.raises(ValueError, match="num_points=0"):
        OneStepMetaworldEnvConfig(task=TASK, obs_type="pointcloud_state", num_points=0)
    with pytest.raises(ValueError, match="obs_type='pointcloud_state'"):
        from lerobot_onestep.sim.pointmass_config import OneStepPointMassEnvConfig

        OneStepPointMassEnvConfig(obs_type="pointcloud_state")


class FixedRoutePolicy(nn.Module):
    """Drives the point mass around the obstacle on one side: waypoints beside it, then the goal."""

    def __init__(self, side: float):
        super().__init__()
        self.side = side

    def reset(self):
        pass

    def predict_action_chunk(self, batch):
        xy = batch[OBS_STATE].numpy()
        target = np.where(xy[:, 1:2] < 0.0, np.array([[0.6 * self.side, 0.0]]), np.array([[0.0, 1.0]]))
        direction = target - xy
        action = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-6)
        return torch.from_numpy(action.astype(np.float32))[:, None]

    def select_action(self, batch):
        return self.predict_action_chunk(batch)[:, 0]


def test_multimodal_evaluation_counts_routes_and_mode_commitment():
    from lerobot_onestep.sim.evaluate import multimodal_summary
    from lerobot_onestep.sim.pointmass_config import OneStepPointMassEnvConfig
    from lerobot_onestep.sim.tasks import get_task

    spec, cfg = get_task("pointmass-bimodal"), OneStepPointMassEnvConfig()
    per_episode = []
    for side in (-1.0, 1.0):
        result = evaluate_loaded_policy(
            FixedRoutePolicy(side), cfg, [1000, 1001], progress=False, return_trajectories=True
        )
        assert result["success_rate"] == 1.0
        per_episode += result["per_episode"]
    summary = multimodal_summary(spec, per_episode, cfg.fps)
    assert summary["route_counts"] == {"left": 2, "right": 2} and summary["mode_commitment"] == 1.0
    assert [e["route"] for e in per_episode] == ["left", "left", "right", "right"]
    assert all(len(e["states"]) == e["length"] for e in per_episode)
    assert all(abs(e["states"][-1][1]) > 0.5 for e in per_episode)  # near the goal, not back at the start
    assert summary["mean_jerk"] > 0
    assert "route_share_distance" not in summary  # no demonstrations' routes given
    # Against demonstrations that went left three times in four: the rollouts' even split is 0.25 off.
    summary = multimodal_summary(spec, per_episode, cfg.fps, demo_routes=["left", "left", "left", "right"])
    assert summary["demo_route_counts"] == {"left": 3, "right": 1}
    assert summary["route_share_distance"] == pytest.approx(0.25)
    # Straight at the obstacle: a blend of the two routes, and no success.
    straight = evaluate_loaded_policy(FixedRoutePolicy(0.0), cfg, [1000], progress=False, return_trajectories=True)
    summary = multimodal_summary(spec, straight["per_episode"], cfg.fps)
    assert summary["route_counts"] == {"blend": 1} and summary["mode_commitment"] == 0.0
    assert straight["success_rate"] == 0.0
