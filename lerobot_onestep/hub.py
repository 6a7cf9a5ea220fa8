"""The Hugging Face Hub model card of an `onestep_flow` checkpoint, built offline.

`OneStepFlowPolicy.generate_model_card` (called by LeRobot's `push_model_to_hub`) delegates here. The
card is assembled from the config, the training config and the dataset metadata only: no template is
fetched and `ModelCard.validate()` (which posts the card to the Hub) is never called, so a card can be
built and tested without network access.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from huggingface_hub import ModelCard, ModelCardData
from lerobot import __version__ as lerobot_version

from . import __version__ as plugin_version
from .configuration_onestep_flow import OneStepFlowConfig
from .pointcloud import OBS_POINT_CLOUD

if TYPE_CHECKING:
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

DEFAULT_LICENSE = "apache-2.0"
BASE_TAGS = ("lerobot", "onestep_flow", "robotics")
DISTRIBUTION = "lerobot_policy_onestep_flow"

PAPER_TITLE = (
    "High-Fidelity One-Step Generative Visuomotor Policy via Recursive Correction, Frequency Consistency, "
    "and Contrastive Flow Matching"
)
PAPER_AUTHORS = ("Yuran Chen", "Xinye Cai", "Zhonglin Gong", "Yang Huang")
# The preprint carries no arXiv identifier or year, so the entry gives neither.
PAPER_BIBTEX = f"""@misc{{chen_onestep_visuomotor_policy,
  title  = {{{PAPER_TITLE}}},
  author = {{Chen, Yuran and Cai, Xinye and Gong, Zhonglin and Huang, Yang}},
  note   = {{Preprint}}
}}"""

# The card does not embed the project's reference figures: docs/bench_results is not in the wheel, and a
# card written from a wheel and one written from a checkout must say the same. It says where they are.
REFERENCE_FIGURES = (
    "Reference figures for the method, measured on the package's benchmark setups (not on this checkpoint), "
    "are in the lerobot-onestep repository's `docs/benchmarks.md`, each table beside the `lerobot-onestep "
    "bench` command that produced it and the JSON it wrote (`docs/bench_results/`). They are not part of the "
    "installed package."
)
MAX_BENCH_ROWS = 60
NO_BENCHMARKS = "No benchmark figures recorded for this checkpoint."


def make_model_card(
    config: OneStepFlowConfig,
    dataset_repo_id: str | None,
    *,
    license: str | None = None,
    tags: Sequence[str] | None = None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta: LeRobotDatasetMetadata | None = None,
    benchmarks: Mapping[str, Any] | None = None,
) -> ModelCard:
    """Build the Hub model card of a checkpoint: method, configuration, data, benchmarks, usage, citation.

    Args:
        config: The checkpoint's policy config.
        dataset_repo_id: The training dataset's repo id (None when unknown).
        license: SPDX-style license id of the weights; apache-2.0 when None.
        tags: Extra Hub tags, added after "lerobot", "onestep_flow" and "robotics".
        cfg: The training run's `TrainPipelineConfig` (steps, batch size, seed, optimizer), if known.
        dataset_meta: The training dataset's metadata (episodes, frames, fps, tasks), if known.
        benchmarks: Figures measured on this checkpoint, e.g. {"push-v3 success (1 NFE)": 0.82}; nested
            mappings are flattened. When None, the results of `lerobot-onestep bench` shipped with the
            package are shown as reference figures of the method (clearly labelled as not measured on
            this checkpoint), or the card says that no figures were recorded.
    """
    card_data = ModelCardData(
        license=license or DEFAULT_LICENSE,
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=list(dict.fromkeys([*BASE_TAGS, *(tags or [])])),
        datasets=[dataset_repo_id] if dataset_repo_id else None,
        model_name=config.type,
    )
    sections = [
        _title_section(config),
        _method_section(config),
        _configuration_section(config),
        _training_data_section(config, dataset_repo_id, cfg, dataset_meta),
        _benchmark_section(benchmarks),
        _usage_section(config, dataset_meta),
        _citation_section(),
    ]
    body = "\n\n".join(section.strip() for section in sections)
    return ModelCard(f"---\n{card_data.to_yaml()}\n---\n\n{body}\n")


# ========= sections =========


def _title_section(config: OneStepFlowConfig) -> str:
    name = config.repo_id or "onestep_flow policy"
    return f"""
# {name}

