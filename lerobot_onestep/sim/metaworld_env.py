"""A gymnasium env around one Meta-World v3 task with LeRobot-style observations, and its scripted expert.

Each episode's object and goal positions are a deterministic function of the seed passed to `reset`, so
demonstration seeds and evaluation seeds name disjoint sets of initial configurations.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

# MuJoCo picks its OpenGL backend when it is first imported; EGL renders offscreen without a display.
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS, ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

from .configs import (  # noqa: E402
    ACTION_DIM,
    AGENT_POS_DIM,
    ENV_STATE_DIM,
    METAWORLD_MAX_PATH_LENGTH,
    METAWORLD_OBS_TYPES,
    check_env_arguments,
    observation_spaces,
    parse_cameras,
)

# Layout of Meta-World's 39-d observation: [hand xyz, gripper, 14 object values] for the current and the
# previous frame, then the goal position.
RAW_OBS_DIM = 39
FRAME_DIM = 18
OBJECTS = slice(AGENT_POS_DIM, FRAME_DIM)
GOAL = slice(RAW_OBS_DIM - 3, RAW_OBS_DIM)
# These cameras are mounted upside down in Meta-World's scene: their images need a 180 degree turn.
UPSIDE_DOWN_CAMERAS = ("corner", "corner2", "corner3")
CONTROL_FPS = 80


def task_names() -> list[str]:
    """All Meta-World v3 task names ("assembly-v3", ..., "window-open-v3")."""
    return list(ALL_V3_ENVIRONMENTS)


def task_description(task: str) -> str:
    """LeRobot's natural-language description of a Meta-World task (the task name if it has none)."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    return TASK_DESCRIPTIONS.get(task, task)


