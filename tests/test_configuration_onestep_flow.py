"""OneStepFlowConfig: the paper's defaults, the objectives, validation messages, registration and plugin discovery."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import draccus
import pytest

from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.configuration_onestep_flow import OBJECTIVES
from lerobot_onestep.errors import OneStepFlowConfigError

BASE_FIELDS = {f.name for f in dataclasses.fields(PreTrainedConfig)}


def test_registered_under_onestep_flow():
    assert PreTrainedConfig.get_choice_class("onestep_flow") is OneStepFlowConfig
    assert OneStepFlowConfig().type == "onestep_flow"


def last_line_of_fresh_interpreter(code: str) -> str:
    """Run `code` in a new Python process (nothing imported yet) and return its last output line."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


def test_lerobot_discovers_the_plugin_by_distribution_name():
    # A fresh interpreter that never imports lerobot_onestep itself: LeRobot's own plugin discovery
    # must import the distribution `lerobot_policy_onestep_flow` and so register the policy type.
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "assert 'onestep_flow' not in PreTrainedConfig.get_known_choices()\n"
        "register_third_party_plugins()\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "print(get_policy_class('onestep_flow').__name__)\n"
    )
    assert last_line_of_fresh_interpreter(code) == "OneStepFlowPolicy"


def test_defaults_are_the_papers_outside_the_objective():
    cfg = OneStepFlowConfig()
    assert (cfg.n_obs_steps, cfg.horizon) == (2, 16)
    assert (cfg.n_layers, cfg.n_heads, cfg.dim_model, cfg.timestep_embed_dim) == (12, 8, 768, 128)
    assert cfg.ema_decay == 0.9999 and cfg.num_inference_steps == 1 and cfg.push_to_hub is False
    assert cfg.vision_backbone == "resnet18" and cfg.use_group_norm and cfg.pretrained_backbone_weights is None
    assert (cfg.flow_batch_ratio, cfg.anchor_ratio, cfg.residual_clamp) == (0.75, 0.2, 5.0)
    assert (cfg.freq_weight, cfg.focal_alpha, cfg.mask_sigma) == (0.2, 2.0, 0.3)
    assert (cfg.cfm_margin, cfg.cfm_weight) == (0.4, 0.1)
    assert cfg.use_rcaf and cfg.use_dtfc and cfg.use_cfm and cfg.objective == "default"
    # The paper's 5e-5 for its 768-wide DiTX, from the size rule.
    assert cfg.optimizer_lr is None and cfg.peak_lr == 5e-5
    optimizer = cfg.get_optimizer_preset()
    assert type(optimizer).__name__ == "AdamWConfig"
    assert (optimizer.lr, optimizer.betas, optimizer.eps, optimizer.grad_clip_norm) == (5e-5, (0.95, 0.999), 1e-8, 10.0)
    assert cfg.get_scheduler_preset().peak_lr == 5e-5


def test_config_is_lerobot_sized():
    # LeRobot's largest policy configs declare 37-39 fields; ours at most 45, each documented in Args:.
    own = list(OneStepFlowConfig.__annotations__)  # every field the class declares, redeclared base fields too
    assert len(own) <= 45, own
    assert set(own) >= {f.name for f in dataclasses.fields(OneStepFlowConfig)} - BASE_FIELDS
    doc = OneStepFlowConfig.__doc__
    undocumented = [name for name in own if f"        {name}:" not in doc and name != "push_to_hub"]
    assert not undocumented, undocumented


def test_learning_rate_rule_follows_the_model_width_and_an_explicit_value_wins():
    assert OneStepFlowConfig(dim_model=128, n_heads=4).peak_lr == 5e-4  # the benchmark's bench size
    assert OneStepFlowConfig.cpu_preset().peak_lr == 5e-4  # 256 wide
    assert OneStepFlowConfig(dim_model=512).peak_lr == 5e-5
    cfg = OneStepFlowConfig(dim_model=128, n_heads=4, optimizer_lr=1e-3)
    assert cfg.peak_lr == 1e-3 and cfg.get_optimizer_preset().lr == 1e-3 and cfg.get_scheduler_preset().peak_lr == 1e-3


def test_paper_objective_is_one_flag_with_the_papers_target_and_schedule():
    paper = OneStepFlowConfig(objective="paper")
    recipe = paper.recipe
    assert (recipe.target, recipe.anchor, recipe.form, recipe.tail) == ("rcaf", "data", "residual", "span")
    assert paper.tail_steps == 2  # N = 2
    assert (recipe.query_fraction, recipe.consistency_loss, recipe.warmup_steps) == (0.0, "l2", 0)
    assert not paper.uses_energy and paper.span_queries()
    assert type(paper.get_scheduler_preset()).__name__ == "CosineDecayWithWarmupSchedulerConfig"
    assert paper.get_scheduler_preset().num_decay_steps == 100_000
    # Ablation switches apply on top of it.
    assert not OneStepFlowConfig(objective="paper", use_dtfc=False).uses_dtfc
    # Through the command line, as lerobot-train parses it.
    parsed = draccus.parse(OneStepFlowConfig, args=["--objective=paper", "--use_cfm=false"])
    assert parsed.objective == "paper" and parsed.use_cfm is False and parsed.uses_consistency


