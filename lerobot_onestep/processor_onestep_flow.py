"""Pre/post-processing pipelines of `onestep_flow`, found by LeRobot's factory by naming convention."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
    make_default_pre_post_processors,
)

from .configuration_onestep_flow import OneStepFlowConfig
from .pointcloud import OBS_POINT_CLOUD

# Statistics each normalisation mode reads; LeRobot's normaliser silently passes a feature through
# unnormalised when they are missing, so they are checked here.
REQUIRED_STATS = {
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
    NormalizationMode.IDENTITY: (),
}


def validate_dataset_stats(config: OneStepFlowConfig, dataset_stats: dict[str, dict[str, Any]] | None) -> None:
    """Raise a ValueError naming the feature and statistic that is missing or not finite."""
    features = {**(config.input_features or {}), **(config.output_features or {})}
    features.pop(OBS_POINT_CLOUD, None)  # never normalised, so needs no statistics
    for key, ft in features.items():
        mode = config.normalization_mapping.get(ft.type.value, NormalizationMode.IDENTITY)
        needed = REQUIRED_STATS[mode]
        if not needed:
            continue
        if dataset_stats is None:
            raise ValueError(
                f"onestep_flow needs dataset statistics to normalise '{key}' ({mode.value}); got none. "
                "Pass the dataset's meta.stats (lerobot-train does this)."
            )
        stats = dataset_stats.get(key)
        missing = [name for name in needed if stats is None or name not in stats]
        if missing:
            raise ValueError(
                f"Dataset statistics for '{key}' lack {missing} needed by its {mode.value} normalisation; "
                f"available: {sorted(stats) if stats else 'none'}."
            )
        for name in needed:
            value = torch.as_tensor(stats[name], dtype=torch.float64)
            if not torch.isfinite(value).all():
                raise ValueError(f"Dataset statistic '{key}'.{name} contains NaN or inf: {value.flatten()[:8].tolist()}.")
        if mode is NormalizationMode.MEAN_STD and (torch.as_tensor(stats["std"]) < 0).any():
            raise ValueError(f"Dataset statistic '{key}'.std is negative.")


@ProcessorStepRegistry.register(name="onestep_flow_input_check")
@dataclass
class OneStepFlowInputCheckStep(ProcessorStep):
    """Check every observation the policy reads before it is normalised, as the training data had it.

    LeRobot's normaliser broadcasts whatever it is given against the statistics, so a state of the
    wrong size fails there with a bare size mismatch, a float64 state (what NumPy, most gym envs and a
    robot's `prepare_observation_for_inference` produce) fails later in the first linear layer, and a
    one-channel image is silently broadcast to three. This step runs right after renaming, so the
    error names the training key and the shape or dtype the user passed:

    - a NumPy array becomes a tensor;
    - a floating dtype other than float32 (float64, float16, bfloat16), and an integer or bool state,
      is cast to float32 (the statistics' and the network's dtype): exact for state values and counts;
    - an integer image is refused: its scale is a guess (LeRobot's processors divide uint8 pixels by
      255 and move channels first before the policy sees them);
    - a missing feature, any other type or dtype, a shape that is not the trained one (unbatched,
      batched or a window of `n_obs_steps`) and NaN or inf raise a ValueError naming the feature.

    Keys the policy does not read pass untouched (the policy refuses unknown `observation.*` keys
    itself). Saved with the preprocessor under its registry name; checkpoints saved before this step
    existed load without it and keep the policy's own checks, which run after normalisation.

    Args:
        features: The policy's input features (key -> type and shape), as in its config.
        n_obs_steps: Observation window length, the middle axis of a windowed (training) batch.
    """

    features: dict[str, PolicyFeature] = field(default_factory=dict)
    n_obs_steps: int = 1

    def __post_init__(self):
        # From JSON the features arrive as {"type": "STATE", "shape": [4]}.
        self.features = {
            key: ft if isinstance(ft, PolicyFeature) else PolicyFeature(FeatureType(ft["type"]), tuple(ft["shape"]))
            for key, ft in self.features.items()
        }

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        if not isinstance(observation, dict):
            return transition  # an action-only transition: nothing to check
        observation = dict(observation)
        for key, ft in self.features.items():
            observation[key] = self.check(key, ft, observation)
        return {**transition, TransitionKey.OBSERVATION: observation}

    def check(self, key: str, ft: PolicyFeature, observation: dict[str, Any]) -> torch.Tensor:
        """The observation's value for `key` as a float32 tensor of the trained shape, or a ValueError."""
        value = observation.get(key)
        if value is None:
            raise ValueError(
                f"onestep_flow is missing input feature '{key}' (configured inputs: {list(self.features)}; "
                f"observation keys: {sorted(observation)})."
            )
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"Input feature '{key}' must be a tensor or a NumPy array; got {type(value).__name__}.")
        shape = tuple(ft.shape)
        frame = ", ".join(map(str, shape))
        if not (
            tuple(value.shape) == shape
            or (value.ndim == len(shape) + 1 and tuple(value.shape[1:]) == shape)
            or (value.ndim == len(shape) + 2 and tuple(value.shape[1:]) == (self.n_obs_steps, *shape))
        ):
            raise ValueError(
                f"Input feature '{key}' has shape {tuple(value.shape)}; expected {shape}, (B, {frame}) or "
                f"(B, {self.n_obs_steps}, {frame}): the policy was trained on '{key}' of shape {shape}."
            )
        visual = ft.type is FeatureType.VISUAL
        integer = not value.is_floating_point() and not value.is_complex()
        if visual and integer:
            raise ValueError(
                f"Input feature '{key}' has dtype {value.dtype}; expected a float image in [0, 1] (float32), "
                f"channels first. For uint8 pixels pass image.float() / 255."
            )
        if value.is_complex():
            raise ValueError(f"Input feature '{key}' has dtype {value.dtype}; expected float32.")
        value = value.to(torch.float32)
        if not torch.isfinite(value).all():
            raise ValueError(f"Input feature '{key}' contains NaN or inf values.")
        return value

    def get_config(self) -> dict[str, Any]:
        return {
            "features": {key: {"type": ft.type.value, "shape": list(ft.shape)} for key, ft in self.features.items()},
            "n_obs_steps": self.n_obs_steps,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_onestep_flow_pre_post_processors(
    config: OneStepFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> check inputs -> add batch dim -> device -> normalise; unnormalise actions -> CPU.

    The check (`OneStepFlowInputCheckStep`) refuses an observation of the wrong shape, a missing one or
    NaN/inf before normalisation, and casts float64 and integer state to float32.

    Normalisation follows `config.normalization_mapping` (min-max to [-1, 1] for state and action, so
    the policy's unit Gaussian prior covers the data) with the dataset's statistics, which are checked
    first: a missing or non-finite statistic raises instead of silently skipping normalisation.

    A point cloud (`observation.point_cloud`, a STATE feature to LeRobot) passes through unnormalised:
    the normaliser decides per feature type, and STATE's per-element min-max over the index of an
    unordered point set would be meaningless. It is left out of the normaliser's features (which are
    saved with the pipeline, so a reloaded pipeline skips it too, whatever statistics it is given);
    the encoder centres and scales xyz with the config's fixed `point_cloud_center`/`point_cloud_scale`.
    """
    validate_dataset_stats(config, dataset_stats)
    if dataset_stats is not None:
        dataset_stats = {key: value for key, value in dataset_stats.items() if key != OBS_POINT_CLOUD}
    preprocessor, postprocessor = make_default_pre_post_processors(config, dataset_stats)
    for step in preprocessor.steps:
        if isinstance(step, NormalizerProcessorStep):
            step.features.pop(OBS_POINT_CLOUD, None)
    # Right after renaming, so the check sees the training keys and the shapes the caller passed.
    after_rename = next(i for i, step in enumerate(preprocessor.steps) if isinstance(step, RenameObservationsProcessorStep))
    check = OneStepFlowInputCheckStep(features=dict(config.input_features), n_obs_steps=config.n_obs_steps)
    preprocessor.steps.insert(after_rename + 1, check)
    return preprocessor, postprocessor
