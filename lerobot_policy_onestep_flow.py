"""Discovery shim: LeRobot imports every installed distribution named `lerobot_policy_*` as a module of
that name; importing this one registers `onestep_flow` (see `lerobot_onestep`)."""

from lerobot_onestep import *  # noqa: F401,F403
from lerobot_onestep import OneStepFlowConfig, __version__  # noqa: F401