def test_default_objective_is_the_distillation_target_with_absolute_error_a_warm_up_and_the_energy_score():
    cfg = OneStepFlowConfig()
    recipe = cfg.recipe
    assert (recipe.anchor, recipe.form, recipe.tail, cfg.tail_steps) == ("model", "direct", "instantaneous", 9)
    assert (recipe.query_fraction, recipe.consistency_loss, recipe.warmup_steps) == (0.25, "l1", 500)
    assert (recipe.energy_weight, recipe.energy_draws) == (1.0, 8) and cfg.uses_energy
    # It queries the teacher at dt = 0 only, so a flow-matching checkpoint can teach it (two-stage distillation).
    assert cfg.span_queries() == []
    assert type(cfg.get_scheduler_preset()).__name__ == "WarmupStableDecaySchedulerConfig"
    assert OneStepFlowConfig(recursive_steps=4).tail_steps == 4


def test_flow_matching_and_maniflow_objectives():
    fm = OneStepFlowConfig(objective="flow_matching")
    assert not (fm.uses_consistency or fm.uses_dtfc or fm.uses_cfm or fm.uses_energy)
    assert fm.min_batch_size() == 1
    maniflow = OneStepFlowConfig(objective="maniflow")
    assert maniflow.uses_consistency and not maniflow.uses_energy and maniflow.span_queries()
    # Every objective but the default leaves the energy score off.
    assert [name for name, o in OBJECTIVES.items() if o.energy_weight > 0] == ["default"]
    # Switching the consistency part off is plain flow matching on the flow part, for every objective.
    assert not OneStepFlowConfig(use_rcaf=False).uses_energy


def test_cpu_preset_changes_size_only():
    cpu = OneStepFlowConfig.cpu_preset()
    assert (cpu.n_layers, cpu.n_heads, cpu.dim_model) == (4, 4, 256)
    assert cpu.anchor_ratio == OneStepFlowConfig().anchor_ratio and cpu.objective == "default"


def test_delta_indices():
    cfg = OneStepFlowConfig(n_obs_steps=2, horizon=16)
    assert cfg.observation_delta_indices == [-1, 0]
    assert cfg.action_delta_indices == list(range(16))
    assert cfg.reward_delta_indices is None


@pytest.mark.parametrize(
    "field, value",
    [
        ("anchor_ratio", 0.0),
        ("anchor_ratio", 1.0),
        ("anchor_ratio", -0.2),
        ("objective", "meanflow"),
        ("objective", "Paper"),
        ("recursive_steps", 0),
        ("recursive_steps", 2.5),
        ("residual_clamp", 0.0),
        ("residual_clamp", -1.0),
        ("flow_batch_ratio", 0.0),
        ("flow_batch_ratio", 1.0),
        ("n_action_steps", 17),
        ("n_heads", 7),
        ("num_inference_steps", 0),
        ("ema_decay", 1.0),
        ("mask_sigma", 0.0),
        ("focal_alpha", -1.0),
        ("cfm_margin", -0.1),
        ("cfm_weight", -0.1),
        ("freq_weight", float("nan")),
        ("freq_warmup_steps", -1),
        ("dt_min", 0.0),
        ("dropout", 1.0),
        ("horizon", 0),
        ("n_obs_steps", 0),
        ("mlp_ratio", 0.0),
        ("timestep_embed_dim", 127),
        ("vision_backbone", "vit_b_16"),
        ("pretrained_backbone_weights", "imagenet"),
        ("crop_shape", (0, 10)),
        ("crop_shape", (10,)),
        ("on_nonfinite_action", "ignore"),
        ("noise_scale", -0.1),
        ("noise_scale", float("inf")),
        ("optimizer_lr", float("nan")),
        ("optimizer_lr", 0.0),
        ("optimizer_lr", -1e-4),
        ("optimizer_weight_decay", -1.0),
        ("scheduler_warmup_steps", -1),
        ("scheduler_warmup_steps", 1.5),
        ("point_cloud_num_points", 0),
        ("point_cloud_hidden_dims", ()),
        ("point_cloud_hidden_dims", (64, 0)),
        ("point_cloud_center", (0.0, 0.5)),
        ("point_cloud_center", (0.0, float("inf"), 0.0)),
        ("point_cloud_scale", 0.0),
        # Booleans must be booleans: the string "false" is truthy and would silently switch the term on.
        ("use_rcaf", "false"),
        ("use_dtfc", 0),
        ("use_cfm", "no"),
        ("use_ema_for_inference", "true"),
        ("use_group_norm", 1),
        ("use_separate_rgb_encoder_per_camera", "yes"),
        ("use_point_cloud_color", "yes"),
        ("push_to_hub", "false"),
        ("teacher_path", ""),
    ],
)
def test_invalid_values_name_field_and_value(field, value):
    with pytest.raises(OneStepFlowConfigError) as err:
        OneStepFlowConfig(**{field: value})
    assert f"OneStepFlowConfig.{field}" in str(err.value)
    assert repr(value) in str(err.value) or str(value) in str(err.value)


