"""OneStepFlowConfig: the paper's defaults and the measured departures, validation messages, registration and plugin discovery."""

from __future__ import annotations

import subprocess
import sys

import pytest

from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.configuration_onestep_flow import (
    DEFAULT_OBJECTIVE,
    DISTILL_L1_OBJECTIVE,
    DISTILL_OBJECTIVE,
    MEANFLOW_OBJECTIVE,
    PAPER_OBJECTIVE,
)
from lerobot_onestep.errors import OneStepFlowConfigError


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


def test_defaults_are_the_papers_outside_the_departures():
    cfg = OneStepFlowConfig()
    assert (cfg.n_obs_steps, cfg.horizon) == (2, 16)
    assert (cfg.n_layers, cfg.n_heads, cfg.dim_model, cfg.timestep_embed_dim) == (12, 8, 768, 128)
    assert cfg.optimizer_lr == 5e-5 and cfg.ema_decay == 0.9999
    assert cfg.num_inference_steps == 1
    assert cfg.push_to_hub is False
    assert cfg.vision_backbone == "resnet18" and cfg.use_group_norm and cfg.pretrained_backbone_weights is None
    assert (cfg.flow_batch_ratio, cfg.anchor_ratio, cfg.residual_clamp) == (0.75, 0.2, 5.0)
    assert (cfg.freq_weight, cfg.focal_alpha, cfg.mask_sigma) == (0.2, 2.0, 0.3)
    assert (cfg.cfm_margin, cfg.cfm_weight) == (0.4, 0.1)
    assert cfg.use_rcaf and cfg.use_dtfc and cfg.use_cfm and cfg.consistency_target == "rcaf"
    assert cfg.get_optimizer_preset().lr == 5e-5
    assert type(cfg.get_optimizer_preset()).__name__ == "AdamWConfig"
    assert cfg.get_scheduler_preset().peak_lr == cfg.optimizer_lr


def test_paper_preset_is_the_papers_objective_and_schedule():
    paper = OneStepFlowConfig.paper_preset()
    assert (paper.rcaf_anchor, paper.rcaf_form, paper.rcaf_tail, paper.recursive_steps) == ("data", "residual", "span", 2)
    assert (paper.rcaf_query_fraction, paper.consistency_loss, paper.scheduler_type) == (0.0, "l2", "cosine")
    assert (paper.anchor_ratio, paper.residual_clamp, paper.flow_batch_ratio) == (0.2, 5.0, 0.75)
    assert type(paper.get_scheduler_preset()).__name__ == "CosineDecayWithWarmupSchedulerConfig"
    assert paper.consistency_warmup_steps == 0
    # The defaults depart from it in the schedule and in the consistency target's fields (DEFAULT_OBJECTIVE)
    # and nowhere else; overrides still apply.
    default = OneStepFlowConfig()
    departures = {f for f in PAPER_OBJECTIVE if getattr(default, f) != getattr(paper, f)}
    assert departures == {"scheduler_type", *(f for f in DEFAULT_OBJECTIVE if f in PAPER_OBJECTIVE)}
    # The default's other fields shape the energy term only, which the paper's recipe leaves off.
    assert set(DEFAULT_OBJECTIVE) - set(PAPER_OBJECTIVE) == {"energy_reference", "energy_draws"}
    assert paper.energy_weight == 0 and not paper.uses_energy
    assert OneStepFlowConfig.paper_preset(n_layers=2).n_layers == 2


def test_cpu_preset_changes_size_only():
    cpu = OneStepFlowConfig.cpu_preset()
    assert (cpu.n_layers, cpu.n_heads, cpu.dim_model) == (4, 4, 256)
    assert cpu.anchor_ratio == OneStepFlowConfig().anchor_ratio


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
        ("rcaf_anchor", "teacher"),
        ("rcaf_form", "closed_form"),
        ("rcaf_tail", "long"),
        ("rcaf_anchor_warmup_steps", -1),
        ("rcaf_query_fraction", 1.5),
        ("rcaf_query_fraction", -0.1),
        ("cfm_negatives", "random"),
        ("anchor_ratio", -0.2),
        ("recursive_steps", 0),
        ("residual_clamp", 0.0),
        ("residual_clamp", -1.0),
        ("flow_batch_ratio", 0.0),
        ("flow_batch_ratio", 1.0),
        ("n_action_steps", 17),
        ("n_heads", 7),
        ("num_inference_steps", 0),
        ("ema_decay", 1.0),
        ("consistency_target", "shortcut"),
        ("consistency_loss", "huber"),
        ("mask_sigma", 0.0),
        ("focal_alpha", -1.0),
        ("cfm_margin", -0.1),
        ("dt_min", 0.0),
        ("dropout", 1.0),
        ("horizon", 0),
        ("timestep_embed_dim", 127),
        ("vision_backbone", "vit_b_16"),
        ("pretrained_backbone_weights", "imagenet"),
        ("crop_shape", (0, 10)),
        ("on_nonfinite_action", "ignore"),
        ("noise_scale", -0.1),
        ("noise_scale", float("inf")),
        ("episode_noise", "yes"),
        ("energy_weight", -0.5),
        ("energy_weight", float("nan")),
        ("energy_draws", 1),
        ("energy_draws", 2.5),
        ("energy_power", 0.0),
        ("energy_power", 2.0),
        ("energy_power", float("nan")),
        ("energy_start_step", -1),
        ("energy_start_step", 2.5),
        ("energy_reference", "demos"),
        ("optimizer_lr", float("nan")),
        ("point_cloud_encoder", "pointnet"),
        ("point_cloud_num_points", 0),
        ("use_point_cloud_color", "yes"),
        ("point_cloud_hidden_dims", ()),
        ("point_cloud_hidden_dims", (64, 0)),
        ("point_cloud_center", (0.0, 0.5)),
        ("point_cloud_center", (0.0, float("inf"), 0.0)),
        ("point_cloud_scale", 0.0),
        ("teacher_freeze_step", -1),
        ("teacher_freeze_step", 2.5),
        ("teacher_freeze_step", True),
    ],
)
def test_invalid_values_name_field_and_value(field, value):
    with pytest.raises(OneStepFlowConfigError) as err:
        OneStepFlowConfig(**{field: value})
    assert f"OneStepFlowConfig.{field}" in str(err.value)
    assert repr(value) in str(err.value) or str(value) in str(err.value)