A one-step (1 NFE) generative visuomotor policy (`onestep_flow`) trained with
[LeRobot](https://github.com/huggingface/lerobot) and the `{DISTRIBUTION}` plugin.
"""


def _method_section(config: OneStepFlowConfig) -> str:
    switches = {"RCAF": config.use_rcaf, "DTFC": config.use_dtfc, "CFM": config.use_cfm}
    off = [name for name, on in switches.items() if not on]
    disabled = f", with {' and '.join(off)} disabled" if off else ""
    if config.objective == "flow_matching" or not any(switches.values()):
        objective = (
            "This checkpoint was trained with **plain conditional flow matching** (`objective=flow_matching`), "
            "the multi-step baseline of the paper's ablation, not the one-step objective."
        )
    elif config.objective == "maniflow":
        objective = (
            "This checkpoint was trained with **ManiFlow's consistency target instead of RCAF** "
            f"(`objective=maniflow`, the baseline the paper compares against){disabled}."
        )
    elif config.objective == "paper":
        objective = f"This checkpoint was trained with **the paper's objective** as written (`objective=paper`){disabled}."
    else:
        objective = (
            "This checkpoint was trained with the plugin's **default objective** (`objective=default`: measured "
            f"departures from the paper, see the plugin's docs/method.md){disabled}."
        )
    if config.uses_consistency and config.teacher_path is not None:
        objective += (
            " Its consistency target came from a finished checkpoint, frozen (two-stage distillation, "
            "`teacher_path`, not in the paper), instead of the EMA."
        )
    if config.num_inference_steps == 1:
        span = 1 if config.uses_consistency else 0  # a model never trained on spans is queried at dt = 0
        inference = f"It acts with **one network call per action chunk**: `x1 = x0 + v(x0, t=0, dt={span}, c)`."
    else:
        inference = (
            f"It is configured to act with {config.num_inference_steps} Euler steps "
            f"({config.num_inference_steps} network calls per action chunk); set "
            "`--policy.num_inference_steps=1` for the method's one-step mode."
        )
    return f"""
## Method

The policy follows the preprint *{PAPER_TITLE}* ({", ".join(PAPER_AUTHORS)}). A DiTX flow transformer
(adaLN-Zero conditioning on the time `t` and the span `dt`, cross-attention to observation tokens) is
trained so that a single Euler step from Gaussian noise gives the whole action chunk. Each batch is split
into a flow part and a consistency part, with an EMA copy of the network as teacher:

- **RCAF** (Recursive Consistent Action Flow): {_rcaf_description(config)}
- **DTFC** (Dual-Timestep Frequency Consistency): a focal, timestep-masked DCT-II spectral consistency
  between the velocities at two timesteps of the same path keeps high-frequency motion detail.
- **CFM** (Contrastive Flow Matching): flow matching plus a margin hinge pushing each prediction away
  from another sample's target, which keeps distinct action modes apart.

{objective} {inference}
"""


def _rcaf_description(config: OneStepFlowConfig) -> str:
    """What this checkpoint's consistency part regressed onto, in the model card's words."""
    recipe = config.recipe
    if recipe.target == "maniflow":
        return "here replaced by ManiFlow's consistency-flow target (`objective=maniflow`), regressed with squared error."
    if config.objective == "paper" or recipe.target != "rcaf":
        return (
            "the span-conditioned velocity is trained towards the paper's target, built by the teacher from a "
            "long-span prediction, an anchor step along the straight-line velocity and a "
            f"{config.tail_steps}-step recursive tail, with a clamped residual correction, regressed with squared "
            "error (Eq. 6)."
        )
    return (
        "in its distillation form (a departure from the paper): the span-conditioned velocity is trained towards "
        f"{config.tail_steps + 1} Euler steps of the teacher's own instantaneous velocity over the span (an anchor "
        "step and the recursive tail), so that the one-step map distills the flow part's multi-step sampler, "
        f"regressed with absolute error after a {recipe.warmup_steps}-step warm-up from the straight-line velocity "
        f"`x1 - x0`. Its one-step chunks from {recipe.energy_draws} noise draws per observation are also scored "
        "against the demonstrated chunk by an energy score, so that the one-step map keeps the demonstrations' "
        "share of each route."
    )


def _configuration_section(config: OneStepFlowConfig) -> str:
    # (config field, the paper's symbol or "") for the fields that define the model and the objective.
    fields = [
        ("n_obs_steps", ""), ("horizon", "H"), ("n_action_steps", ""), ("num_inference_steps", "NFE"),
        ("use_ema_for_inference", ""), ("objective", ""), ("use_rcaf", ""), ("use_dtfc", ""), ("use_cfm", ""),
        ("flow_batch_ratio", "r_flow"), ("dt_min", ""), ("anchor_ratio", "rho"), ("tail_steps", "N"),
        ("residual_clamp", "gamma"), ("freq_weight", "lambda_freq"),
        ("freq_warmup_steps", "E_warmup"), ("focal_alpha", "alpha"), ("mask_sigma", "sigma"),
        ("cfm_margin", "m"), ("cfm_weight", "lambda_CFM"), ("ema_decay", "beta"),
    ]
    size = (
        f"DiTX: {config.n_layers} layers (`n_layers`), {config.n_heads} heads (`n_heads`), width "
        f"{config.dim_model} (`dim_model`), MLP ratio {config.mlp_ratio}, timestep embedding "
        f"{config.timestep_embed_dim}"
    )
    rows = [("model size", size)]
    if config.image_features:
        weights = config.pretrained_backbone_weights or "trained from scratch"
        rows.append(("vision backbone", f"{config.vision_backbone} ({weights}), GroupNorm: {config.use_group_norm}"))
    rows += [(f"`{name}`" + (f" ({symbol})" if symbol else ""), getattr(config, name)) for name, symbol in fields]
    features = [
        (f"`{key}`", ft.type.value, f"`{tuple(ft.shape)}`")
        for key, ft in {**(config.input_features or {}), **(config.output_features or {})}.items()
    ]
    lines = [
        "## Configuration",
        "",
        "The fields that define the model and the objective (all of them are in `config.json`):",
        "",
        _table(("setting", "value"), rows),
    ]
    if features:
        lines += ["", "Features:", "", _table(("feature", "type", "shape"), features)]
    return "\n".join(lines)


def _training_data_section(
    config: OneStepFlowConfig,
    dataset_repo_id: str | None,
    cfg: TrainPipelineConfig | None,
    dataset_meta: LeRobotDatasetMetadata | None,
) -> str:
    lines = ["## Training data", ""]
    if dataset_repo_id:
        lines.append(f"- Dataset: [`{dataset_repo_id}`](https://huggingface.co/datasets/{dataset_repo_id})")
    else:
        lines.append("- Dataset: not recorded")
    if dataset_meta is not None:
        lines.append(f"- Episodes: {dataset_meta.total_episodes}")
        lines.append(f"- Frames: {dataset_meta.total_frames}")
        lines.append(f"- Frame rate: {dataset_meta.fps} FPS")
        if dataset_meta.robot_type:
            lines.append(f"- Robot type: `{dataset_meta.robot_type}`")
        tasks = _dataset_tasks(dataset_meta)
        if tasks:
            shown = ", ".join(f'"{task}"' for task in tasks[:10])
            lines.append(f"- Tasks: {shown}" + (f" (+{len(tasks) - 10} more)" if len(tasks) > 10 else ""))
    if cfg is not None:
        lines.append(f"- Training steps: {cfg.steps}")
        lines.append(f"- Batch size: {cfg.batch_size}")
        if cfg.seed is not None:
            lines.append(f"- Seed: {cfg.seed}")
        if cfg.optimizer is not None:
            lines.append(f"- Optimizer: {cfg.optimizer.type}, learning rate {cfg.optimizer.lr}")
        elif cfg.use_policy_training_preset:
            lines.append(f"- Optimizer: the policy's preset, AdamW, learning rate {config.peak_lr}")
    else:
        lines.append("- Training steps and batch size: not recorded")
    lines.append(f"- Software: lerobot {lerobot_version}, {DISTRIBUTION} {plugin_version}")
    return "\n".join(lines)


def _benchmark_section(benchmarks: Mapping[str, Any] | None) -> str:
    if benchmarks:
        rows = _figures(benchmarks)
        return "\n".join(["## Benchmarks", "", "Figures measured on this checkpoint:", "", _figure_table(rows)])
    return "\n".join(["## Benchmarks", "", NO_BENCHMARKS, "", REFERENCE_FIGURES])


def _usage_section(config: OneStepFlowConfig, dataset_meta: LeRobotDatasetMetadata | None) -> str:
    repo_id = config.repo_id or "<hf_user>/<policy_repo_id>"
    robot_type = (dataset_meta.robot_type if dataset_meta is not None else None) or "<your_robot_type>"
    tasks = _dataset_tasks(dataset_meta)
    task = tasks[0] if tasks else "<your_task_description>"
    cameras = [key.removeprefix("observation.images.") for key in config.image_features]
    camera_flag = ""
    camera_note = ""
    if cameras:
        spec = ", ".join(f"{name}: {{type: opencv, index_or_path: <index>, width: 640, height: 480, fps: 30}}" for name in cameras)
        camera_flag = f'  --robot.cameras="{{ {spec} }}" \\\n'
        camera_note = f" (with the cameras the policy was trained on: {', '.join(f'`{c}`' for c in cameras)})"
    observation = "".join(
        f'    "{key}": torch.zeros({", ".join(map(str, ft.shape))}),{_feature_comment(key, ft)}\n'
        for key, ft in (config.input_features or {}).items()
    )
    action_dim = config.action_feature.shape[0] if config.action_feature is not None else "action_dim"
    return f"""
## How to use

`onestep_flow` is a LeRobot plugin policy: install the plugin next to LeRobot and LeRobot's own commands
find it.

```bash
pip install {DISTRIBUTION}   # or `pip install -e .` in a checkout of the plugin
```

Run it on a robot{camera_note}:

```bash
lerobot-rollout \\
  --strategy.type=base \\
  --robot.type={robot_type} \\
  --robot.port=<your_robot_port> \\
{camera_flag}  --policy.path={repo_id} \\
  --task="{task}" \\
  --duration=60
```

Load it in Python (importing `lerobot_onestep` registers the policy with LeRobot; LeRobot's commands
do it themselves):

```python
import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_onestep import OneStepFlowPolicy

policy = OneStepFlowPolicy.from_pretrained("{repo_id}")  # add revision="..." to pin a version
preprocess, postprocess = make_pre_post_processors(policy.config, pretrained_path="{repo_id}")

observation = {{  # keyed like the training dataset; zeros here, the robot's readings in practice
{observation}    "task": "{task}",
}}
policy.reset()  # at the start of every episode
action = postprocess(policy.select_action(preprocess(observation)))  # (1, {action_dim})
```

The weights are read from `model.safetensors` only (never from a pickle) and must match `config.json`
exactly: a missing, unexpected or mis-shaped tensor is an error, not a silently random layer. The
processors (normalisation statistics) are the `policy_preprocessor*` / `policy_postprocessor*` files, which
`lerobot-train --policy.push_to_hub=true` uploads after the weights. Set `--policy.num_inference_steps=N`
(or `policy.config.num_inference_steps = N`) to act with N Euler steps instead of one, for comparisons.
"""


def _feature_comment(key: str, ft) -> str:
    """What a user must know to fill one observation feature of the card's snippet."""
    if key == OBS_POINT_CLOUD:
        return "  # xyz (+ rgb) per point, world coordinates"
    if ft.type.value == "VISUAL":
        return "  # RGB in [0, 1], channels first"
    return ""


def _citation_section() -> str:
    return f"""
## Citation

```bibtex
{PAPER_BIBTEX}
```
"""


def _dataset_tasks(dataset_meta: LeRobotDatasetMetadata | None) -> list[str]:
    if dataset_meta is None or dataset_meta.tasks is None:
        return []
    return [str(task) for task in dataset_meta.tasks.index]


# ========= benchmark figures =========


def _figures(value: Any, prefix: str = "", in_list: bool = False) -> list[tuple[str, Any]]:
    """Flatten a benchmark result into (name, scalar) rows; long lists (per-episode detail) are skipped."""
    if isinstance(value, Mapping):
        rows = []
        for key, item in value.items():
            rows += _figures(item, f"{prefix}.{key}" if prefix else str(key), in_list)
        return rows
    if isinstance(value, (list, tuple)):
        if all(_is_scalar(v) for v in value) and len(value) <= 4:
            return [(prefix, "[" + ", ".join(_format_value(v) for v in value) + "]")]
        if in_list or not all(isinstance(v, Mapping) for v in value):
            return []
        rows = []
        for i, item in enumerate(value):
            label = "/".join(str(item[k]) for k in ("task", "method") if k in item) or str(i)
            if item.get("num_inference_steps") is not None:
                label += f"/NFE {item['num_inference_steps']}"
            rows += _figures(item, f"{prefix}[{label}]", in_list=True)
        return rows
    return [(prefix, value)] if _is_scalar(value) else []


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str))


def _format_value(value: Any) -> str:
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:.4g}"
    return str(value)


def _figure_table(rows: list[tuple[str, Any]]) -> str:
    shown = [(f"`{name}`", _format_value(value)) for name, value in rows[:MAX_BENCH_ROWS]]
    table = _table(("figure", "value"), shown)
    if len(rows) > MAX_BENCH_ROWS:
        table += f"\n\n({len(rows) - MAX_BENCH_ROWS} more figures in the result file.)"
    return table


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(value: Any) -> str:
        return str(value).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)