def test_the_spatial_softmax_encoder_is_a_backbone_without_pretrained_weights():
    assert OneStepFlowConfig(vision_backbone="spatial_softmax").vision_backbone == "spatial_softmax"
    with pytest.raises(OneStepFlowConfigError, match="OneStepFlowConfig.pretrained_backbone_weights="):
        OneStepFlowConfig(vision_backbone="spatial_softmax", pretrained_backbone_weights="ResNet18_Weights.IMAGENET1K_V1")


def test_teacher_path_needs_a_consistency_part():
    assert OneStepFlowConfig(teacher_path="outputs/train/fm").teacher_path == "outputs/train/fm"
    for overrides in ({"objective": "flow_matching"}, {"use_rcaf": False}):
        with pytest.raises(OneStepFlowConfigError, match="OneStepFlowConfig.teacher_path='outputs/train/fm'"):
            OneStepFlowConfig(teacher_path="outputs/train/fm", **overrides)


def test_validate_features_requires_action_and_an_input():
    cfg = OneStepFlowConfig(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,))})
    with pytest.raises(ValueError, match="'action' output feature"):
        cfg.validate_features()
    cfg = OneStepFlowConfig(output_features={"action": PolicyFeature(FeatureType.ACTION, (3,))})
    with pytest.raises(ValueError, match="at least one of"):
        cfg.validate_features()


def test_validate_features_rejects_mismatched_cameras_and_oversized_crop():
    base = {"output_features": {"action": PolicyFeature(FeatureType.ACTION, (3,))}}
    cfg = OneStepFlowConfig(
        input_features={
            "observation.images.a": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.images.b": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        },
        **base,
    )
    with pytest.raises(ValueError, match="share one shape"):
        cfg.validate_features()
    cfg = OneStepFlowConfig(
        input_features={"observation.images.a": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
        crop_shape=(40, 40),
        **base,
    )
    with pytest.raises(ValueError, match="crop_shape"):
        cfg.validate_features()


def test_min_batch_size():
    assert OneStepFlowConfig().min_batch_size() == 3  # round(3 * 0.75) = 2 flow + 1 consistency
    assert OneStepFlowConfig(use_rcaf=False).min_batch_size() == 2  # CFM's in-batch negatives
    assert OneStepFlowConfig(use_rcaf=False, use_cfm=False, use_dtfc=False).min_batch_size() == 1


def test_plugin_discovery_registers_the_benchmark_env_type():
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "register_third_party_plugins()\n"
        "print('onestep_metaworld' in EnvConfig.get_known_choices())\n"
    )
    assert last_line_of_fresh_interpreter(code) == "True"


def point_cloud_config(shape=(512, 3), feature_type=FeatureType.STATE, **overrides) -> OneStepFlowConfig:
    return OneStepFlowConfig(
        input_features={"observation.point_cloud": PolicyFeature(feature_type, shape)},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (3,))},
        **overrides,
    )


def test_point_cloud_defaults_are_dp3s():
    cfg = OneStepFlowConfig()
    assert (cfg.point_cloud_num_points, cfg.use_point_cloud_color) == (512, False)
    assert cfg.point_cloud_hidden_dims == (64, 128, 256)
    assert (cfg.point_cloud_center, cfg.point_cloud_scale) == ((0.0, 0.0, 0.0), 1.0)


def test_a_point_cloud_is_a_valid_input_on_its_own_and_not_the_robot_state():
    for shape in ((512, 3), (512, 6)):
        cfg = point_cloud_config(shape)
        cfg.validate_features()
        assert cfg.point_cloud_feature.shape == shape
        assert cfg.robot_state_feature is None
    # next to the robot state, the state stays the flat vector
    cfg = point_cloud_config(point_cloud_num_points=64, shape=(64, 3))
    cfg.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (4,))
    cfg.validate_features()
    assert cfg.robot_state_feature.shape == (4,)


@pytest.mark.parametrize(
    "shape, overrides, message",
    [
        ((512, 4), {}, r"must have shape \(num_points, 3\) .* got \(512, 4\)"),
        ((512,), {}, r"must have shape \(num_points, 3\)"),
        ((256, 3), {}, r"has 256 points .*\.point_cloud_num_points=512"),
        ((512, 3), {"use_point_cloud_color": True}, r"use_point_cloud_color=True needs a \(num_points, 6\)"),
    ],
)
def test_validate_features_rejects_bad_point_clouds(shape, overrides, message):
    with pytest.raises(ValueError, match=message):
        point_cloud_config(shape, **overrides).validate_features()


def test_validate_features_rejects_a_point_cloud_typed_as_environment_state():
    with pytest.raises(ValueError, match="must be a STATE feature"):
        point_cloud_config((512, 3), feature_type=FeatureType.ENV).validate_features()
