"""The benchmark's task names: which env config, env and expert each stands for."""

import pytest

from lerobot_onestep.sim.configs import OneStepMetaworldEnvConfig
from lerobot_onestep.sim.tasks import POINTMASS_TASK, SO101_TASK, get_task


def test_metaworld_names_map_to_the_metaworld_env_and_its_expert():
    task = get_task("push-v3")
    assert (task.suite, task.env_task, task.config_class) == ("metaworld", "push-v3", OneStepMetaworldEnvConfig)
    cfg = task.env_config(episode_length=50)
    assert cfg.task == "push-v3" and cfg.episode_length == 50
    names = task.dataset_names()
    assert [len(names[k]) for k in ("state", "environment_state", "action")] == [4, 17, 4]
    assert task.robot_type == "sawyer"


def test_two_route_suffix_keeps_the_metaworld_env_and_swaps_the_expert():
    task = get_task("reach-wall-v3-multiroute")
    assert (task.env_task, task.expert_module, task.expert_class) == (
        "reach-wall-v3",
        "wall_expert",
        "MultiRouteWallExpert",
    )
    assert task.env_config().task == "reach-wall-v3"


def test_metaworld_expert_acts_on_the_env():
    task = get_task("reach-v3")
    env, expert = task.make_env(), task.make_expert()
    env.reset(seed=3)
    expert.reset(3)
    action = expert(env)
    assert action.shape == (4,) and abs(action).max() <= 1.0
    env.close()


@pytest.mark.parametrize("name", ["bogus", "push", "push-v2", "-multiroute", "so101"])
def test_unknown_task_names_are_refused_with_the_accepted_forms(name):
    with pytest.raises(ValueError, match=f"Unknown benchmark task '{name}'.*{SO101_TASK}.*{POINTMASS_TASK}"):
        get_task(name)
