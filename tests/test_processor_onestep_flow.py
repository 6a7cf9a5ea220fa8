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


# ========= bad input through the pipeline lerobot-rollout and lerobot-eval run =========


def image_stats():
    return {
        **stats(),
        "observation.images.top": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
    }


@pytest.fixture
def pipeline(features):
    """A tiny policy with its real processors, as `make_pre_post_processors` builds them for lerobot-train."""
    from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

    torch.manual_seed(0)
    cfg = OneStepFlowConfig(**features, **TINY_MODEL)
    policy = OneStepFlowPolicy(cfg).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=image_stats())
    return policy, pre, post


def good_frame():
    return {
        "observation.state": torch.tensor([0.0, 1.0, 2.0, -1.0]),
        "observation.images.top": torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(1)),
        "task": "reach",
    }


def act(pipeline, frame, noise=None):
    """One step of a rollout: preprocess -> select_action -> postprocess."""
    policy, pre, post = pipeline
    policy.reset()
    return post(policy.select_action(pre(frame), noise=noise))


PIPELINE_ERRORS = [
    # (what changes in the frame, ValueError message)
    (
        {"observation.state": torch.zeros(7)},
        r"^Input feature 'observation.state' has shape \(7,\); expected \(4,\), \(B, 4\) or \(B, 2, 4\): "
        r"the policy was trained on 'observation.state' of shape \(4,\)\.$",
    ),
    (
        {"observation.state": torch.zeros(1, 6)},
        r"^Input feature 'observation.state' has shape \(1, 6\); expected \(4,\)",
    ),
    (
        {"observation.images.top": torch.rand(3, 48, 48)},
        r"^Input feature 'observation.images.top' has shape \(3, 48, 48\); expected \(3, 32, 32\), "
        r"\(B, 3, 32, 32\) or \(B, 2, 3, 32, 32\)",
    ),
    # the normaliser would broadcast one channel to three without a word
    (
        {"observation.images.top": torch.rand(1, 32, 32)},
        r"^Input feature 'observation.images.top' has shape \(1, 32, 32\); expected \(3, 32, 32\)",
    ),
    (
        {"observation.images.top": torch.randint(0, 256, (3, 32, 32), dtype=torch.uint8)},
        r"^Input feature 'observation.images.top' has dtype torch.uint8; expected a float image in \[0, 1\]",
    ),
    (
        {"observation.images.top": None},
        r"^onestep_flow is missing input feature 'observation.images.top' \(configured inputs: "
        r"\['observation.state', 'observation.images.top'\]; observation keys: \['observation.state'\]\)\.$",
    ),
    (
        {"observation.state": [0.0, 1.0, 2.0, 3.0]},
        r"^Input feature 'observation.state' must be a tensor or a NumPy array; got list\.$",
    ),
    (
        {"observation.state": torch.tensor([0.0, float("nan"), 0.0, 0.0])},
        r"^Input feature 'observation.state' contains NaN or inf values\.$",
    ),
    (
        {"observation.images.top": torch.full((3, 32, 32), float("inf"))},
        r"^Input feature 'observation.images.top' contains NaN or inf values\.$",
    ),
    # an inf the normaliser would have turned into a NaN or a finite value: caught before it
    (
        {"observation.state": torch.tensor([0.0, 0.0, float("-inf"), 0.0], dtype=torch.float64)},
        r"^Input feature 'observation.state' contains NaN or inf values\.$",
    ),
    (
        {"observation.images.wrist": torch.rand(3, 32, 32)},
        r"^onestep_flow got observation features it was not trained on: \['observation.images.wrist'\]",
    ),
]


@pytest.mark.parametrize("change, message", PIPELINE_ERRORS)
def test_bad_input_through_the_pipeline_names_the_feature(pipeline, change, message):
    frame = {key: value for key, value in {**good_frame(), **change}.items() if value is not None}
    with pytest.raises(ValueError, match=message):
        act(pipeline, frame)


def test_bad_input_is_refused_before_normalisation(pipeline, monkeypatch):
    from lerobot.processor import NormalizerProcessorStep

    def fail(self, transition):
        raise AssertionError("the normaliser ran on a bad input")

    monkeypatch.setattr(NormalizerProcessorStep, "__call__", fail)
    with pytest.raises(ValueError, match="has shape"):
        act(pipeline, {**good_frame(), "observation.state": torch.zeros(7)})


