"""The bimodal 2-D point mass: env, EnvConfig, scripted expert and trajectory metrics (sim.pointmass_*)."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from lerobot.envs import make_env, preprocess_observation
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env_config
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from lerobot_onestep.sim import pointmass_config
from lerobot_onestep.sim import pointmass_env as pm
from lerobot_onestep.sim.pointmass_config import OneStepPointMassEnvConfig
from lerobot_onestep.sim.pointmass_env import (
    GOAL,
    OBSTACLE_RADIUS,
    START,
    PointMassEnv,
    PointMassExpert,
    jerk,
    mode_commitment,
    route_label,
    route_share_chance,
    route_share_distance,
)

N_EXPERT_SEEDS = 100


def rollout(env: PointMassEnv, policy, seed: int) -> tuple[np.ndarray, dict, bool, list[np.ndarray]]:
    """Positions visited (start included), the last info, whether it terminated, and the actions."""
    env.reset(seed=seed)
    path, actions = [env.position], []
    for _ in range(env._max_episode_steps):
        action = policy(env)
        actions.append(action)
        _, _, terminated, truncated, info = env.step(action)
        path.append(env.position)
        if terminated or truncated:
            break
    return np.array(path), info, terminated, actions


@pytest.fixture(scope="module")
def expert_rollouts():
    env, expert = PointMassEnv(), PointMassExpert()
    results = []
    for seed in range(N_EXPERT_SEEDS):
        expert.reset(seed)
        path, info, terminated, _ = rollout(env, expert, seed)
        results.append((expert.route, path, info, terminated))
    return results


# ========= env and EnvConfig =========


def test_env_config_is_registered_and_make_env_builds_it():
    assert EnvConfig.get_choice_class("onestep_pointmass") is OneStepPointMassEnvConfig
    assert gym.registry[pointmass_config.GYM_ID].entry_point == "lerobot_onestep.sim.pointmass_env:PointMassEnv"
    cfg = make_env_config("onestep_pointmass", episode_length=30)
    assert cfg.task == "bimodal" and cfg.fps == pm.CONTROL_FPS and cfg.obs_type == "state"
    assert cfg.features["action"].shape == (2,) and cfg.features["environment_state"].shape == (pm.ENV_STATE_DIM,)

    vec_env = make_env(cfg, n_envs=2)["onestep_pointmass"][0]
    try:
        observation, info = vec_env.reset(seed=[3, 4])
        batch = preprocess_observation(observation)
        assert batch[OBS_STATE].shape == (2, pm.AGENT_POS_DIM)
        assert batch[OBS_ENV_STATE].shape == (2, pm.ENV_STATE_DIM)
        assert not info["is_success"].any()
        assert vec_env.call("_max_episode_steps") == (30, 30)
        assert vec_env.call("task") == ("bimodal", "bimodal")
        observation, _, _, _, info = vec_env.step(np.zeros((2, 2), dtype=np.float32))
        assert preprocess_observation(observation)[OBS_STATE].dtype.is_floating_point
        assert "is_success" in info
    finally:
        vec_env.close()


def test_config_module_does_not_import_the_env():
    code = (
        "import sys, lerobot_onestep.sim.pointmass_config; "
        "assert 'lerobot_onestep.sim.pointmass_env' not in sys.modules, 'env module imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=120)


def test_constants_are_defined_once_in_the_config_module():
    for name in ("ACTION_DIM", "AGENT_POS_DIM", "ENV_STATE_DIM", "MAX_EPISODE_LENGTH", "CONTROL_FPS", "ROBOT_TYPE"):
        assert getattr(pm, name) is getattr(pointmass_config, name)
    assert len(pm.STATE_NAMES) == pm.AGENT_POS_DIM
    assert len(pm.ENV_STATE_NAMES) == pm.ENV_STATE_DIM
    assert len(pm.ACTION_NAMES) == pm.ACTION_DIM
    assert pm.ROBOT_TYPE == "point_mass"


@pytest.mark.parametrize(
    ("kwargs", "message"), [({"obs_type": "pixels_state"}, "'pixels_state'"), ({"task": "unimodal"}, "'unimodal'")]
)
def test_invalid_obs_type_or_task_names_the_value(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PointMassEnv(**kwargs)
    with pytest.raises(ValueError, match=message):
        OneStepPointMassEnvConfig(**kwargs)


def test_reset_is_deterministic_per_seed_and_starts_near_start():
    env = PointMassEnv()
    first, info = env.reset(seed=5)
    again, _ = env.reset(seed=5)
    other, _ = env.reset(seed=6)
    np.testing.assert_array_equal(first["agent_pos"], again["agent_pos"])
    assert not np.array_equal(first["agent_pos"], other["agent_pos"])
    assert np.abs(first["agent_pos"] - START).max() <= 0.02 + 1e-6
    assert info["is_success"] is False
    assert env.observation_space.contains(first)
    assert first["agent_pos"].dtype == np.float32 and first["environment_state"].dtype == np.float32

    expert_a, expert_b = PointMassExpert(), PointMassExpert()
    expert_a.reset(11)
    expert_b.reset(11)
    path_a, _, _, actions_a = rollout(env, expert_a, 11)
    path_b, _, _, actions_b = rollout(PointMassEnv(), expert_b, 11)
    np.testing.assert_array_equal(path_a, path_b)
    np.testing.assert_array_equal(np.stack(actions_a), np.stack(actions_b))


def test_touching_the_obstacle_ends_the_episode_without_success():
    env = PointMassEnv()
    path, info, terminated, _ = rollout(env, lambda env: np.array([0.0, 1.0], dtype=np.float32), seed=0)
    assert terminated and info["collision"] and info["is_success"] is False
    # The point stops where its motion met the obstacle, at about y = -OBSTACLE_RADIUS.
    np.testing.assert_allclose(np.linalg.norm(path[-1]), OBSTACLE_RADIUS, atol=1e-9)
    assert len(path) < 30
    assert route_label(path) == "blend"


def test_episode_truncates_at_episode_length_without_success():
    env = PointMassEnv(episode_length=5)
    env.reset(seed=0)
    for step in range(5):
        observation, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated and not info["is_success"] and reward == 0.0
    assert truncated and step == 4
    np.testing.assert_array_equal(observation["environment_state"][:2], 0.0)


def test_render_draws_obstacle_goal_and_point():
    env = PointMassEnv(render_size=64)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    center = frame[32, 32]
    goal_row = int((1.5 - GOAL[1]) / 3.0 * 64)
    assert tuple(center) == (110, 110, 110)  # obstacle
    assert frame[goal_row, 32, 1] > frame[goal_row, 32, 0]  # goal is green
    start_row = int((1.5 - START[1]) / 3.0 * 64)
    assert frame[start_row, 32, 0] > 200 and frame[start_row, 32, 1] < 100  # the point is red


# ========= scripted expert =========


def test_expert_succeeds_and_follows_its_route(expert_rollouts):
    successes = [info["is_success"] and terminated for _, _, info, terminated in expert_rollouts]
    assert np.mean(successes) >= 0.98
    for route, path, _, _ in expert_rollouts:
        assert route_label(path) == route
        assert np.linalg.norm(path - pm.OBSTACLE_CENTER, axis=1).min() > OBSTACLE_RADIUS
    assert max(len(path) for _, path, _, _ in expert_rollouts) <= 61  # 60 steps at most


def test_expert_routes_split_about_evenly_over_seeds(expert_rollouts):
    routes = [route for route, _, _, _ in expert_rollouts]
    assert set(routes) == {"left", "right"}
    assert 0.35 <= routes.count("left") / len(routes) <= 0.65


def test_expert_refuses_to_act_before_reset():
    with pytest.raises(RuntimeError, match="reset"):
        PointMassExpert()(PointMassEnv())


# ========= metrics =========


def test_route_label_of_hand_made_trajectories():
    y = np.linspace(-1.0, 1.0, 41)
    arc = 0.6 * np.cos(np.linspace(-np.pi / 2, np.pi / 2, 41))  # 0 at both ends, 0.6 at y = 0
    assert route_label(np.stack([-arc, y], axis=1)) == "left"
    assert route_label(np.stack([arc, y], axis=1)) == "right"
    assert route_label(np.stack([np.zeros_like(y), y], axis=1)) == "blend"  # straight through
    assert route_label(np.stack([np.zeros(10), np.linspace(-1.0, -0.5, 10)], axis=1)) == "blend"  # stalled below
    zigzag = np.stack([np.where(y < 0, -arc, arc), y], axis=1)  # left then right at the obstacle
    assert route_label(zigzag) == "blend"


def test_mode_commitment_is_the_fraction_on_one_of_the_routes():
    assert mode_commitment(["left", "right", "blend", "left"]) == 0.75
    assert mode_commitment(["blend"]) == 0.0
    # The wall task's third route counts once the task's routes are given.
    assert mode_commitment(["left", "over", "blend", "over"]) == 0.25
    assert mode_commitment(["left", "over", "blend", "over"], ("left", "right", "over")) == 0.75
    with pytest.raises(ValueError):
        mode_commitment([])


def test_route_share_distance_separates_sampling_the_demos_routes_from_choosing_one():
    demos = {"left": 43, "right": 57}
    # Always the right route (a chooser): the demonstrations' left share is missing.
    assert route_share_distance({"right": 100}, demos) == pytest.approx(0.43)
    # The demonstrations' mix, blends left out (commitment counts them).
    assert route_share_distance({"left": 43, "right": 57, "blend": 20}, demos) == pytest.approx(0.0)
    assert route_share_distance({"left": 25, "right": 38, "blend": 37}, demos) == pytest.approx(0.5 * (
        abs(25 / 63 - 0.43) + abs(38 / 63 - 0.57)))
    # The wall task's three routes; a route the demos never took counts fully.
    wall = ("left", "right", "over")
    assert route_share_distance({"over": 50}, {"left": 16, "right": 18, "over": 26}, wall) == pytest.approx(34 / 60)
    assert route_share_distance({"left": 1, "right": 1}, {"left": 2}, wall) == pytest.approx(0.5)
    assert route_share_distance({"blend": 5}, demos) is None  # nothing committed
    with pytest.raises(ValueError, match="reference counts"):
        route_share_distance({"left": 1}, {"blend": 3})
    with pytest.raises(ValueError, match=">= 0"):
        route_share_distance({"left": -1}, demos)


def test_route_share_chance_is_the_exact_distance_distribution_of_sampling_the_demos_mix():
    # Two even routes, two rollouts: 1/4 both left (d = 1/2), 1/2 one each (d = 0), 1/4 both right.
    even = {"left": 1, "right": 1}
    assert route_share_chance(even, 2) == pytest.approx((0.25, 0.5))
    assert route_share_chance(even, 2, quantile=0.5) == pytest.approx((0.25, 0.0))
    assert route_share_chance(even, 1) == pytest.approx((0.5, 0.5))  # one rollout is always on one route
    # A route the demonstrations never took is never sampled: one route left, d is always 0.
    assert route_share_chance({"left": 4}, 7) == pytest.approx((0.0, 0.0))
    # The wall task's mix against a Monte Carlo estimate of the same multinomial (50 and 41 rollouts).
    wall, routes = {"left": 16, "over": 26, "right": 18}, ("left", "over", "right")
    p = np.array([16, 26, 18]) / 60
    rng = np.random.default_rng(0)
    for n in (50, 41):
        draws = 0.5 * np.abs(rng.multinomial(n, p, size=100_000) / n - p).sum(axis=1)
        mean, high = route_share_chance(wall, n, routes)
        assert mean == pytest.approx(draws.mean(), abs=0.002)
        assert high == pytest.approx(np.quantile(draws, 0.95), abs=0.01)
        assert 0.07 < mean < 0.1 and 0.14 < high < 0.18  # what a perfect sampler scores on 50 episodes
    # More rollouts, less chance distance.
    assert route_share_chance(wall, 150, routes)[1] < route_share_chance(wall, 50, routes)[1]
    for bad, match in (({"n": 0}, "n >= 1"), ({"n": 2.5}, "n >= 1"), ({"n": True}, "n >= 1"),
                       ({"n": 5, "quantile": 0.0}, "quantile"), ({"n": 5, "quantile": 1.5}, "quantile")):
        with pytest.raises(ValueError, match=match):
            route_share_chance(even, bad.pop("n"), **bad)
    with pytest.raises(ValueError, match="reference counts"):
        route_share_chance({"blend": 3}, 5)
    with pytest.raises(ValueError, match="limit"):
        route_share_chance(dict.fromkeys("abcdef", 1), 200, tuple("abcdef"))


def test_jerk_of_a_cubic_and_a_straight_line():
    dt = 0.1
    t = np.arange(12) * dt
    # x = 2 t^3 has constant third derivative 12, y = -t^3 has -6: mean squared jerk 144 + 36.
    assert jerk(np.stack([2 * t**3, -(t**3)], axis=1), dt) == pytest.approx(180.0, rel=1e-6)
    assert jerk(np.stack([3 * t, 1 - t], axis=1), dt) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        jerk(np.zeros((3, 2)), dt)
