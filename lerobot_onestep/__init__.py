"""lerobot-onestep: the `onestep_flow` LeRobot policy, one-step (1 NFE) generative visuomotor control.

Importing this package registers `onestep_flow` with LeRobot's policy registry. LeRobot imports it
automatically through the discovery module `lerobot_policy_onestep_flow`.
"""

from . import frame_cache, tabular_cache, torchcodec_notice
from .configuration_onestep_flow import OneStepFlowConfig
# Registers the preprocessor's input check, which a saved `policy_preprocessor.json` names: loading one
# needs it registered (cheap: LeRobot's processors are already imported by the config).
from .processor_onestep_flow import OneStepFlowInputCheckStep, make_onestep_flow_pre_post_processors
# Registers --env.type=onestep_metaworld, onestep_so101 and onestep_pointmass (light: no MuJoCo import).
from .sim import OneStepMetaworldEnvConfig

# LeRobot's torchcodec warning (an ~80-line traceback without a system FFmpeg) becomes one line.
torchcodec_notice.install()
# With LEROBOT_ONESTEP_TABULAR_CACHE=1 (bench runs set it), state-only datasets serve items from tensors.
tabular_cache.install()
# With LEROBOT_ONESTEP_FRAME_CACHE=1 (bench runs set it), camera datasets serve decoded frames from memory.
frame_cache.install()

__version__ = "0.1.0"
__all__ = [
    "OneStepFlowConfig",
    "OneStepFlowInputCheckStep",
    "OneStepMetaworldEnvConfig",
    "OneStepFlowPolicy",
    "make_onestep_flow_pre_post_processors",
    "__version__",
]


def __getattr__(name: str):
    # The model pulls in the encoders; import it only when asked for.
    if name == "OneStepFlowPolicy":
        from .modeling_onestep_flow import OneStepFlowPolicy

        return OneStepFlowPolicy
    raise AttributeError(f"module 'lerobot_onestep' has no attribute {name!r}")
