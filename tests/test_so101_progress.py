"""How far an SO-101 pick-place episode got (grasped, lifted, over the target, success), from the
simulator's state: the env's stages, the evaluator's per-episode record and rates, the report's cells."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported (lerobot_onestep.sim.so101_env does)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from lerobot.utils.constants import OBS_STATE  # noqa: E402

from lerobot_onestep.sim.evaluate import evaluate_loaded_policy, progress_rates  # noqa: E402
from lerobot_onestep.sim.report import markdown_table, progress_table, seed_groups  # noqa: E402
from lerobot_onestep.sim.so101_env import PROGRESS_STAGES, SO101Expert, SO101PickPlaceEnv  # noqa: E402
from lerobot_onestep.sim.tasks import SO101_TASK, get_task  # noqa: E402


def expert_episode(seed: int) -> tuple[list[np.ndarray], list[str | None]]:
    """The expert's actions on `seed` and the env's `info["progress"]` after each of them."""
    env, expert = SO101PickPlaceEnv(), SO101Expert()
    try:
        env.reset(seed=seed)
        expert.reset(seed)
        actions, progress = [], []
        while True:
            actions.append(expert(env))
            _, _, terminated, truncated, info = env.step(actions[-1])
            progress.append(info["progress"])
            if terminated or truncated:
                return actions, progress
    finally:
        env.close()


@pytest.fixture(scope="module")
def expert_runs():
    return {seed: expert_episode(seed) for seed in (1000, 1001)}


def test_the_expert_reaches_every_stage_in_order_and_success_last(expert_runs):
    for _, progress in expert_runs.values():
        firsts = [progress.index(stage) for stage in PROGRESS_STAGES]
        assert firsts == sorted(firsts) and len(set(firsts)) == len(firsts)  # one stage after another
        assert progress[0] is None and progress[-1] == "success"
        assert firsts[-1] == len(progress) - 1  # success ends the episode
        # A stage once reached stays reached: the record never goes back.
        depth = [0 if p is None else PROGRESS_STAGES.index(p) + 1 for p in progress]
        assert depth == sorted(depth)


def test_lifted_needs_the_grasp(monkeypatch):
    """A cube raised without both jaws on it (knocked up, say) is not 'lifted'."""
    env = SO101PickPlaceEnv()
    try:
        env.reset(seed=0)
        monkeypatch.setattr(env, "cube_grasped", lambda: False)
        raised = env.cube_position + np.array([0.0, 0.0, 0.05])
        monkeypatch.setattr(type(env), "cube_position", property(lambda self: raised))
        holds = env.progress_conditions(success=False)
        assert not holds["grasped"] and not holds["lifted"] and not holds["over_target"]
        monkeypatch.setattr(env, "cube_grasped", lambda: True)
        holds = env.progress_conditions(success=False)
        assert holds["grasped"] and holds["lifted"]
    finally:
        env.close()


def test_progress_rates_count_each_stage_and_every_later_one():
    reached = ["success", None, "lifted", "grasped"]
    assert progress_rates(PROGRESS_STAGES, reached) == {
        "grasped": 0.75, "lifted": 0.5, "over_target": 0.25, "success": 0.25,
    }  # fmt: skip
    with pytest.raises(ValueError, match="'carried'"):
        progress_rates(PROGRESS_STAGES, ["carried"])
    with pytest.raises(ValueError, match="at least one episode"):
        progress_rates(PROGRESS_STAGES, [])


class Replay(torch.nn.Module):
    """Plays recorded actions per episode (one env), then holds its last action: a stand-in policy whose
    episodes reach known stages. MuJoCo is deterministic, so replaying the expert's actions on its seed
    retraces the expert's episode."""

    def __init__(self, episodes: list[list[np.ndarray]]):
        super().__init__()
        self.episodes, self.episode, self.t = episodes, -1, 0

    def reset(self):
        self.episode, self.t = self.episode + 1, 0

    def select_action(self, observation):
        actions = self.episodes[self.episode]
        action = actions[min(self.t, len(actions) - 1)]
        self.t += 1
        return torch.as_tensor(action, dtype=torch.float32)[None].expand(observation[OBS_STATE].shape[0], -1)

    def predict_action_chunk(self, observation):
        return self.select_action(observation)[:, None]


def test_the_evaluator_records_each_episodes_stage_and_the_rates(expert_runs):
    (actions_a, progress_a), (actions_b, progress_b) = expert_runs[1000], expert_runs[1001]
    cut = progress_b.index("lifted") + 1  # replay seed 1001 only until the cube is lifted, then hold
    policy = Replay([actions_a, actions_b[:cut]])
    env_cfg = get_task(SO101_TASK).env_config(obs_type="state")
    result = evaluate_loaded_policy(policy, env_cfg, [1000, 1001], batch_size=1, progress=False)
    reached = [episode["progress"] for episode in result["per_episode"]]
    assert reached[0] == "success" and result["per_episode"][0]["success"]
    assert reached[1] in ("lifted", "over_target") and not result["per_episode"][1]["success"]
    assert result["progress_rates"] == progress_rates(PROGRESS_STAGES, reached)
    assert result["progress_rates"]["grasped"] == result["progress_rates"]["lifted"] == 1.0
    assert result["progress_rates"]["success"] == result["success_rate"] == 0.5


def test_tasks_without_stages_report_no_progress():
    env_cfg = get_task("pointmass-bimodal").env_config(obs_type="state")

    class Zero(torch.nn.Module):
        def reset(self):
            pass

        def select_action(self, observation):
            return torch.zeros(observation[OBS_STATE].shape[0], 2)

        def predict_action_chunk(self, observation):
            return self.select_action(observation)[:, None]

    result = evaluate_loaded_policy(Zero(), env_cfg, [1000], progress=False)
    assert "progress_rates" not in result and "progress" not in result["per_episode"][0]


def _row(method, seed, rates, success):
    return {
        "task": SO101_TASK, "method": method, "step": 1000, "seed": seed, "num_inference_steps": 1,
        "success_rate": success, "successes": int(20 * success), "n_episodes": 20, "success_ci95": [0.0, 1.0],
        "mean_episode_length": 150.0, "median_chunk_latency_ms": 5.0, "progress_rates": rates,
    }  # fmt: skip


def test_the_report_shows_progress_beside_success():
    rates_a = {"grasped": 0.5, "lifted": 0.25, "over_target": 0.1, "success": 0.0}
    rates_b = {"grasped": 0.3, "lifted": 0.15, "over_target": 0.0, "success": 0.0}
    rows = [_row("act", 1000, rates_a, 0.0), _row("act", 1001, rates_b, 0.0)]
    group = seed_groups(rows)[0]
    assert group["progress_rates"] == pytest.approx({"grasped": 0.4, "lifted": 0.2, "over_target": 0.05, "success": 0.0})
    table = progress_table(rows, SO101_TASK)
    assert table.splitlines()[0] == "| method | step | seeds | grasped | lifted | over_target | success |"
    assert table.splitlines()[2] == "| act | 1000 | 2 | 0.40 | 0.20 | 0.05 | 0.00 |"
    header = markdown_table(rows).splitlines()[0]
    assert header.rstrip(" |").endswith("progress")
    assert "grasped 0.50 / lifted 0.25 / over_target 0.10 / success 0.00" in markdown_table(rows)
    assert progress_table(rows, "push-v3") == ""
