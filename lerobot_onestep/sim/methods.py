"""Benchmark methods: each name stands for lerobot-train flags and the NFE used at evaluation.

Kept free of heavy imports so that the CLI can list and validate methods instantly.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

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


# The objectives of `OneStepFlowConfig.objective` other than the default, as the flag that names each.
PAPER_FLAGS = ("--policy.objective=paper",)
PLAIN_FM_FLAGS = ("--policy.objective=flow_matching",)
# ManiFlow's target as ManiFlow trains it: without the paper's DTFC and CFM terms.
MANIFLOW_FLAGS = ("--policy.objective=maniflow", "--policy.use_dtfc=false", "--policy.use_cfm=false")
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
# LeRobot's diffusion policy sized to succeed rather than to match onestep_flow (U-Net down_dims 128/256/512,
# 16.6M parameters), which reached 25% on push-v3 after 1,000 steps at batch 64 where the matched one did not. LeRobot's diffusion config leaves the environment state
# (FeatureType.ENV) unnormalised; onestep_flow min-max scales it, so this baseline does too. The
# training loss does not depend on the noise scheduler (DDPM and DDIM add noise alike), but the
# scheduler type is a config field that evaluation does not override: DDIM and DDPM are one run each.
DIFFUSION_WIN_DOWN_DIMS = "--policy.down_dims=[128,256,512]"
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
# ACT trains at a constant learning rate; LeRobot's 1e-5 is for 100k-step runs, and the benchmark's runs of
# 1,000 to 10,000 steps use ten times that (the backbone's too, for cameras), which beat 1e-5 and 1e-3 there.
ACT_LR = 1e-4
ACT_FLAGS = (
    "--policy.type=act",
    f"--policy.optimizer_lr={ACT_LR}",
    f"--policy.optimizer_lr_backbone={ACT_LR}",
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

METHODS = {
    "onestep_flow": "the default objective, 1 NFE",
    "onestep_flow_paper": "the paper's objective and schedule (--policy.objective=paper), 1 NFE",
    "onestep_flow_2stage": "two-stage distillation from the task's fm run (trained first) as frozen teacher",
    "fmN": "plain flow matching (--policy.objective=flow_matching), N Euler steps: fm10, fm1",
    "maniflow": "ManiFlow's consistency target, 1 NFE",
    "act": "LeRobot's ACT at onestep_flow's size and chunking (16 / 8)",
    "act_default": "ACT with its own chunking (100 / 100)",
    "diffusion_ddimN": "LeRobot's diffusion matched to onestep_flow's size, N DDIM steps",
    "diffusion_win_ddimN": "LeRobot's diffusion sized to succeed (U-Net 128/256/512), N DDIM steps",
    "diffusion_win_ddpmN": "the same run sampled with N DDPM steps",
}
METHOD_HELP = "; ".join(f"{name}: {text}" for name, text in METHODS.items()) + (
    "; append @N to evaluate an onestep_flow or diffusion method at N NFE"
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

    @property
    def policy_type(self) -> str | None:
        """The `--policy.type` its lerobot-train flags ask for ("onestep_flow", "diffusion")."""
        for flag in self.train_flags:
            if flag.startswith("--policy.type="):
                return flag.removeprefix("--policy.type=")
        return None


def resolve_method(name: str, size: str = "bench") -> Method:
    """The `Method` a benchmark method name stands for (see METHODS), at model size `size` (SIZES)."""
    if size not in SIZES:
        raise ValueError(f"Unknown model size {size!r}; expected one of {sorted(SIZES)}.")
    base, at, nfe_text = name.strip().partition("@")
    if at and not nfe_text.isdigit():
        raise ValueError(f"Method {name!r}: the part after '@' must be a number of inference steps.")
    unsized: tuple[str, ...] = ()  # flags that stay the same at every size
    eval_config: tuple[tuple[str, object], ...] = ()
    teacher = None
    if base == "onestep_flow":
        run, flags, nfe = "onestep_flow", ONESTEP_FLAGS, 1
    elif base == "onestep_flow_paper":
        run, flags, nfe = "onestep_flow_paper", (*ONESTEP_FLAGS, *PAPER_FLAGS), 1
    elif base == "onestep_flow_2stage":
        run, flags, nfe, teacher = "onestep_flow_2stage", ONESTEP_FLAGS, 1, "fm10"
    elif match := re.fullmatch(r"fm(\d+)", base):
        run, flags, nfe = "fm", (*ONESTEP_FLAGS, *PLAIN_FM_FLAGS), int(match.group(1))
    elif base == "maniflow":
        run, flags, nfe = "maniflow", (*ONESTEP_FLAGS, *MANIFLOW_FLAGS), 1
    elif match := re.fullmatch(r"diffusion_ddim(\d+)", base):
        run, flags, nfe = "diffusion_ddim", DIFFUSION_FLAGS, int(match.group(1))
    elif match := re.fullmatch(r"diffusion_win_(ddim|ddpm)(\d+)", base):
        scheduler, _ = DIFFUSION_SCHEDULERS[match.group(1)]
        saved_scheduler, saved_steps = DIFFUSION_SCHEDULERS["ddim"]
        run = "diffusion_win128"
        flags = (
            *DIFFUSION_WIN_BASE_FLAGS,
            f"--policy.noise_scheduler_type={saved_scheduler}",
            f"--policy.num_inference_steps={saved_steps}",
        )
        eval_config = (("noise_scheduler_type", scheduler),)
        unsized = (DIFFUSION_WIN_DOWN_DIMS,)
        nfe = int(match.group(2))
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
    return Method(
        name=name.strip(), run=run, train_flags=tuple(flags), num_inference_steps=nfe, eval_config=eval_config,
        teacher=teacher,
    )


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
    """Flags fitting a method's schedule to a run of `steps` steps.

    onestep_flow: DTFC's curriculum defaults to 20,000 steps, 20% of lerobot-train's default run as in the
    paper; a run of another length keeps the paper's 20%. (LeRobot scales the learning-rate schedule itself.)
    diffusion: LeRobot's 500 warm-up steps are capped at 5% of the run.
    """
    if method.policy_type == "onestep_flow":
        return (f"--policy.freq_warmup_steps={steps // 5}",)
    if method.policy_type == "diffusion":
        return (f"--policy.scheduler_warmup_steps={min(500, steps // 20)}",)
    return ()


def observation_flags(method: Method, obs_type: str, num_points: int) -> tuple[str, ...]:
    """lerobot-train flags matching the policy to the demos' observations: the point count of the clouds
    for onestep_flow (whose config refuses a dataset cloud of another size than its own)."""
    if obs_type == "pointcloud_state" and method.policy_type == "onestep_flow":
        return (f"--policy.point_cloud_num_points={num_points}",)
    return ()
