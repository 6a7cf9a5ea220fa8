"""Pre/post-processing pipelines of `onestep_flow`, found by LeRobot's factory by naming convention."""

from __future__ import annotations

from typing import Any

import torch

from lerobot.configs import NormalizationMode
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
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


def make_onestep_flow_pre_post_processors(
    config: OneStepFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> add batch dim -> device -> normalise inputs; unnormalise actions -> CPU.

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
    return preprocessor, postprocessor
