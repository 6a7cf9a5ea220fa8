"""The reach-wall-v3 expert that passes the wall by a random route, and its route label (sim.wall_expert)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_onestep.sim.metaworld_env import MetaWorldEnv
from lerobot_onestep.sim.wall_expert import (
    REACH_WALL_BOX,
    ROUTES,
    MultiRouteWallExpert,
    wall_box,
    wall_route_label,
)

TASK = "reach-wall-v3"
N_SEEDS = 30
MAX_STEPS = 200


@pytest.fixture(scope="module")
def env():
    env = MetaWorldEnv(TASK)
    yield env
    env.close()


def run_episode(env: MetaWorldEnv, expert: MultiRouteWallExpert, seed: int) -> tuple[np.ndarray, bool]:
    """Hand positions visited and Meta-World's own success flag."""
    env.reset(seed=seed)
    expert.reset(seed)
    hand = [env.raw_observation[:3]]
    for _ in range(MAX_STEPS):
        _, _, _, _, info = env.step(expert(env))
        hand.append(env.raw_observation[:3])
        if info["success"]:
            return np.array(hand), True
    return np.array(hand), False


def test_wall_geometry_is_read_from_the_model(env):
    env.reset(seed=0)
    assert wall_box(env._env) == REACH_WALL_BOX


@pytest.mark.parametrize("route", ROUTES)
def test_each_route_reaches_the_goal_by_that_route(env, route):
    expert = MultiRouteWallExpert(TASK, routes=(route,))
    episodes = [run_episode(env, expert, seed) for seed in range(N_SEEDS)]
    assert np.mean([success for _, success in episodes]) >= 0.9
    assert np.mean([wall_route_label(hand) == route for hand, _ in episodes]) >= 0.9


def test_routes_are_drawn_per_seed():
    expert = MultiRouteWallExpert(TASK)
    routes = []
    for seed in range(60):
        expert.reset(seed)
        routes.append(expert.route)
    assert all(routes.count(route) >= 10 for route in ROUTES)
    again = MultiRouteWallExpert(TASK)
    for seed in range(10):
        again.reset(seed)
        assert again.route == routes[seed]


def test_expert_is_deterministic_per_seed(env):
    first, _ = run_episode(env, MultiRouteWallExpert(TASK), 4)
    second, _ = run_episode(env, MultiRouteWallExpert(TASK), 4)
    np.testing.assert_array_equal(first, second)


def test_wall_route_label_of_hand_made_trajectories():
    y = np.linspace(0.6, 0.88, 30)
    line = np.ones_like(y)
    assert wall_route_label(np.stack([-0.1 * line, y, 0.09 * line], axis=1)) == "left"
    assert wall_route_label(np.stack([0.3 * line, y, 0.09 * line], axis=1)) == "right"
    assert wall_route_label(np.stack([0.1 * line, y, 0.22 * line], axis=1)) == "over"
    assert wall_route_label(np.stack([0.1 * line, y, 0.06 * line], axis=1)) == "blend"  # through the wall
    stalled = np.stack([0.1 * line, np.linspace(0.6, 0.7, 30), 0.09 * line], axis=1)
    assert wall_route_label(stalled) == "blend"  # never reached the wall
    switched = np.stack([np.where(y < 0.75, -0.1, 0.3), y, 0.09 * line], axis=1)
    assert wall_route_label(switched) == "blend"


@pytest.mark.parametrize(
    ("kwargs", "message"), [({"task": "push-wall-v3"}, "'push-wall-v3'"), ({"routes": ("under",)}, "'under'")]
)
def test_invalid_task_or_route_names_the_value(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MultiRouteWallExpert(**kwargs)


def test_wall_task_counts_each_of_its_three_routes_as_committed():
    from lerobot_onestep.sim.evaluate import multimodal_summary
    from lerobot_onestep.sim.tasks import get_task

    spec = get_task("reach-wall-v3-multiroute")
    assert spec.multimodal and set(spec.routes) == set(ROUTES) == {"left", "right", "over"}
    y = np.linspace(0.6, 0.88, 30)
    line = np.ones_like(y)
    episodes = []
    for x, z in [(-0.1, 0.09), (0.3, 0.09), (0.1, 0.22), (0.1, 0.06)]:  # left, right, over, through the wall
        states = np.stack([x * line, y, z * line, line], axis=1)  # hand xyz + gripper, as observation.state
        episodes.append({"states": states.tolist(), "length": len(states)})
    summary = multimodal_summary(spec, episodes, fps=80)
    assert summary["route_counts"] == {"blend": 1, "left": 1, "over": 1, "right": 1}
    assert summary["mode_commitment"] == 0.75