def test_consistency_loss_l1_is_refused_with_meanflow():
    assert OneStepFlowConfig(consistency_loss="l1").consistency_loss == "l1"
    assert OneStepFlowConfig.paper_preset().consistency_loss == "l2"  # the paper's Eq. 6
    with pytest.raises(OneStepFlowConfigError, match="consistency_loss='l1'.*meanflow"):
        OneStepFlowConfig(consistency_loss="l1", consistency_target="meanflow")
    # The default is l1, so MeanFlow alone is refused with a message that names the fix.
    with pytest.raises(OneStepFlowConfigError, match="set --policy.consistency_loss=l2"):
        OneStepFlowConfig(consistency_target="meanflow")
    assert OneStepFlowConfig(consistency_target="meanflow", consistency_loss="l2").consistency_loss == "l2"


def test_energy_term_is_on_by_default_against_the_data_and_trains_with_the_rcaf_target_only():
    cfg = OneStepFlowConfig()
    assert (cfg.energy_weight, cfg.energy_draws, cfg.energy_power, cfg.energy_start_step) == (1.0, 8, 1.0, 0)
    assert cfg.energy_reference == "data" and cfg.uses_energy
    assert OneStepFlowConfig(energy_draws=4).energy_draws == 4
    assert not OneStepFlowConfig(energy_weight=0.0).uses_energy
    # Plain flow matching and the other consistency targets train without it, whatever the weight, and are
    # not refused for the default's weight.
    assert not OneStepFlowConfig(consistency_target="maniflow").uses_energy
    assert not OneStepFlowConfig(use_rcaf=False, use_dtfc=False, use_cfm=False).uses_energy
    assert not OneStepFlowConfig(energy_weight=2.0, consistency_target="meanflow", consistency_loss="l2").uses_energy
    # Every named recipe but the default's keeps it off.
    for recipe in (PAPER_OBJECTIVE, DISTILL_OBJECTIVE, DISTILL_L1_OBJECTIVE, MEANFLOW_OBJECTIVE):
        assert not OneStepFlowConfig(**recipe).uses_energy


def test_default_objective_is_the_distillation_recipe_with_absolute_error_a_warm_up_and_the_energy_score():
    cfg = OneStepFlowConfig()
    assert {f: getattr(cfg, f) for f in DEFAULT_OBJECTIVE} == DEFAULT_OBJECTIVE
    assert {f: v for f, v in DISTILL_L1_OBJECTIVE.items() if DISTILL_OBJECTIVE.get(f) != v} == {
        "consistency_loss": "l1", "consistency_warmup_steps": 500
    }
    assert {f: v for f, v in DEFAULT_OBJECTIVE.items() if DISTILL_L1_OBJECTIVE.get(f) != v} == {
        "energy_weight": 1.0, "energy_reference": "data", "energy_draws": 8
    }
    assert (cfg.rcaf_anchor, cfg.rcaf_form, cfg.rcaf_tail, cfg.recursive_steps) == ("model", "direct", "instantaneous", 9)
    assert cfg.rcaf_query_fraction == 0.25 and cfg.teacher_path is None and cfg.consistency_target == "rcaf"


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
    assert (cfg.point_cloud_encoder, cfg.point_cloud_num_points, cfg.use_point_cloud_color) == ("dp3", 512, False)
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


def test_paper_preset_has_the_papers_rcaf_target_and_the_default_its_cfm_negatives():
    paper = OneStepFlowConfig.paper_preset()
    assert (paper.rcaf_anchor, paper.rcaf_form, paper.rcaf_query_fraction, paper.cfm_negatives) == (
        "data", "residual", 0.0, "rolled_target"
    )
    assert OneStepFlowConfig().cfm_negatives == "rolled_target"


def test_teacher_freeze_step_needs_the_consistency_part_and_no_teacher_checkpoint():
    assert OneStepFlowConfig().teacher_freeze_step == 0  # off: the default trains one stage
    assert OneStepFlowConfig(teacher_freeze_step=5000).teacher_freeze_step == 5000
    with pytest.raises(OneStepFlowConfigError, match="teacher_freeze_step.*use_rcaf=True"):
        OneStepFlowConfig(teacher_freeze_step=10, use_rcaf=False)
    with pytest.raises(OneStepFlowConfigError, match="teacher_freeze_step.*teacher_path is None"):
        OneStepFlowConfig(teacher_freeze_step=10, teacher_path="outputs/train/fm")
    # The EMA learnt no spans before the freeze: a target that queries them is refused, naming the settings.
    for fields, named in (({"rcaf_tail": "span"}, "rcaf_tail='span'"), ({"rcaf_form": "residual"}, "residual"),
                          ({"consistency_target": "maniflow", "consistency_loss": "l2"}, "maniflow")):
        with pytest.raises(OneStepFlowConfigError, match=f"teacher_freeze_step.*{named}"):
            OneStepFlowConfig(teacher_freeze_step=10, **fields)
    with pytest.raises(OneStepFlowConfigError, match="teacher_freeze_step"):
        OneStepFlowConfig.paper_preset(teacher_freeze_step=10)