def split_observation(raw_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(agent_pos, environment_state) of a raw 39-d observation: obs[:4] and obs[4:18] ++ obs[36:39]."""
    raw_obs = np.asarray(raw_obs)
    agent_pos = raw_obs[:AGENT_POS_DIM]
    env_state = np.concatenate([raw_obs[OBJECTS], raw_obs[GOAL]])
    return agent_pos.astype(np.float32), env_state.astype(np.float32)


def join_observation(agent_pos: np.ndarray, env_state: np.ndarray) -> np.ndarray:
    """The raw 39-d observation back from `split_observation`'s parts, the current frame standing in
    for the previous one (Meta-World's scripted experts read only the current frame and the goal)."""
    frame = np.concatenate([agent_pos, env_state[: FRAME_DIM - AGENT_POS_DIM]])
    return np.concatenate([frame, frame, env_state[FRAME_DIM - AGENT_POS_DIM :]]).astype(np.float64)


class ScriptedExpert:
    """Meta-World's hand-written policy for a task, acting on raw 39-d observations."""

    def __init__(self, task: str):
        if task not in ENV_POLICY_MAP:
            raise ValueError(f"No Meta-World scripted policy for task {task!r}; known tasks: {sorted(ENV_POLICY_MAP)}.")
        self.task = task
        self.policy = ENV_POLICY_MAP[task]()

    def __call__(self, raw_obs: np.ndarray) -> np.ndarray:
        """The expert's 4-d action (dx, dy, dz, grip) for one observation, clipped to [-1, 1]."""
        with warnings.catch_warnings():
            # The experts use gains above 1 on purpose and warn about it on every call.
            warnings.simplefilter("ignore", UserWarning)
            action = self.policy.get_action(np.asarray(raw_obs, dtype=np.float64))
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class MetaWorldEnv(gym.Env):
    """One Meta-World v3 task (goal observable, as in MT1) with LeRobot-style dict observations.

    Observations: "agent_pos" (4,) and "environment_state" (17,) float32, see `split_observation`; with
    obs_type="pixels_state" also "pixels": {camera: (image_size, image_size, 3) uint8} rendered offscreen
    without shadows or reflections; with obs_type="pointcloud_state" also "point_cloud": (num_points, 3)
    float32 world coordinates from depth cameras (`pointcloud_camera.MetaWorldPointCloud`). Actions: (4,)
    in [-1, 1]. An episode terminates when Meta-World's
    `info["success"]` is set and is truncated after `episode_length` steps; `info["is_success"]` carries
    the flag where LeRobot's rollout looks for it.

    Args:
        task: Meta-World v3 task name.
        obs_type: "state", "pixels_state" or "pointcloud_state".
        episode_length: Truncation horizon, at most 500.
        image_size: Side of the camera observations.
        camera_name: Comma-separated camera names for the observations.
        render_size: Side of the frames `render()` returns (for videos).
        num_points: Points per cloud (pointcloud_state).
        point_cloud_cameras: Comma-separated depth cameras merged into the cloud (pointcloud_state).
        point_cloud_image_size: Side of each depth image (pointcloud_state).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}

    def __init__(
        self,
        task: str = "push-v3",
        obs_type: str = "state",
        episode_length: int = METAWORLD_MAX_PATH_LENGTH,
        image_size: int = 96,
        camera_name: str = "corner2",
        render_size: int = 256,
        num_points: int = 512,
        point_cloud_cameras: str = "corner,corner3",
        point_cloud_image_size: int = 128,
    ):
        super().__init__()
        if task not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"Unknown Meta-World v3 task {task!r}; expected one of {task_names()}.")
        check_env_arguments("MetaWorldEnv", obs_type, METAWORLD_OBS_TYPES, episode_length, METAWORLD_MAX_PATH_LENGTH)
        self.task = task
        self.task_description = task_description(task)
        self.obs_type = obs_type
        self.cameras = parse_cameras(camera_name)
        self.image_size = image_size
        self.render_size = render_size
        self.render_mode = "rgb_array"
        # LeRobot's rollout reads the horizon from this attribute.
        self._max_episode_steps = episode_length

        self._env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"]()
        # Draw object and goal positions from the env's own generator, which `reset(seed=...)` seeds,
        # instead of replaying the fixed configuration the constructor sampled.
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        known = [self._env.model.camera(i).name for i in range(self._env.model.ncam)]
        for camera in self.cameras:
            if camera not in known:
                raise ValueError(f"Unknown Meta-World camera {camera!r}; expected one of {known}.")
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._raw_obs = np.zeros(RAW_OBS_DIM)
        self._elapsed_steps = 0

        pixels = obs_type == "pixels_state"
        observation = observation_spaces(AGENT_POS_DIM, ENV_STATE_DIM, self.cameras if pixels else None, image_size)
        self._point_cloud = None
        if obs_type == "pointcloud_state":
            from .pointcloud_camera import MetaWorldPointCloud

            self._point_cloud = MetaWorldPointCloud(
                self, parse_cameras(point_cloud_cameras), num_points=num_points, image_size=point_cloud_image_size
            )
            observation["point_cloud"] = spaces.Box(-np.inf, np.inf, shape=(num_points, 3), dtype=np.float32)
        self.observation_space = spaces.Dict(observation)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    @property
    def raw_observation(self) -> np.ndarray:
        """The latest raw 39-d Meta-World observation (what the scripted expert reads)."""
        return self._raw_obs.copy()

    def _camera_image(self, camera: str, size: int) -> np.ndarray:
        renderer = self._renderers.get(size)
        if renderer is None:
            renderer = mujoco.Renderer(self._env.model, height=size, width=size)
            self._renderers[size] = renderer
        renderer.update_scene(self._env.data, camera=camera)
        # Shadows and reflections cost most of a software-rendered frame and carry no task information.
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        image = renderer.render()
        if camera in UPSIDE_DOWN_CAMERAS:
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image)

    def _observation(self) -> dict[str, Any]:
        agent_pos, env_state = split_observation(self._raw_obs)
        if self._env._partially_observable and not self._raw_obs[GOAL].any():
            # Goal-hidden variants zero obs[36:39]; the goal is still the env's target position.
            env_state[-3:] = self._env._target_pos
        observation: dict[str, Any] = {"agent_pos": agent_pos, "environment_state": env_state}
        if self.obs_type == "pixels_state":
            observation["pixels"] = {camera: self._camera_image(camera, self.image_size) for camera in self.cameras}
        if self._point_cloud is not None:
            observation["point_cloud"] = self._point_cloud()
        return observation

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.seed(int(seed))
        self._raw_obs, _ = self._env.reset()
        self._elapsed_steps = 0
        return self._observation(), {"is_success": False}

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"Expected an action of shape ({ACTION_DIM},); got {action.shape}.")
        self._raw_obs, reward, _, metaworld_truncated, info = self._env.step(np.clip(action, -1.0, 1.0))
        self._elapsed_steps += 1
        success = bool(info["success"])
        truncated = bool(metaworld_truncated) or self._elapsed_steps >= self._max_episode_steps
        info = {**info, "is_success": success, "task": self.task}
        return self._observation(), float(reward), success, truncated and not success, info

    def render(self) -> np.ndarray:
        """An RGB frame of the first camera at `render_size`, for videos."""
        return self._camera_image(self.cameras[0], self.render_size)

    def close(self):
        if self._point_cloud is not None:
            self._point_cloud.close()
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self._env.close()
