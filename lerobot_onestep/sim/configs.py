"""LeRobot `EnvConfig` for Meta-World v3 with state (and optional camera) observations: `--env.type=onestep_metaworld`.

This module is deliberately light (no Meta-World or MuJoCo import) so that importing it, which registers
the config with LeRobot and the env with gymnasium, costs almost nothing: `lerobot-eval` parses
`--env.type` right after importing the installed plugins.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

# gymnasium id of `lerobot_onestep.sim.metaworld_env.MetaWorldEnv`; the task is a keyword argument.
GYM_ID = "lerobot_onestep/MetaWorld-v0"
OBS_TYPES = ("state", "pixels_state")
# Meta-World's own task horizon: its envs refuse to step past 500 steps.
METAWORLD_MAX_PATH_LENGTH = 500

ACTION_DIM = 4
AGENT_POS_DIM = 4
# Objects (two slots of position + quaternion, zero-padded) then the goal position; see `MetaWorldEnv`.
ENV_STATE_DIM = 17

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="lerobot_onestep.sim.metaworld_env:MetaWorldEnv")


def parse_cameras(camera_name: str) -> list[str]:
    """Camera names from a comma-separated string ("corner2" or "corner2,gripperPOV")."""
    return [name.strip() for name in camera_name.split(",") if name.strip()]


@EnvConfig.register_subclass("onestep_metaworld")
@dataclass
class OneStepMetaworldEnvConfig(EnvConfig):
    """A Meta-World v3 task with LeRobot-style state (and optionally camera) observations.

    Unlike LeRobot's `metaworld` env (480x480 pixels + 4-d agent position only), this one exposes the
    object and goal positions as `observation.environment_state`, so that a policy can be trained and
    evaluated from states on a CPU, and renders small camera images only when asked to.

    Observations (gymnasium keys -> LeRobot keys through `features_map`):
        agent_pos -> observation.state: hand position (x, y, z) and gripper opening, obs[:4] of Meta-World's
            39-d observation.
        environment_state -> observation.environment_state (17-d): obs[4:18] (first object position and
            quaternion, second object position and quaternion, zeros where a task has fewer objects)
            followed by the goal position obs[36:39].
        pixels/<camera> -> observation.images.<camera> (only with obs_type="pixels_state").

    Args:
        task: Meta-World v3 task name, e.g. "push-v3".
        fps: Control rate; Meta-World steps its simulation at 80 Hz (frame_skip 5 of 2.5 ms).
        episode_length: Steps before an episode is truncated; at most Meta-World's horizon of 500. An
            episode terminates earlier, as a success, as soon as the env's `info["success"]` is set.
        obs_type: "state" (agent_pos + environment_state) or "pixels_state" (the same plus cameras).
        image_size: Height and width of the camera observations (obs_type="pixels_state").
        camera_name: Meta-World camera(s) for the observations, comma-separated (e.g. "corner2",
            "corner2,gripperPOV").
        render_size: Height and width of the frames `render()` returns, which lerobot-eval writes to
            its videos.

    lerobot-eval (0.6.1) renders videos of the first 10 episodes (frames from `render()`) whatever the
    obs_type. Its only switch against that, `--eval.recording=true`, records the rollouts as a
    LeRobotDataset instead but fails with FileExistsError as soon as there is more than one batch of
    episodes (n_episodes > eval.batch_size). Its default `--eval.use_async_envs=true` works: workers
    rebuild the env from GYM_ID.
    """

    task: str = "push-v3"
    fps: int = 80
    episode_length: int = METAWORLD_MAX_PATH_LENGTH
    obs_type: str = "state"
    image_size: int = 96
    camera_name: str = "corner2"
    render_size: int = 256
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
    )

    def __post_init__(self):
        if self.obs_type not in OBS_TYPES:
            raise ValueError(
                f"OneStepMetaworldEnvConfig.obs_type={self.obs_type!r} is invalid: expected one of {OBS_TYPES}."
            )
        if not isinstance(self.task, str) or not self.task.endswith("-v3"):
            raise ValueError(
                f"OneStepMetaworldEnvConfig.task={self.task!r} is invalid: expected a Meta-World v3 task name "
                "such as 'push-v3'."
            )
        if not 1 <= self.episode_length <= METAWORLD_MAX_PATH_LENGTH:
            raise ValueError(
                f"OneStepMetaworldEnvConfig.episode_length={self.episode_length} is invalid: expected an integer in "
                f"[1, {METAWORLD_MAX_PATH_LENGTH}] (Meta-World refuses to step past {METAWORLD_MAX_PATH_LENGTH})."
            )
        for name in ("image_size", "render_size", "fps"):
            if getattr(self, name) < 1:
                raise ValueError(f"OneStepMetaworldEnvConfig.{name}={getattr(self, name)} is invalid: expected >= 1.")
        if not parse_cameras(self.camera_name):
            raise ValueError(
                f"OneStepMetaworldEnvConfig.camera_name={self.camera_name!r} is invalid: expected one or more "
                "comma-separated camera names such as 'corner2'."
            )
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(AGENT_POS_DIM,))
        self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(ENV_STATE_DIM,))
        if self.obs_type == "pixels_state":
            for camera in parse_cameras(self.camera_name):
                self.features[f"pixels/{camera}"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
                )
                self.features_map[f"pixels/{camera}"] = f"{OBS_IMAGES}.{camera}"

    @property
    def package_name(self) -> str:
        # Imported by `EnvConfig.create_envs` if GYM_ID is missing from gymnasium's registry.
        return "lerobot_onestep.sim"

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "obs_type": self.obs_type,
            "episode_length": self.episode_length,
            "image_size": self.image_size,
            "camera_name": self.camera_name,
            "render_size": self.render_size,
        }
