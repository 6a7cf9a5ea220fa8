"""Benchmarks of the onestep_flow policy, each runnable as `python -m lerobot_onestep.bench.<name>`.

* `objective_cost`: training-step time of the default and the paper's objectives over plain flow matching.
* `latency`: milliseconds per action chunk at 1, 2, 4 and 10 NFE against LeRobot's Diffusion Policy.
* `gpu`: the first GPU run in one command (`lerobot-onestep bench gpu`): paper-size latency eager, in bf16 and
  compiled, and a bench-size training run on push-v3.
* `diagnostics`: a short training run on a synthetic bimodal task, plotted like the paper's appendix
  figure "Training dynamics and convergence analysis".

This module holds what they share: the model sizes, feature layouts, machine description and JSON output.
"""

from __future__ import annotations

import json
import math
import os
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import nn

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from ..configuration_onestep_flow import GRAD_CLIP_NORM, OneStepFlowConfig

# Named model sizes as overrides of the paper's defaults. "cpu" is `OneStepFlowConfig.cpu_preset()`; "bench" is
# the size `bench success --size bench` trains (the headline's); "tiny" is the smoke runs' (`bench gpu --tiny`).
MODEL_SIZES: dict[str, dict] = {
    "bench": {"n_layers": 4, "n_heads": 4, "dim_model": 128},
    "cpu": {"n_layers": 4, "n_heads": 4, "dim_model": 256},
    "paper": {},
    "tiny": {"n_layers": 2, "n_heads": 2, "dim_model": 32, "timestep_embed_dim": 16},
}

CAMERA_KEY = "observation.images.top"

SizeSpec = Sequence[str] | Mapping[str, Mapping]
"""Model sizes to benchmark: names from `MODEL_SIZES`, or a mapping from a label to config overrides
of the paper's defaults (how the tests run a tiny model under the label "cpu")."""


def resolve_sizes(sizes: SizeSpec) -> dict[str, dict]:
    """Turn a `SizeSpec` into {label: OneStepFlowConfig overrides}."""
    if isinstance(sizes, Mapping):
        return {label: dict(overrides) for label, overrides in sizes.items()}
    if isinstance(sizes, str):
        sizes = (sizes,)
    resolved = {}
    for name in sizes:
        if name not in MODEL_SIZES:
            raise ValueError(
                f"Unknown model size {name!r}; expected one of {list(MODEL_SIZES)} or a mapping of overrides."
            )
        resolved[name] = dict(MODEL_SIZES[name])
    return resolved


def vector_features(
    state_dim: int,
    action_dim: int,
    env_state_dim: int | None = None,
    image_shape: tuple[int, int, int] | None = None,
    camera_keys: Sequence[str] = (CAMERA_KEY,),
) -> dict[str, dict[str, PolicyFeature]]:
    """`input_features` / `output_features` for a config: a state vector, optionally an environment
    state and cameras (`camera_keys`, each of `image_shape`; one camera by default), and a flat action."""
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,))}
    if env_state_dim is not None:
        inputs[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (env_state_dim,))
    if image_shape is not None:
        for key in camera_keys:
            inputs[key] = PolicyFeature(FeatureType.VISUAL, tuple(image_shape))
    return {"input_features": inputs, "output_features": {ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))}}


def make_config(overrides: Mapping, features: Mapping, **extra) -> OneStepFlowConfig:
    """A CPU config: the paper's defaults, then the size overrides, then `extra` (ablation switches...)."""
    return OneStepFlowConfig(**{"device": "cpu", **features, **overrides, **extra})


def random_observation(features: Mapping, batch_size: int, n_obs_steps: int, generator: torch.Generator) -> dict:
    """A batch of observation windows (B, n_obs_steps, *shape) for every input feature; images in [0, 1]."""
    batch = {}
    for key, ft in features["input_features"].items():
        shape = (batch_size, n_obs_steps, *ft.shape)
        if ft.type is FeatureType.VISUAL:
            batch[key] = torch.rand(shape, generator=generator)
        else:
            batch[key] = torch.rand(shape, generator=generator) * 2 - 1
    return batch


def train_step(policy: nn.Module, optimizer: torch.optim.Optimizer, batch: dict) -> torch.Tensor:
    """One lerobot-train step of any LeRobot policy: forward, backward, gradient clipping over the optimizer's
    parameters (`GRAD_CLIP_NORM`), the optimizer's step and `policy.update()` where the policy has one
    (onestep_flow's EMA teacher). Returns the loss."""
    loss, _ = policy.forward(batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP_NORM)
    optimizer.step()
    if hasattr(policy, "update"):
        policy.update()
    return loss


def param_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def machine_info() -> dict:
    """What the timings ran on: numbers from different machines or thread counts do not compare."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "device": "cpu",
        # Other processes on the machine slow the timings; the 1-minute load average shows them.
        "loadavg_1min_at_start": round(os.getloadavg()[0], 2),
    }


def median(values: Sequence[float]) -> float:
    ordered = sorted(values)
    n = len(ordered)
    if n == 0:
        raise ValueError("median of an empty sequence")
    mid = n // 2
    return ordered[mid] if n % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])


def all_finite(obj) -> bool:
    """Whether every number in a nested dict/list is finite (booleans and strings are ignored)."""
    if isinstance(obj, Mapping):
        return all(all_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(all_finite(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return True


def write_json(result: Mapping, path: str | os.PathLike | None) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, sort_keys=False) + "\n")
