"""Processors: normalisation with checked dataset statistics, found by LeRobot's factory."""

from __future__ import annotations

import pytest
import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot_onestep import OneStepFlowConfig

from conftest import ACTION_DIM, STATE_DIM, TINY_MODEL


def stats():
    return {
        "observation.state": {"min": -torch.ones(STATE_DIM), "max": torch.ones(STATE_DIM) * 3},
        "action": {"min": torch.zeros(ACTION_DIM), "max": torch.ones(ACTION_DIM) * 2},
    }


def test_factory_finds_processors_and_minmax_maps_to_unit_interval(state_features):
    cfg = OneStepFlowConfig(**state_features, **TINY_MODEL)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats())
    out = pre({"observation.state": torch.tensor([-1.0, 1.0, 3.0, 1.0]), "task": "x"})
    torch.testing.assert_close(out["observation.state"], torch.tensor([[-1.0, 0.0, 1.0, 0.0]]))
    action = post(torch.tensor([[-1.0, 0.0, 1.0]]))
    torch.testing.assert_close(action, torch.tensor([[0.0, 1.0, 2.0]]))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda s: s.pop("observation.state"), r"'observation.state' lack \['min', 'max'\]"),
        (lambda s: s["action"].pop("max"), r"'action' lack \['max'\]"),
        (lambda s: s["action"]["min"].__setitem__(0, float("nan")), r"'action'.min contains NaN"),
        (lambda s: s["observation.state"]["max"].__setitem__(1, float("inf")), r"'observation.state'.max contains NaN or inf"),
    ],
)
def test_bad_statistics_raise_naming_the_feature(state_features, mutate, message):
    cfg = OneStepFlowConfig(**state_features, **TINY_MODEL)
    s = stats()
    mutate(s)
    with pytest.raises(ValueError, match=message):
        make_pre_post_processors(cfg, dataset_stats=s)


def test_missing_statistics_raise(state_features):
    cfg = OneStepFlowConfig(**state_features, **TINY_MODEL)
    with pytest.raises(ValueError, match="needs dataset statistics"):
        make_pre_post_processors(cfg, dataset_stats=None)


def test_point_cloud_passes_through_unnormalised_also_after_reload(tmp_path):
    from lerobot.processor import PolicyProcessorPipeline

    features = {
        "input_features": {
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.point_cloud": PolicyFeature(FeatureType.STATE, (16, 3)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    }
    cfg = OneStepFlowConfig(**features, point_cloud_num_points=16, **TINY_MODEL)
    # per-element statistics of the cloud (what LeRobot computes) would change it if they were applied
    cloud_stats = {"min": torch.full((16, 3), -5.0), "max": torch.full((16, 3), 7.0)}
    pre, _ = make_pre_post_processors(cfg, dataset_stats={**stats(), "observation.point_cloud": cloud_stats})
    cloud = torch.rand(16, 3) * 2 - 0.5
    frame = {"observation.state": torch.tensor([-1.0, 1.0, 3.0, 1.0]), "observation.point_cloud": cloud, "task": "x"}
    out = pre(dict(frame))
    torch.testing.assert_close(out["observation.state"], torch.tensor([[-1.0, 0.0, 1.0, 0.0]]))
    assert torch.equal(out["observation.point_cloud"], cloud)
    # without statistics for the cloud the processors are built all the same
    make_pre_post_processors(cfg, dataset_stats=stats())

    pre.save_pretrained(tmp_path)
    overrides = {"normalizer_processor": {"stats": {**stats(), "observation.point_cloud": cloud_stats}}}
    reloaded = PolicyProcessorPipeline.from_pretrained(
        tmp_path, config_filename="policy_preprocessor.json", overrides=overrides
    )
    assert torch.equal(reloaded(dict(frame))["observation.point_cloud"], cloud)
