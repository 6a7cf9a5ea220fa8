"""LeRobot `EnvConfig` for the bimodal 2-D point mass (`--env.type=onestep_pointmass`), and its constants.

Like `configs`, this module is light (no numpy-heavy env code): importing it registers the config with
LeRobot and the env with gymnasium. The sizes, rates and feature names are defined here once;
`pointmass_env` imports them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym

from lerobot.envs.configs import EnvConfig

from .configs import OneStepSimEnvConfig

# gymnasium id of `lerobot_onestep.sim.pointmass_env.PointMassEnv`.
GYM_ID = "lerobot_onestep/PointMass-v0"
TASKS = ("bimodal",)
OBS_TYPES = ("state",)

ROBOT_TYPE = "point_mass"
CONTROL_FPS = 10
MAX_EPISODE_LENGTH = 200
DEFAULT_EPISODE_LENGTH = 100

ACTION_DIM = 2
AGENT_POS_DIM = 2
# Velocity (2) and clearance to the obstacle's surface (1); see `PointMassEnv`.
ENV_STATE_DIM = 3
STATE_NAMES = ["x", "y"]
ENV_STATE_NAMES = ["vel_x", "vel_y", "obstacle_clearance"]
ACTION_NAMES = ["vx_cmd", "vy_cmd"]

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="lerobot_onestep.sim.pointmass_env:PointMassEnv")


@EnvConfig.register_subclass("onestep_pointmass")
@dataclass
class OneStepPointMassEnvConfig(OneStepSimEnvConfig):
    """A point in 2-D that must pass a round obstacle, on either side, to reach a goal behind it.

    The scripted expert (`PointMassExpert`) picks the left or the right side at random per episode from
    the same nominal start, so its demonstrations are bimodal: a policy that averages the two modes
    drives into the obstacle, which ends the episode as a failure.

    Observations (see `OneStepSimEnvConfig`):
        agent_pos (2-d): position (x, y).
        environment_state (3-d): velocity (vx, vy) and clearance to the obstacle's surface.

    Args:
        task: Only "bimodal".
        fps: Control rate (one env step per 1 / fps seconds of simulated time).
        episode_length: At most MAX_EPISODE_LENGTH (200); the expert needs about 50 steps.
        obs_type: Only "state" (the env renders frames for videos but has no camera observations).
        camera_name: Unused; must stay empty.
        (other fields: see `OneStepSimEnvConfig`)
    """

    GYM_ID: ClassVar[str] = GYM_ID
    ACTION_DIM: ClassVar[int] = ACTION_DIM
    AGENT_POS_DIM: ClassVar[int] = AGENT_POS_DIM
    ENV_STATE_DIM: ClassVar[int] = ENV_STATE_DIM
    MAX_EPISODE_LENGTH: ClassVar[int] = MAX_EPISODE_LENGTH
    OBS_TYPES: ClassVar[tuple[str, ...]] = OBS_TYPES

    task: str = "bimodal"
    fps: int = CONTROL_FPS
    episode_length: int = DEFAULT_EPISODE_LENGTH
    camera_name: str = ""

    def validate_task(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"OneStepPointMassEnvConfig.task={self.task!r} is invalid: expected one of {TASKS}.")
