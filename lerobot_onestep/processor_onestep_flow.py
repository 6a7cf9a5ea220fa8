"""Pre/post-processing pipelines of `onestep_flow`, found by LeRobot's factory by naming convention."""

from __future__ import annotations

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_onestep_flow import OneStepFlowConfig


def make_onestep_flow_pre_post_processors(
    config: OneStepFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> add batch dim -> device -> normalise inputs; unnormalise actions -> CPU.

    Normalisation follows `config.normalization_mapping` (min-max to [-1, 1] for state and action, so
    the policy's unit Gaussian prior covers the data) with the dataset's statistics.
    """
    return make_default_pre_post_processors(config, dataset_stats)
