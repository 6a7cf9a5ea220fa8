"""A simulated SO-101 follower for end-to-end tests: LeRobot's real `SO101Follower` over a fake bus.

Only the hardware edges are replaced: the Feetech motor bus (patched where `so_follower.py` looks it
up, as LeRobot's own robot tests do) and the cameras. Everything between the CLI and the bus — config
parsing, `connect`/`configure`, `get_observation`, `send_action`, `disconnect` — is LeRobot's code.

The robot type is `so101_follower_sim`. A LeRobot CLI run in a subprocess finds it with

    PYTHONPATH=tests lerobot-rollout --robot.type=so101_follower_sim \
        --robot.discover_packages_path=so101_sim --robot.port=sim ...

Cameras are configured exactly as for the real robot (`--robot.cameras="{ front: {type: opencv,
index_or_path: 0, width: 64, height: 48, fps: 30}}"`); each one becomes a fake camera producing frames
of that size, so the observation keys are the ones the real robot would give (`front` ->
`observation.images.front`).

Environment variables (read when the robot is built, so a test sets them for the subprocess):
    SO101_SIM_GOAL_LOG: Path of a JSON-lines file; every `Goal_Position` write appends one line, a
        list of `[motor, value]` pairs in the order the robot sent them.
    SO101_SIM_STOP_AFTER: After this many `Goal_Position` writes the bus sends SIGINT to its own
        process, as an operator pressing Ctrl-C would, so that a run lasts an exact number of ticks.
"""

from __future__ import annotations

import json
import os
import signal
from contextlib import contextmanager
from dataclasses import dataclass
from unittest.mock import patch

import numpy as np

from lerobot.cameras import Camera, CameraConfig
from lerobot.robots import RobotConfig
from lerobot.robots.so_follower import SO101Follower, SOFollowerRobotConfig
from lerobot.robots.so_follower import so_follower as so_follower_module

# `--robot.discover_packages_path` imports the named module and then walks its `__path__` for
# submodules, which a single-file module lacks; an empty one makes it a package with no submodules.
__path__: list[str] = []

GOAL_LOG_ENV = "SO101_SIM_GOAL_LOG"
STOP_AFTER_ENV = "SO101_SIM_STOP_AFTER"

# A resting pose well inside every joint's range (degrees; the gripper is 0-100 % open).
REST_POSE = {
    "shoulder_pan": 0.0,
    "shoulder_lift": -20.0,
    "elbow_flex": 30.0,
    "wrist_flex": 10.0,
    "wrist_roll": 0.0,
    "gripper": 20.0,
}


class FakeFeetechMotorsBus:
    """Stands in for `FeetechMotorsBus`: the joints reach each goal at once, goals are logged.

    Implements the calls `SOFollower` makes when calibrated; any other use fails with
    AttributeError instead of silently succeeding.
    """

    def __init__(self, port: str, motors: dict, calibration: dict | None = None, **_kwargs):
        self.port = port
        self.motors = motors
        self.calibration = calibration or {}
        self.is_connected = False
        self.is_calibrated = True
        self.present = {name: REST_POSE.get(name, 0.0) for name in motors}
        self.goal_writes = 0
        self.goal_log = os.environ.get(GOAL_LOG_ENV)
        stop_after = os.environ.get(STOP_AFTER_ENV)
        self.stop_after = int(stop_after) if stop_after else None

    def connect(self, handshake: bool = True) -> None:
        self.is_connected = True

    def disconnect(self, disable_torque: bool = True) -> None:
        self.is_connected = False

    @contextmanager
    def torque_disabled(self, motors=None):
        yield

    def configure_motors(self, *args, **kwargs) -> None:
        pass

    def write(self, data_name: str, motor: str, value, **kwargs) -> None:
        if data_name == "Goal_Position":
            raise AssertionError("the simulated bus expects goal positions through sync_write")

    def sync_read(self, data_name: str, motors=None, **kwargs) -> dict[str, float]:
        if data_name != "Present_Position":
            raise NotImplementedError(f"the simulated bus cannot read {data_name!r}")
        names = self.motors if motors is None else ([motors] if isinstance(motors, str) else motors)
        return {name: self.present[name] for name in names}

    def sync_write(self, data_name: str, values: dict[str, float], **kwargs) -> None:
        if data_name != "Goal_Position":
            return
        sent = [[name, float(value)] for name, value in values.items()]
        self.present.update({name: value for name, value in sent})
        if self.goal_log:
            with open(self.goal_log, "a") as f:
                f.write(json.dumps(sent) + "\n")
        self.goal_writes += 1
        if self.stop_after is not None and self.goal_writes == self.stop_after:
            os.kill(os.getpid(), signal.SIGINT)


class FakeCamera(Camera):
    """A camera of the configured size whose frames change every read (a moving bright row)."""

    def __init__(self, config: CameraConfig):
        super().__init__(config)
        if not (self.width and self.height):
            raise ValueError(f"The simulated camera needs width and height; got {config}.")
        self._connected = False
        self._frame_index = 0

    @property
    def is_connected(self) -> bool:
        return self._connected

    @staticmethod
    def find_cameras() -> list[dict]:
        return []

    def connect(self, warmup: bool = True) -> None:
        self._connected = True

    def read(self) -> np.ndarray:
        frame = np.full((self.height, self.width, 3), 64, dtype=np.uint8)
        frame[self._frame_index % self.height] = 255
        self._frame_index += 1
        return frame

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        self._connected = False


def make_fake_cameras(camera_configs: dict[str, CameraConfig]) -> dict[str, Camera]:
    return {name: FakeCamera(cfg) for name, cfg in camera_configs.items()}


@RobotConfig.register_subclass("so101_follower_sim")
@dataclass
class SO101FollowerSimConfig(SOFollowerRobotConfig):
    """The SO-101 follower's own config; only the robot it builds differs."""


class SO101FollowerSim(SO101Follower):
    """`SO101Follower` built over `FakeFeetechMotorsBus` and `FakeCamera`s.

    LeRobot's `make_robot_from_config` finds this class from the config's name
    (`SO101FollowerSimConfig` -> `SO101FollowerSim` in the same module).
    """

    config_class = SO101FollowerSimConfig

    def __init__(self, config: SO101FollowerSimConfig):
        with (
            patch.object(so_follower_module, "FeetechMotorsBus", FakeFeetechMotorsBus),
            patch.object(so_follower_module, "make_cameras_from_configs", make_fake_cameras),
        ):
            super().__init__(config)