@pytest.mark.parametrize(
    "convert",
    [
        lambda frame: {key: v.double() if isinstance(v, torch.Tensor) else v for key, v in frame.items()},
        lambda frame: {key: v.numpy() if isinstance(v, torch.Tensor) else v for key, v in frame.items()},
        lambda frame: {key: v.numpy().astype("float64") if isinstance(v, torch.Tensor) else v for key, v in frame.items()},
        lambda frame: {**frame, "observation.state": frame["observation.state"].long()},
        lambda frame: {**frame, "observation.state": frame["observation.state"].half()},
    ],
    ids=["float64", "numpy float32", "numpy float64", "int64 state", "float16 state"],
)
def test_float64_numpy_and_integer_state_act_as_float32(pipeline, convert):
    noise = torch.randn(1, 16, ACTION_DIM, generator=torch.Generator().manual_seed(2))
    expected = act(pipeline, good_frame(), noise=noise)
    action = act(pipeline, convert(good_frame()), noise=noise)
    assert action.dtype == torch.float32
    torch.testing.assert_close(action, expected)


def test_batched_and_windowed_inputs_pass_the_check(pipeline):
    policy, pre, _ = pipeline
    batch = {
        "observation.state": torch.randn(5, 2, STATE_DIM),
        "observation.images.top": torch.rand(5, 2, 3, 32, 32),
        "action": torch.randn(5, 16, ACTION_DIM),
        "action_is_pad": torch.zeros(5, 16, dtype=torch.bool),
    }
    out = pre(batch)  # what lerobot-train does with each training batch
    assert out["observation.state"].shape == (5, 2, STATE_DIM)
    assert policy.select_action({k: v[:, -1] for k, v in out.items() if k.startswith("observation.")}).shape == (5, ACTION_DIM)


def test_nonfinite_network_output_through_the_pipeline(pipeline):
    policy, _, _ = pipeline
    with torch.no_grad():
        policy.ema_model.ditx.head.bias.fill_(float("nan"))
    with pytest.raises(RuntimeError, match="produced a non-finite action chunk"):
        act(pipeline, good_frame())


def test_input_check_is_saved_and_loaded_with_the_preprocessor(pipeline, tmp_path):
    from lerobot_onestep.processor_onestep_flow import OneStepFlowInputCheckStep

    policy, pre, post = pipeline
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded_pre, loaded_post = make_pre_post_processors(policy.config, pretrained_path=str(tmp_path))
    checks = [step for step in loaded_pre.steps if isinstance(step, OneStepFlowInputCheckStep)]
    assert len(checks) == 1 and checks[0].get_config() == pre.steps[1].get_config()
    assert checks[0].features["observation.images.top"] == PolicyFeature(FeatureType.VISUAL, (3, 32, 32))
    with pytest.raises(ValueError, match=r"'observation.state' has shape \(7,\)"):
        act((policy, loaded_pre, loaded_post), {**good_frame(), "observation.state": torch.zeros(7)})
    noise = torch.randn(1, 16, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(
        act((policy, loaded_pre, loaded_post), good_frame(), noise=noise), act(pipeline, good_frame(), noise=noise)
    )


def test_checkpoint_saved_before_the_input_check_still_loads(pipeline, tmp_path):
    from lerobot_onestep.processor_onestep_flow import OneStepFlowInputCheckStep

    policy, pre, post = pipeline
    noise = torch.randn(1, 16, ACTION_DIM, generator=torch.Generator().manual_seed(4))
    expected = act(pipeline, good_frame(), noise=noise)
    pre.steps = [step for step in pre.steps if not isinstance(step, OneStepFlowInputCheckStep)]
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    old_pre, old_post = make_pre_post_processors(policy.config, pretrained_path=str(tmp_path))
    assert not any(isinstance(step, OneStepFlowInputCheckStep) for step in old_pre.steps)
    torch.testing.assert_close(act((policy, old_pre, old_post), good_frame(), noise=noise), expected)
