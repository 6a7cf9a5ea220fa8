"""Simulated benchmark: Meta-World v3 envs for LeRobot, scripted demonstrations, evaluation, benchmarks.

Importing this package registers the env types `onestep_metaworld`, `onestep_so101` and
`onestep_pointmass` with LeRobot (and their gymnasium ids) at the cost of three dataclass definitions; Meta-World, MuJoCo and the training/evaluation code are imported only
when one of the names below is first used.
"""

from .configs import OneStepMetaworldEnvConfig
from .pointmass_config import OneStepPointMassEnvConfig
from .so101_config import OneStepSO101EnvConfig

__all__ = [
    "OneStepMetaworldEnvConfig",
    "OneStepPointMassEnvConfig",
    "OneStepSO101EnvConfig",
    "MetaWorldEnv",
    "ScriptedExpert",
    "generate_demos",
    "read_demo_info",
    "evaluate_policy",
    "evaluate_loaded_policy",
    "wilson_interval",
]

_LAZY = {
    "MetaWorldEnv": "metaworld_env",
    "ScriptedExpert": "metaworld_env",
    "generate_demos": "demos",
    "read_demo_info": "demos",
    "evaluate_policy": "evaluate",
    "evaluate_loaded_policy": "evaluate",
    "wilson_interval": "evaluate",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'lerobot_onestep.sim' has no attribute {name!r}")
