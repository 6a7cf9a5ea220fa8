"""A finished onestep_flow checkpoint as the frozen teacher of two-stage distillation.

With `OneStepFlowConfig.teacher_path`, the consistency part's target is built by this teacher instead of
the EMA of the student being trained, and the student starts from the teacher's weights: a 10-step
flow-matching checkpoint is distilled into a 1-NFE policy whose one-step target is right from the first
step (the EMA teacher of one-stage training is still learning the field it bootstraps on).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from .checkpoint import read_json
from .configuration_onestep_flow import OneStepFlowConfig

# Fields that must agree for the teacher to read the student's observation window and for its weights to
# fit the student's network (the student is initialised from them).
ARCHITECTURE_FIELDS = (
    "n_obs_steps", "horizon", "dim_model", "n_layers", "n_heads", "mlp_ratio", "timestep_embed_dim",
    "vision_backbone", "use_group_norm", "use_separate_rgb_encoder_per_camera", "crop_shape",
    "point_cloud_num_points", "use_point_cloud_color", "point_cloud_hidden_dims",
)


def _features(config: OneStepFlowConfig) -> dict[str, tuple]:
    features = {**(config.input_features or {}), **(config.output_features or {})}
    return {key: (ft.type.value if hasattr(ft.type, "value") else str(ft.type), tuple(ft.shape)) for key, ft in features.items()}


def resolve_checkpoint(path: str | Path) -> Path:
    """The checkpoint directory `path` names: a `pretrained_model` folder itself, a lerobot-train step folder
    (`checkpoints/<step>`, its `pretrained_model`) or a lerobot-train `--output_dir` (its
    `checkpoints/last/pretrained_model`, the run's last checkpoint). Anything else is returned unchanged, for
    `load_teacher_config` to refuse with the layout it expects."""
    path = Path(path).expanduser()
    for candidate in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (candidate / "config.json").is_file():
            return candidate
    return path


def load_teacher_config(path: str | Path, student: OneStepFlowConfig) -> OneStepFlowConfig:
    """The teacher checkpoint's config, checked against the student's: an onestep_flow checkpoint with the
    same features and architecture, and a target the teacher can serve. Errors name the path and the fix."""
    path = Path(path)
    config_file = path / "config.json"
    if not config_file.is_file() or not (path / "model.safetensors").is_file():
        raise FileNotFoundError(
            f"OneStepFlowConfig.teacher_path={str(path)!r}: expected a checkpoint directory with config.json "
            "and model.safetensors (a lerobot-train run's checkpoints/<step>/pretrained_model), a "
            "checkpoints/<step> folder or a lerobot-train --output_dir with checkpoints/last."
        )
    config = read_json(config_file)  # a broken file is named, with the earlier checkpoint to use
    kind = config.get("type") if isinstance(config, dict) else None
    if kind != "onestep_flow":
        raise ValueError(
            f"OneStepFlowConfig.teacher_path: {config_file} is a {kind!r} checkpoint; the teacher must be an "
            "onestep_flow checkpoint (for example one trained with --policy.objective=flow_matching)."
        )
    teacher = OneStepFlowConfig.from_pretrained(path)
    differ = [
        f"{name}: teacher {getattr(teacher, name)!r}, student {getattr(student, name)!r}"
        for name in ARCHITECTURE_FIELDS
        if getattr(teacher, name) != getattr(student, name)
    ]
    if _features(teacher) != _features(student):
        differ.append(f"features: teacher {_features(teacher)}, student {_features(student)}")
    if differ:
        raise ValueError(
            f"OneStepFlowConfig.teacher_path={str(path)!r} does not match the student: " + "; ".join(differ)
            + ". Train the student with the teacher's architecture and on the teacher's dataset."
        )
    if not teacher.uses_consistency and (queries := student.span_queries()):
        raise ValueError(
            f"OneStepFlowConfig.teacher_path={str(path)!r} is a flow-matching checkpoint (use_rcaf=False), which "
            f"never learnt span-conditioned velocities, but the student's objective={student.objective!r} queries "
            f"them: {', '.join(queries)}. Use --policy.objective=default, whose target queries the teacher at "
            "dt = 0 only."
        )
    return teacher


def teacher_state(path: str | Path, teacher: OneStepFlowConfig) -> dict[str, Tensor]:
    """The weights the teacher acts with (its EMA's when it acts with the EMA), keyed as in
    `OneStepFlowModel`'s state dict."""
    from safetensors.torch import load_file

    model_file = Path(path) / "model.safetensors"
    try:
        state = load_file(str(model_file), device="cpu")
    except Exception as err:  # truncated or corrupt
        raise ValueError(f"OneStepFlowConfig.teacher_path: could not read {model_file}: {err}") from None
    prefix = "ema_model." if teacher.use_ema_for_inference else "model."
    weights = {k.removeprefix(prefix): v for k, v in state.items() if k.startswith(prefix)}
    if not weights:
        raise ValueError(f"OneStepFlowConfig.teacher_path: {model_file} holds no '{prefix}*' weights.")
    return weights


def check_statistics(path: str | Path, dataset_stats: dict | None) -> None:
    """Refuse a teacher whose normalisation statistics differ from the student's dataset: its velocities
    live in its own normalised action space. Skipped when either side has none to compare."""
    if not dataset_stats:
        return
    from safetensors.torch import load_file

    files = sorted(Path(path).glob("policy_preprocessor_step_*normalizer*.safetensors"))
    if not files:
        return
    stats = load_file(str(files[0]))
    for key, value in stats.items():
        feature, _, stat = key.rpartition(".")
        if feature not in dataset_stats or stat not in dataset_stats[feature]:
            continue
        ours = torch.as_tensor(dataset_stats[feature][stat], dtype=value.dtype).reshape(value.shape)
        if not torch.allclose(ours, value, rtol=1e-4, atol=1e-6):
            raise ValueError(
                f"OneStepFlowConfig.teacher_path={str(path)!r} was trained with other normalisation statistics "
                f"({feature} {stat}: teacher {value.flatten()[:4].tolist()}..., this dataset "
                f"{ours.flatten()[:4].tolist()}...); distil on the teacher's own dataset."
            )
