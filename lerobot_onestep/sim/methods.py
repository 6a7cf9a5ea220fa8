"""Benchmark methods: each name stands for lerobot-train flags and the NFE used at evaluation.

Kept free of heavy imports so that the CLI can list and validate methods instantly.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

from ..configuration_onestep_flow import (
    DISTILL_L1_OBJECTIVE,
    DISTILL_OBJECTIVE,
    FLOWMAP_OBJECTIVE,
    MEANFLOW_OBJECTIVE,
    PAPER_OBJECTIVE,
)
from .train import CPU_MODEL_FLAGS

# Model sizes of a benchmark: onestep_flow's DiTX and a LeRobot diffusion U-Net of about the same
# parameter count (state observations: 4-d state + 17-d environment state).
#   cpu:   DiTX 4 layers x 256 (6.9M parameters), U-Net down_dims 80/160/320 (6.9M); the demo's size.
#   bench: DiTX 4 layers x 128 (1.8M), U-Net down_dims 40/80/160 (2.0M). A training step at this size
#          takes about as long as LeRobotDataset takes to load a batch of 64 (0.2 s), so a multi-task
#          table fits a CPU session; at cpu size a step is 3x longer.
#   curve: DiTX 2 layers x 64 (0.24M), the learning-curve size: a 10,000-step onestep_flow run of a
#          state task takes about 10 minutes on one core (50 ms a step with data loading), so a
#          three-point curve of several methods fits a CPU session. Its U-Net (down_dims 20/40/80) is
#          not matched to it; diffusion baselines are sized separately.
SIZES = {
    "cpu": (CPU_MODEL_FLAGS, "[80,160,320]"),
    "bench": (("--policy.n_layers=4", "--policy.dim_model=128", "--policy.n_heads=4"), "[40,80,160]"),
    "curve": (("--policy.n_layers=2", "--policy.dim_model=64", "--policy.n_heads=4"), "[20,40,80]"),
}
ONESTEP_FLAGS = ("--policy.type=onestep_flow", *CPU_MODEL_FLAGS)


def policy_flags(fields: dict) -> tuple[str, ...]:
    """lerobot-train flags `--policy.<field>=<value>` setting each config field of `fields`."""
    return tuple(f"--policy.{key}={value}" for key, value in fields.items())


# The named recipes of the config module, as flags, so that each row keeps its meaning whatever the defaults:
# the paper's RCAF target, loss and cosine schedule (`PAPER_OBJECTIVE`); the flow-map and distillation
# recipes (`FLOWMAP_OBJECTIVE`; `DISTILL_OBJECTIVE`, whose rows build its flags with their suffixes);
# MeanFlow's target (`MEANFLOW_OBJECTIVE`); the default of 2026-12-17 to 2026-12-23 without the energy term
# (`DISTILL_L1_OBJECTIVE`), on which the freeze methods were measured. All but the first train on the config's
# schedule.
PAPER_RCAF_FLAGS = policy_flags(PAPER_OBJECTIVE)
FLOWMAP_RCAF_FLAGS = policy_flags(FLOWMAP_OBJECTIVE)
DISTILL_L1_FLAGS = policy_flags(DISTILL_L1_OBJECTIVE)
# All three switches off: plain conditional flow matching over the whole batch (paper Eq. 3).
PLAIN_FM_FLAGS = ("--policy.use_rcaf=false", "--policy.use_dtfc=false", "--policy.use_cfm=false")
ABLATION_SWITCHES = {"+rcaf": "use_rcaf", "+dtfc": "use_dtfc", "+cfm": "use_cfm"}
# LeRobot's Diffusion Policy with a U-Net small enough for a CPU, sampled with DDIM, and onestep_flow's
# chunking (LeRobot 0.6.1 defaults to horizon 64 / 32 executed actions).
DIFFUSION_FLAGS = (
    "--policy.type=diffusion",
    "--policy.horizon=16",
    "--policy.n_action_steps=8",
    "--policy.down_dims=[80,160,320]",
    "--policy.noise_scheduler_type=DDIM",
    "--policy.num_inference_steps=10",
    "--policy.push_to_hub=false",
)
# LeRobot's diffusion policy sized to succeed rather than to match onestep_flow ("diffusion_winW_*",
# U-Net down_dims W/2W/4W, W = 128 unless named; 16.6M parameters at 128): 128/256/512 reached 25% on push-v3 after 1,000 steps at
# batch 64 in an earlier measurement (issue 15). LeRobot's diffusion config leaves the environment state
# (FeatureType.ENV) unnormalised; onestep_flow min-max scales it, so this baseline does too. The
# training loss does not depend on the noise scheduler (DDPM and DDIM add noise alike), but the
# scheduler type is a config field that evaluation does not override: DDIM and DDPM are one run each.
DIFFUSION_WIN_WIDTH = 128
DIFFUSION_WIN_BASE_FLAGS = (
    "--policy.type=diffusion",
    "--policy.horizon=16",
    "--policy.n_action_steps=8",
    "--policy.normalization_mapping={VISUAL: MEAN_STD, STATE: MIN_MAX, ENV: MIN_MAX, ACTION: MIN_MAX}",
    "--policy.push_to_hub=false",
)
# The sampler of each scheduler type and its default number of steps. Both schedulers add noise alike, so
# training does not depend on the sampler: one run (saved with DDIM) serves every diffusion_win sampler,
# and evaluation sets the scheduler type and the NFE (ddim10, ddim5 and ddpm100 share one run).
DIFFUSION_SCHEDULERS = {"ddim": ("DDIM", 10), "ddpm": ("DDPM", 100)}
# LeRobot's ACT (`--policy.type=act`): a CVAE-trained transformer that decodes a chunk in one forward pass
# (the latent is zero at inference). With onestep_flow's chunking (16 predicted, 8 executed) for "act";
# "act_default" keeps ACT's own 100 / 100. Its environment state is normalised like its state (mean/std;
# LeRobot's ACT config leaves FeatureType.ENV unnormalised), and its ResNet (built only with cameras) is
# trained from scratch like the other methods' instead of downloading ImageNet weights.
ACT_FLAGS = (
    "--policy.type=act",
    "--policy.normalization_mapping={VISUAL: MEAN_STD, STATE: MEAN_STD, ENV: MEAN_STD, ACTION: MEAN_STD}",
    "--policy.pretrained_backbone_weights=null",
    "--policy.push_to_hub=false",
)
ACT_CHUNK_FLAGS = ("--policy.chunk_size=16", "--policy.n_action_steps=8")
# ACT's layout (4 encoder, 1 decoder, 4 VAE-encoder layers, 8 heads) at the width whose parameter count is
# nearest the DiTX of each size, its feed-forward layers as much wider as in its default (512 / 3200);
# counted with ACTPolicy on the state features above and a 16-step chunk, all parameters (43% of them are
# the VAE encoder, used in training only), against OneStepFlowPolicy.model. ACT's default (width 512) has 40.2M.
#   cpu:   dim_model 208: 6,660,072 (DiTX 4x256: 6,919,172)
#   bench: dim_model 104: 1,680,630 (DiTX 4x128: 1,755,652)
#   curve: dim_model 40:    256,038 (DiTX 2x64:    244,228)
ACT_FEEDFORWARD_RATIO = 3200 / 512


def act_width_flags(dim_model: int) -> tuple[str, str]:
    """lerobot-train flags of an ACT `dim_model` wide, its feed-forward ACT_FEEDFORWARD_RATIO times that."""
    return (f"--policy.dim_model={dim_model}", f"--policy.dim_feedforward={round(ACT_FEEDFORWARD_RATIO * dim_model)}")


ACT_SIZES = {"cpu": act_width_flags(208), "bench": act_width_flags(104), "curve": act_width_flags(40)}

# Below this many steps a run counts as a CPU budget (see `short_run_flags`).
SHORT_RUN_STEPS = 20_000
SHORT_RUN_LR = 2e-4
# ACT trains at a constant learning rate (no schedule, no warm-up), 1e-5 by default for LeRobot's 100k-step
# runs; a short run uses ten times that, below onestep_flow's SHORT_RUN_LR, which it reaches after a warm-up.
ACT_SHORT_RUN_LR = 1e-4
# The ':' options of a method name: config fields set at evaluation only (one run, acted on several ways).
ACTING_OPTIONS = {
    "ema": ("use_ema_for_inference", True),
    "student": ("use_ema_for_inference", False),
    "episode": ("episode_noise", True),
}
METHOD_HELP = (
    "onestep_flow (the config's defaults, 1 NFE: DEFAULT_OBJECTIVE, since 2026-12-23 the distillation recipe with "
    "absolute error, a 500-step warm-up and the energy score of 8 one-step draws against the demonstrated chunk; "
    "from 2026-12-17 the same without the energy term, onestep_flow_distill_w500_l1; the paper's objective "
    "before), onestep_flow_paper (the paper's objective and schedule, "
    "whatever the defaults), "
    "onestep_flow_flowmap (model anchor, direct form, query coverage), onestep_flow_distill (the same with an "
    "instantaneous 9-step tail: distills the flow part's 10-step Euler sampler; onestep_flow_distill_qNN puts "
    "NN% of the consistency part at the query point instead of 25%; _wNNN warms its target up from x1 - x0 over "
    "NNN steps, --policy.consistency_warmup_steps; _l1 regresses it with absolute error, --policy.consistency_loss=l1), onestep_flow_2stage (two-stage "
    "distillation: the distillation recipe with the task's finished fm run, trained first for --steps steps, as "
    "its frozen teacher and initial weights; its steps count the student's only; it takes onestep_flow_distill's "
    "_qNN / _wNNN / _l1 suffixes, e.g. onestep_flow_2stage_w500_l1 for the default's objective less the energy "
    "term), onestep_flow_freezeNN (two-stage "
    "distillation in one run: onestep_flow_distill_w500_l1's objective with --policy.teacher_freeze_step at NN% of --steps, flow matching before it, "
    "the frozen EMA as the teacher after it, acting with the student's weights), onestep_flow_meanflow (MeanFlow's "
    "average-velocity target, the EMA teacher's instantaneous velocity, query coverage; onestep_flow_meanflow_data "
    "with the sample's x1 - x0 instead, as MeanFlow and MP1), fmN (plain flow matching at N NFE, e.g. fm10, fm1), maniflow (ManiFlow's "
    "consistency target, 1 NFE), +rcaf / +dtfc / +cfm (plain FM plus one of the paper's terms, 1 NFE), -rcaf / "
    "-dtfc / -cfm (the paper's objective less one switch, 1 NFE), diffusion_ddimN "
    "(LeRobot diffusion matched to onestep_flow's size, N DDIM steps: the latency baseline), diffusion_win_ddimN / "
    "diffusion_win_ddpmN (LeRobot diffusion sized to succeed, U-Net 128/256/512, N DDIM or DDPM steps; "
    "diffusion_winW_* for W/2W/4W), act (LeRobot ACT at onestep_flow's size and chunking 16/8, one forward "
    "pass), act_default (the same with ACT's chunking 100/100); append @N to evaluate at N NFE instead; ~S (onestep_flow methods) evaluates the same run with its acting noise scaled by S "
    "(noise_scale, e.g. onestep_flow~0 acts deterministically), before any @N; :student (onestep_flow methods) "
    "evaluates the same run acting with the student's weights instead of the EMA's (use_ema_for_inference=false; "
    ":ema the EMA's), :episode with one noise draw per episode (episode_noise=true); ':' parts combine "
    "(onestep_flow:student:episode), before any ~S"
)


@dataclass(frozen=True)
class Method:
    """A named recipe: lerobot-train flags and the number of network calls (NFE) used at evaluation.

    Methods with the same `run` share one training run (fm10 and fm1 are one model sampled two ways).
    """

    name: str
    run: str
    train_flags: tuple[str, ...]
    num_inference_steps: int
    # Policy config fields set at evaluation only, e.g. (("noise_scheduler_type", "DDPM"),).
    eval_config: tuple[tuple[str, object], ...] = ()
    # The method whose run's finished checkpoint is this run's frozen teacher (`--policy.teacher_path`).
    teacher: str | None = None
    # The share of the run's steps before its EMA freezes into the teacher (`--policy.teacher_freeze_step`).
    freeze_fraction: float | None = None

    @property
    def policy_type(self) -> str | None:
        """The `--policy.type` its lerobot-train flags ask for ("onestep_flow", "diffusion")."""
        for flag in self.train_flags:
            if flag.startswith("--policy.type="):
                return flag.removeprefix("--policy.type=")
        return None


def resolve_method(name: str, size: str = "cpu") -> Method:
    """The `Method` a benchmark method name stands for (see METHOD_HELP), at model size `size` (SIZES)."""
    if size not in SIZES:
        raise ValueError(f"Unknown model size {size!r}; expected one of {sorted(SIZES)}.")
    base, at, nfe_text = name.strip().partition("@")
    base, tilde, scale_text = base.partition("~")
    base, colon, options_text = base.partition(":")
    options = options_text.split(":") if colon else []
    unsized: tuple[str, ...] = ()  # flags that stay the same at every size
    eval_config: tuple[tuple[str, object], ...] = ()
    teacher = None
    freeze_fraction = None
    if at and not nfe_text.isdigit():
        raise ValueError(f"Method {name!r}: the part after '@' must be a number of inference steps.")
    if tilde:
        try:
            noise_scale = float(scale_text)
        except ValueError:
            noise_scale = float("nan")
        if not (math.isfinite(noise_scale) and noise_scale >= 0):
            raise ValueError(f"Method {name!r}: the part after '~' must be a noise scale >= 0 (noise_scale); got {scale_text!r}.")
    for option in options:
        if option not in ACTING_OPTIONS:
            raise ValueError(
                f"Method {name!r}: each ':' part names how the run acts, one of {sorted(ACTING_OPTIONS)}; "
                f"got {option!r}."
            )
    fields = [ACTING_OPTIONS[option][0] for option in options]
    if len(set(fields)) < len(fields):
        raise ValueError(f"Method {name!r}: the ':' parts {options} set the same field twice.")
    if base == "onestep_flow":
        run, flags, nfe = "onestep_flow", ONESTEP_FLAGS, 1
    elif base == "onestep_flow_paper":
        run, flags, nfe = "onestep_flow_paper", (*ONESTEP_FLAGS, *PAPER_RCAF_FLAGS), 1
    elif base == "onestep_flow_flowmap":
        run, flags, nfe = "onestep_flow_flowmap", (*ONESTEP_FLAGS, *FLOWMAP_RCAF_FLAGS), 1
    elif match := re.fullmatch(r"onestep_flow_(distill|2stage)(?:_q(\d+))?(?:_w(\d+))?(_l1)?", base):
        # The suffixes override fields of the recipe (each keeps its place among the recipe's flags). The
        # two-stage student trains the same recipe against the task's finished fm run as its frozen teacher.
        recipe = dict(DISTILL_OBJECTIVE)
        if match.group(2) is not None:
            share = int(match.group(2))
            if not 0 <= share <= 100:
                raise ValueError(f"Method {name!r}: the query share _qNN is a percentage in [0, 100]; got {share}.")
            recipe["rcaf_query_fraction"] = share / 100
        if match.group(3) is not None:
            recipe["consistency_warmup_steps"] = int(match.group(3))
        if match.group(4):
            recipe["consistency_loss"] = "l1"
        run, flags, nfe = base, (*ONESTEP_FLAGS, *policy_flags(recipe)), 1
        if match.group(1) == "2stage":
            teacher = "fm10"
    elif match := re.fullmatch(r"onestep_flow_freeze(\d+)", base):
        percent = int(match.group(1))
        if not 0 < percent < 100:
            raise ValueError(f"Method {name!r}: the freeze point _freezeNN is a percentage of the run in (0, 100); got {percent}.")
        run, flags, nfe, freeze_fraction = base, (*ONESTEP_FLAGS, *DISTILL_L1_FLAGS), 1, percent / 100
    elif match := re.fullmatch(r"onestep_flow_meanflow(_data)?", base):
        recipe = dict(MEANFLOW_OBJECTIVE)
        if match.group(1):
            recipe["meanflow_velocity"] = "data"
        run, flags, nfe = base, (*ONESTEP_FLAGS, *policy_flags(recipe)), 1
    elif match := re.fullmatch(r"fm(\d+)", base):
        run, flags, nfe = "fm", (*ONESTEP_FLAGS, *PLAIN_FM_FLAGS), int(match.group(1))
    elif base == "maniflow":
        run = "maniflow"
        flags = (
            *ONESTEP_FLAGS,
            "--policy.consistency_target=maniflow",
            "--policy.consistency_loss=l2",
            "--policy.consistency_warmup_steps=0",
            "--policy.use_dtfc=false",
            "--policy.use_cfm=false",
        )
        nfe = 1
    elif base in ABLATION_SWITCHES:
        switch = ABLATION_SWITCHES[base]
        run = f"fm{base}"
        flags = (
            *ONESTEP_FLAGS, *PAPER_RCAF_FLAGS, *(f for f in PLAIN_FM_FLAGS if switch not in f), f"--policy.{switch}=true"
        )
        nfe = 1
    elif base.startswith("-") and "+" + base[1:] in ABLATION_SWITCHES:
        switch = ABLATION_SWITCHES["+" + base[1:]]
        run, flags, nfe = f"onestep_flow{base}", (*ONESTEP_FLAGS, *PAPER_RCAF_FLAGS, f"--policy.{switch}=false"), 1
    elif match := re.fullmatch(r"diffusion_ddim(\d+)", base):
        run, flags, nfe = "diffusion_ddim", DIFFUSION_FLAGS, int(match.group(1))
    elif match := re.fullmatch(r"diffusion_win(\d*)_(ddim|ddpm)(\d+)", base):
        width = int(match.group(1) or DIFFUSION_WIN_WIDTH)
        if width < 8 or width % 8:
            raise ValueError(
                f"Method {name!r}: the U-Net base width must be a positive multiple of 8 (its GroupNorm's "
                f"8 groups); got {width}."
            )
        scheduler, _ = DIFFUSION_SCHEDULERS[match.group(2)]
        run = f"diffusion_win{width}"
        saved_scheduler, saved_steps = DIFFUSION_SCHEDULERS["ddim"]
        flags = (
            *DIFFUSION_WIN_BASE_FLAGS,
            f"--policy.noise_scheduler_type={saved_scheduler}",
            f"--policy.num_inference_steps={saved_steps}",
        )
        eval_config = (("noise_scheduler_type", scheduler),)
        unsized = (f"--policy.down_dims=[{width},{2 * width},{4 * width}]",)
        nfe = int(match.group(3))
    elif base in ("act", "act_default"):
        run, flags, nfe = base, (*ACT_FLAGS, *(ACT_CHUNK_FLAGS if base == "act" else ())), 1
        unsized = ACT_SIZES[size]
    else:
        raise ValueError(f"Unknown benchmark method {name!r}; expected one of: {METHOD_HELP}.")
    flags = (*_sized(flags, size), *unsized)
    if at:
        nfe = int(nfe_text)
    if nfe < 1:
        raise ValueError(f"Method {name!r}: the number of inference steps must be >= 1; got {nfe}.")
    if base in ("act", "act_default") and nfe != 1:
        raise ValueError(f"Method {name!r}: ACT decodes a chunk in one forward pass; expected 1 NFE, got {nfe}.")
    method = Method(
        name=name.strip(), run=run, train_flags=tuple(flags), num_inference_steps=nfe, eval_config=eval_config,
        teacher=teacher, freeze_fraction=freeze_fraction,
    )
    if tilde:
        if method.policy_type != "onestep_flow":
            raise ValueError(f"Method {name!r}: '~' sets onestep_flow's noise_scale; {base!r} is not an onestep_flow method.")
        method = replace(method, eval_config=(*method.eval_config, ("noise_scale", noise_scale)))
    if colon:
        if method.policy_type != "onestep_flow":
            raise ValueError(f"Method {name!r}: ':' sets how onestep_flow acts; {base!r} is not an onestep_flow method.")
        method = replace(method, eval_config=(*method.eval_config, *(ACTING_OPTIONS[o] for o in options)))
    return method


def _sized(flags: tuple[str, ...], size: str) -> tuple[str, ...]:
    """`flags` (written at cpu size) with the model-size flags of `size`."""
    model_flags, down_dims = SIZES[size]
    out = []
    for flag in flags:
        if flag in CPU_MODEL_FLAGS:
            flag = model_flags[CPU_MODEL_FLAGS.index(flag)]
        elif flag.startswith("--policy.down_dims="):
            flag = f"--policy.down_dims={down_dims}"
        out.append(flag)
    return tuple(out)


def short_run_flags(method: Method, steps: int) -> tuple[str, ...]:
    """Flags adapting a method's schedule to a CPU-budget run of `steps` steps.

    onestep_flow: DTFC's curriculum defaults to 20,000 steps, 20% of lerobot-train's default run as in
    the paper; a short run keeps the paper's 20% instead of never leaving the curriculum. Runs shorter
    than SHORT_RUN_STEPS also use a peak learning rate of SHORT_RUN_LR instead of the paper's 5e-5,
    which is tuned for 100k+ steps: on reach-v3 with 30 demos and 1000 steps it took 1-NFE success
    from 0.84 to 0.94 (50 episodes each). (Its LR schedule is scaled to the run by LeRobot already.)
    diffusion: LeRobot's 500 warm-up steps are capped at 5% of the run; its learning rate is kept.
    act: runs shorter than SHORT_RUN_STEPS use ACT_SHORT_RUN_LR (the backbone's too, for cameras).
    A method with a `freeze_fraction` gets its `teacher_freeze_step` as that share of `steps` (at least 1).
    """
    if method.policy_type == "onestep_flow":
        flags = [f"--policy.freq_warmup_steps={steps // 5}"]
        if steps < SHORT_RUN_STEPS:
            flags.append(f"--policy.optimizer_lr={SHORT_RUN_LR}")
        if method.freeze_fraction is not None:
            flags.append(f"--policy.teacher_freeze_step={max(1, round(steps * method.freeze_fraction))}")
        return tuple(flags)
    if method.policy_type == "diffusion":
        return (f"--policy.scheduler_warmup_steps={min(500, steps // 20)}",)
    if method.policy_type == "act" and steps < SHORT_RUN_STEPS:
        return (f"--policy.optimizer_lr={ACT_SHORT_RUN_LR}", f"--policy.optimizer_lr_backbone={ACT_SHORT_RUN_LR}")
    return ()


def observation_flags(method: Method, obs_type: str, num_points: int) -> tuple[str, ...]:
    """lerobot-train flags matching the policy to the demos' observations: the point count of the clouds
    for onestep_flow (whose config refuses a dataset cloud of another size than its own)."""
    if obs_type == "pointcloud_state" and method.policy_type == "onestep_flow":
        return (f"--policy.point_cloud_num_points={num_points}",)
    return ()
