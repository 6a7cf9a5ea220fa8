"""Configuration of the one-step (1 NFE) flow policy `onestep_flow`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig, LRSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .errors import OneStepFlowConfigError
from .losses import CONSISTENCY_DISTANCES, RCAF_ANCHORS, RCAF_FORMS, RCAF_TAILS
from .pointcloud import OBS_POINT_CLOUD, POINT_CLOUD_CHANNELS
from .schedule import WarmupStableDecaySchedulerConfig


@dataclass(frozen=True)
class Objective:
    """What one value of `OneStepFlowConfig.objective` trains: the consistency part's target and loss, and the
    learning-rate schedule. Not config fields: an objective is chosen whole (`--policy.objective=paper`).

    Attributes:
        target: The consistency part's target: "rcaf" (`losses.rcaf_target`), "maniflow"
            (`losses.maniflow_target`) or "none" (plain flow matching over the whole batch).
        anchor, form, tail: `losses.rcaf_target`'s keywords of the same names.
        recursive_steps: N of the recursive tail when `OneStepFlowConfig.recursive_steps` is None.
        query_fraction: Share of the consistency part drawn exactly at (t_s, dt) = (0, 1), the only query of
            1-NFE inference; the rest keeps dt ~ U[dt_min, 1], t_s ~ U[0, 1 - dt].
        consistency_loss: `losses.rcaf_loss`'s distance, "l2" (Eq. 6) or "l1".
        warmup_steps: Optimizer steps over which the consistency target moves linearly from the sample's OT
            velocity x1 - x0 to the teacher's target; 0: the teacher's target from the first step.
        energy_weight: Weight of the energy score (`losses.energy_distance`) of the student's one-step chunks
            from `energy_draws` noise draws per observation against the demonstrated chunk; 0: off.
        energy_draws: Noise draws per observation of the consistency part for the energy score.
        schedule: Learning-rate schedule, "wsd" (`lerobot_onestep.schedule`) or "cosine" (LeRobot's).
    """

    target: str
    anchor: str = "data"
    form: str = "residual"
    tail: str = "span"
    recursive_steps: int = 2
    query_fraction: float = 0.0
    consistency_loss: str = "l2"
    warmup_steps: int = 0
    energy_weight: float = 0.0
    energy_draws: int = 0
    schedule: str = "wsd"

    def __post_init__(self) -> None:
        assert self.target in ("rcaf", "maniflow", "none"), self.target
        assert self.anchor in RCAF_ANCHORS and self.form in RCAF_FORMS and self.tail in RCAF_TAILS
        assert self.consistency_loss in CONSISTENCY_DISTANCES and self.schedule in ("wsd", "cosine")

    def span_queries(self) -> list[str]:
        """Where this target queries its teacher at spans dt > 0, which a flow-matching teacher never learnt;
        empty for the default's distillation target, which queries dt = 0 only."""
        if self.target != "rcaf":
            return [f"the {self.target!r} target"] if self.target == "maniflow" else []
        out = []
        if self.form == "residual":
            out.append("the residual form's long-span prediction")
        if self.tail == "span":
            out.append("the span-conditioned tail")
        return out


OBJECTIVES = {
    # The default (a departure from the paper, docs/method.md): the distillation target, whose fixed point is
    # the teacher's own 10-step Euler sampler (the anchor step along the EMA teacher's instantaneous velocity,
    # the unit-gain direct form, a 9-step instantaneous tail), a quarter of the consistency part at the
    # inference query, absolute error, a 500-step warm-up of the target, and the energy score of 8 one-step
    # draws against the demonstrated chunk; the warm-up-stable-decay schedule.
    "default": Objective(
        target="rcaf", anchor="model", form="direct", tail="instantaneous", recursive_steps=9,
        query_fraction=0.25, consistency_loss="l1", warmup_steps=500, energy_weight=1.0, energy_draws=8,
        schedule="wsd",
    ),
    # Algorithm 4 as written: RCAF with the data anchor, the residual form, a span-conditioned 2-step tail,
    # squared error (Eq. 6-8), and the cosine decay the paper trains with.
    "paper": Objective(target="rcaf", schedule="cosine"),
    # ManiFlow's consistency-flow target (arXiv 2509.01819), the predecessor the paper compares against.
    "maniflow": Objective(target="maniflow"),
    # Plain conditional flow matching over the whole batch (paper Eq. 3): fmN in the benchmark.
    "flow_matching": Objective(target="none"),
}
# Learning-rate rule of `optimizer_lr=None`: the peak rate for a DiTX up to this wide, and above it.
SMALL_MODEL_WIDTH = 256
SMALL_MODEL_LR = 5e-4
PAPER_LR = 5e-5
# Fixed training settings (LeRobot's Diffusion Policy values where it has them).
OPTIMIZER_BETAS = (0.95, 0.999)
OPTIMIZER_EPS = 1e-8
GRAD_CLIP_NORM = 10.0
DECAY_LR = 5e-6  # the learning rate at the end of either schedule's decay
WSD_DECAY_FRACTION = 0.1
COSINE_DECAY_STEPS = 100_000
NONFINITE_ACTION_MODES = ("raise", "hold")


@PreTrainedConfig.register_subclass("onestep_flow")
@dataclass
class OneStepFlowConfig(PreTrainedConfig):
    """Configuration for `OneStepFlowPolicy`, a DiTX flow policy that acts with one network call.

    The network's defaults are the paper's (appendix, "Detailed hyperparameters", RoboTwin column): a DiTX of
    about 180M parameters (plus 11M per ResNet-18), tens of seconds a training step on a CPU at batch 64. For
    CPU work use `OneStepFlowConfig.cpu_preset()` or `--policy.n_layers=4 --policy.dim_model=256
    --policy.n_heads=4`. The objective is chosen whole by `objective`: the default departs from the paper where
    the benchmark measured it better (docs/method.md, "Where we depart from the paper"); `--policy.objective=paper`
    is the paper's exact recipe.

    Inputs are any of `observation.state` (STATE), `observation.environment_state` (ENV), camera features
    (VISUAL, all of one shape) and a point cloud `observation.point_cloud`; the output is `action`. Each input
    yields one conditioning token per observation step; cameras go through a ResNet-18 first, the point cloud
    through DP3's point encoder. LeRobot has no point-cloud feature type, so a dataset's point cloud arrives as
    a STATE feature of shape (num_points, 3) or (num_points, 6); it is recognised by its key, is not the robot
    state, and is never normalised by the processors.

    Flow convention (paper Eq. 2): x_t = (1 - t) x0 + t x1 with t = 0 pure noise, t = 1 data; the network
    predicts a velocity v(x_t, t, dt, c), where the span dt = 0 asks for the instantaneous velocity and dt > 0
    for the average velocity over [t, t + dt]. One-step inference is x1 = x0 + v(x0, 0, 1, c).

    Args:
        n_obs_steps: Number of observation steps (the current one and the ones before it) fed to the policy.
            Paper: 2.
        horizon: Length H of the predicted action chunk, counted from the current step. Paper: 16.
        n_action_steps: Actions of each chunk executed before the next chunk is predicted; at most `horizon`.
            8 of 16 is Diffusion Policy's closed-loop default.
        normalization_mapping: Normalisation mode per feature type. Actions and states are min-max scaled to
            [-1, 1] so that the unit Gaussian prior covers the data; images use mean/std.
        vision_backbone: The encoder of each camera image: a torchvision ResNet variant, globally pooled
            ("resnet18" in the paper), or "spatial_softmax", a small CNN whose token holds 32 soft-argmax
            keypoint positions (`encoders.SpatialSoftmaxImageEncoder`; where things are, which a global pool
            drops; about a quarter of a ResNet-18's cost at 64 px).
        pretrained_backbone_weights: torchvision weights name for the backbone (e.g.
            "ResNet18_Weights.IMAGENET1K_V1"); None trains from scratch. Off by default since weights would be
            downloaded.
        use_group_norm: Replace the backbone's BatchNorm with GroupNorm (16 channels per group), which behaves
            the same in training and evaluation with small batches.
        use_separate_rgb_encoder_per_camera: One backbone per camera instead of one shared backbone.
        crop_shape: (height, width) crop applied to images before the backbone: a random crop in training
            (the same crop for the student and the EMA teacher that builds its target), a centre crop when
            acting; None disables it.
        point_cloud_num_points: Points per cloud; the feature's shape must be (point_cloud_num_points, 3) or
            (point_cloud_num_points, 6). DP3 uses 512 on its simulated benchmarks.
        use_point_cloud_color: Feed the rgb channels (in [0, 1]) of a (num_points, 6) cloud to the encoder; off,
            only xyz is used (DP3's default, and the only choice for a (num_points, 3) cloud).
        point_cloud_hidden_dims: Widths of DP3's per-point MLP (each Linear + LayerNorm + ReLU) before the
            max-pool; DP3: (64, 128, 256).
        point_cloud_center: World-frame point c (metres) subtracted from every xyz before the encoder, which sees
            (xyz - point_cloud_center) / point_cloud_scale. The default (0, 0, 0) with scale 1 feeds raw cropped
            coordinates, as DP3 does; (0, 0.6375, 0.2525) and 0.5 map the Meta-World box of
            `lerobot_onestep.sim.pointcloud_camera` into [-1, 1].
        point_cloud_scale: Length s (metres) that xyz is divided by after centring; > 0.
        dim_model: Width of the DiTX transformer. Paper: 768.
        n_layers: Number of DiTX blocks. Paper: 12.
        n_heads: Attention heads per block; must divide `dim_model`. Paper: 8.
        mlp_ratio: Hidden width of each block's MLP relative to `dim_model`.
        dropout: Dropout inside attention and MLP.
        timestep_embed_dim: Size of the sinusoidal embeddings of t and dt before their MLPs. Paper: 128.
        num_inference_steps: Euler steps used to generate a chunk; 1 is the method's 1-NFE mode, N > 1 takes N
            steps of span 1/N (N network calls) for comparisons.
        use_ema_for_inference: Act with the EMA weights (as Diffusion Policy and ManiFlow evaluate) rather than
            the student's; an inference setting, for any checkpoint. The student's did worse at the end of
            3,000-step runs (0.93 against 0.97 on push-v3; docs/experiments.md).
        on_nonfinite_action: What `select_action` does when the network outputs NaN/inf: "raise" a RuntimeError,
            or "hold" the last finite action and log an error.
        noise_scale: Standard deviation of the starting noise x0 when acting (the paper's standard normal: 1).
            0 acts deterministically, one chunk per observation (as ACT does with its latent at zero): on
            multimodal demonstrations one route for every episode. An inference setting, for any checkpoint.
        ema_decay: Decay beta of the EMA teacher, ramped as min(ema_decay, (1 + n) / (10 + n)) over optimizer
            steps n so that a short run's EMA is not stuck at initialisation. Paper: 0.9999.
        objective: The training objective, chosen whole (`OBJECTIVES`):
            "default", the distillation target (the one-step target is the EMA teacher's 10-step Euler
            sampler, a quarter of the consistency part at the inference query (0, 1)) regressed with absolute
            error after a 500-step warm-up, plus the energy score of 8 one-step draws per observation against
            the demonstrated chunk, with the warm-up-stable-decay learning-rate schedule; measured level with the
            paper's objective on push-v3 and assembly-v3 and ahead of it on SO-101 and on multimodal demos, and
            the energy score keeps the rare routes of the wall task (docs/benchmarks.md);
            "paper", Algorithm 4 as written (RCAF with the data anchor and the residual form, a
            span-conditioned 2-step tail, squared error) with its cosine learning-rate decay;
            "maniflow", ManiFlow's consistency-flow target in place of RCAF's, the comparison the paper makes;
            "flow_matching", plain conditional flow matching over the whole batch (paper Eq. 3; the three
            switches below do not apply), the fmN baseline, sampled with N Euler steps.
        use_rcaf: The paper's ablation switch of the consistency part (span-conditioned training; RCAF,
            Algorithm 1, under "paper"). Off, the whole batch trains the flow part.
        use_dtfc: The ablation switch of Dual-Timestep Frequency Consistency (Algorithm 2) on the flow part.
        use_cfm: The ablation switch of Contrastive Flow Matching's hinge (Algorithm 3) on the flow part; off,
            the flow part uses plain flow matching.
        flow_batch_ratio: Fraction r_flow of each batch used for the flow part (CFM + DTFC); the rest is the
            consistency part. Paper: 0.75.
        dt_min: Smallest span sampled for the consistency part, span ~ U[dt_min, 1]. Not given in the paper;
            0.05 keeps the anchor step (rho * span) and each tail step above 0.005.
        anchor_ratio: rho, the anchor step's share of the span (Eq. 7). Paper: 0.2. In (0, 1): the paper
            reports divergence as rho -> 0, since the residual form's gain is 1/rho.
        recursive_steps: N, the teacher steps of RCAF's recursive tail; None: the objective's (9 for "default",
            whose target is then 10 Euler steps; 2 for "paper").
        residual_clamp: gamma, the bound on the residual correction xi of the residual form. Paper: 5.0.
        teacher_path: Two-stage distillation (not in the paper): a finished onestep_flow checkpoint (a
            `pretrained_model` folder, a `checkpoints/<step>` folder, or a lerobot-train `--output_dir`, read at
            `checkpoints/last`), typically `objective=flow_matching` on the same dataset, that replaces the EMA
            teacher in the consistency target, frozen, and whose acting weights initialise the student. The
            default objective queries it at dt = 0 only, which a flow-matching teacher serves. Read only by
            training. None: one-stage training with the EMA teacher.
        freq_weight: lambda_freq, the base weight of the DTFC loss. Paper: 0.2.
        freq_warmup_steps: Optimizer steps of DTFC's linear curriculum alpha_curr = min(1, step /
            freq_warmup_steps): 20% of training in the paper, so 20,000 of lerobot-train's default 100,000
            steps; set it to a fifth of a shorter run (the benchmark does). 0 disables the warm-up.
        focal_alpha: alpha of DTFC's focal weight (1 + E / max E)^alpha. Paper: 2.0.
        mask_sigma: sigma of DTFC's Gaussian timestep mask over normalised band indices. Paper: 0.3.
        cfm_margin: m, the margin of the CFM hinge max(0, m - L_neg). Paper: 0.4.
        cfm_weight: lambda_CFM, the weight of the hinge. Paper: 0.1.
        optimizer_lr: AdamW's peak learning rate (betas (0.95, 0.999), eps 1e-8, gradient clipping at norm 10).
            None, the default, picks it from the model's size: 5e-4 for a DiTX up to 256 wide, 5e-5 above (the
            paper's, for its 768-wide DiTX). Every success figure on docs/benchmarks.md trained at 5e-4 at the
            benchmark's 128-wide bench size, where 2e-4 to 1e-3 were tried (docs/experiments.md); the 256-wide
            CPU preset shares the rule without its own sweep.
        optimizer_weight_decay: AdamW weight decay.
        scheduler_warmup_steps: Linear learning-rate warm-up steps, at most 5% of the run. The warm-up-stable-
            decay schedule ("default", "maniflow", "flow_matching") then holds the peak and decays with a
            cosine to 5e-6 over the last 10% of the run, whatever its length; "paper" uses LeRobot's cosine decay
            over 100,000 steps (scaled down by lerobot-train for a shorter run) to 5e-6.
    """

    # Inputs / output structure.
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Vision encoder.
    vision_backbone: str = "resnet18"
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = True
    use_separate_rgb_encoder_per_camera: bool = False
    crop_shape: tuple[int, int] | None = None

    # Point-cloud encoder (DP3).
    point_cloud_num_points: int = 512
    use_point_cloud_color: bool = False
    point_cloud_hidden_dims: tuple[int, ...] = (64, 128, 256)
    point_cloud_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    point_cloud_scale: float = 1.0

    # DiTX backbone.
    dim_model: int = 768
    n_layers: int = 12
    n_heads: int = 8
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    timestep_embed_dim: int = 128

    # Inference.
    num_inference_steps: int = 1
    use_ema_for_inference: bool = True
    on_nonfinite_action: str = "raise"
    noise_scale: float = 1.0

    # EMA teacher.
    ema_decay: float = 0.9999

    # Objective (Algorithm 4) and its ablation switches.
    objective: str = "default"
    use_rcaf: bool = True
    use_dtfc: bool = True
    use_cfm: bool = True
    flow_batch_ratio: float = 0.75
    dt_min: float = 0.05
    anchor_ratio: float = 0.2
    recursive_steps: int | None = None
    residual_clamp: float = 5.0
    teacher_path: str | None = None
    freq_weight: float = 0.2
    freq_warmup_steps: int = 20_000
    focal_alpha: float = 2.0
    mask_sigma: float = 0.3
    cfm_margin: float = 0.4
    cfm_weight: float = 0.1

    # Training presets.
    optimizer_lr: float | None = None
    optimizer_weight_decay: float = 1e-6
    scheduler_warmup_steps: int = 500

    # LeRobot's default (True) makes lerobot-train fail without a repo id.
    push_to_hub: bool = False

    @classmethod
    def cpu_preset(cls, **overrides) -> OneStepFlowConfig:
        """A CPU-sized model (4 layers, 4 heads, 256 wide) with the default objective unchanged."""
        values = {"n_layers": 4, "n_heads": 4, "dim_model": 256, "device": "cpu"}
        values.update(overrides)
        return cls(**values)

    def __post_init__(self):
        super().__post_init__()
        self._validate_values()

    def _validate_values(self) -> None:
        def check(name: str, ok: bool, expected: str) -> None:
            if not ok:
                # Not a ValueError: draccus would replace the message with its generic one (see errors.py).
                raise OneStepFlowConfigError(
                    f"OneStepFlowConfig.{name}={getattr(self, name)!r} is invalid: expected {expected}."
                )

        def is_int(value) -> bool:
            return isinstance(value, int) and not isinstance(value, bool)

        def is_real(value) -> bool:
            return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

        def check_bool(name: str) -> None:
            check(name, isinstance(getattr(self, name), bool), "True or False (a bool, not a string)")

        # Inputs / output structure.
        check("n_obs_steps", is_int(self.n_obs_steps) and self.n_obs_steps >= 1, "an integer >= 1")
        check("horizon", is_int(self.horizon) and self.horizon >= 1, "an integer >= 1")
        check(
            "n_action_steps",
            is_int(self.n_action_steps) and 1 <= self.n_action_steps <= self.horizon,
            f"an integer in [1, horizon={self.horizon}]",
        )
        check("normalization_mapping", isinstance(self.normalization_mapping, dict), "a dict of feature type -> mode")
        for key, mode in self.normalization_mapping.items():
            if key not in FeatureType.__members__ or mode not in {*NormalizationMode, *(m.value for m in NormalizationMode)}:
                raise OneStepFlowConfigError(
                    f"OneStepFlowConfig.normalization_mapping has entry {key!r}: {mode!r}; expected keys among "
                    f"{list(FeatureType.__members__)} mapped to one of {[m.value for m in NormalizationMode]}."
                )
            self.normalization_mapping[key] = NormalizationMode(mode)
        # Vision encoder.
        check(
            "vision_backbone",
            isinstance(self.vision_backbone, str)
            and (self.vision_backbone.startswith("resnet") or self.vision_backbone == "spatial_softmax"),
            "a torchvision ResNet name such as 'resnet18', or 'spatial_softmax'",
        )
        check(
            "pretrained_backbone_weights",
            self.pretrained_backbone_weights is None
            or (
                isinstance(self.pretrained_backbone_weights, str)
                and "_Weights." in self.pretrained_backbone_weights
                and self.vision_backbone != "spatial_softmax"
            ),
            "None or a torchvision weights name such as 'ResNet18_Weights.IMAGENET1K_V1' "
            "(None with vision_backbone='spatial_softmax', which has no pretrained weights)",
        )
        check_bool("use_group_norm")
        check_bool("use_separate_rgb_encoder_per_camera")
        if self.crop_shape is not None:
            check(
                "crop_shape",
                isinstance(self.crop_shape, (tuple, list))
                and len(self.crop_shape) == 2
                and all(is_int(d) and d > 0 for d in self.crop_shape),
                "None or a pair of positive integers (height, width)",
            )
            self.crop_shape = tuple(self.crop_shape)
        # Point-cloud encoder.
        check(
            "point_cloud_num_points",
            is_int(self.point_cloud_num_points) and self.point_cloud_num_points >= 1,
            "an integer >= 1",
        )
        check_bool("use_point_cloud_color")
        check(
            "point_cloud_hidden_dims",
            isinstance(self.point_cloud_hidden_dims, (tuple, list))
            and len(self.point_cloud_hidden_dims) >= 1
            and all(is_int(d) and d >= 1 for d in self.point_cloud_hidden_dims),
            "a non-empty sequence of positive integers such as (64, 128, 256)",
        )
        self.point_cloud_hidden_dims = tuple(self.point_cloud_hidden_dims)
        check(
            "point_cloud_center",
            isinstance(self.point_cloud_center, (tuple, list))
            and len(self.point_cloud_center) == 3
            and all(is_real(c) for c in self.point_cloud_center),
            "three finite numbers (x, y, z) in metres",
        )
        self.point_cloud_center = tuple(float(c) for c in self.point_cloud_center)
        check("point_cloud_scale", is_real(self.point_cloud_scale) and self.point_cloud_scale > 0, "a number > 0")
        # DiTX backbone.
        check("dim_model", is_int(self.dim_model) and self.dim_model >= 1, "an integer >= 1")
        check("n_layers", is_int(self.n_layers) and self.n_layers >= 1, "an integer >= 1")
        check(
            "n_heads",
            is_int(self.n_heads) and self.n_heads >= 1 and self.dim_model % self.n_heads == 0,
            f"a positive integer dividing dim_model={self.dim_model}",
        )
        check("mlp_ratio", is_real(self.mlp_ratio) and self.mlp_ratio > 0, "a number > 0")
        check("dropout", is_real(self.dropout) and 0 <= self.dropout < 1, "a number in [0, 1)")
        check(
            "timestep_embed_dim",
            is_int(self.timestep_embed_dim) and self.timestep_embed_dim >= 2 and self.timestep_embed_dim % 2 == 0,
            "an even integer >= 2",
        )
        # Inference.
        check(
            "num_inference_steps",
            is_int(self.num_inference_steps) and self.num_inference_steps >= 1,
            "an integer >= 1",
        )
        check_bool("use_ema_for_inference")
        check("on_nonfinite_action", self.on_nonfinite_action in NONFINITE_ACTION_MODES, f"one of {NONFINITE_ACTION_MODES}")
        check("noise_scale", is_real(self.noise_scale) and self.noise_scale >= 0, "a number >= 0")
        check("ema_decay", is_real(self.ema_decay) and 0 <= self.ema_decay < 1, "a number in [0, 1)")
        # Objective.
        check("objective", self.objective in OBJECTIVES, f"one of {tuple(OBJECTIVES)}")
        check_bool("use_rcaf")
        check_bool("use_dtfc")
        check_bool("use_cfm")
        check("flow_batch_ratio", is_real(self.flow_batch_ratio) and 0 < self.flow_batch_ratio < 1, "a number in (0, 1)")
        check("dt_min", is_real(self.dt_min) and 0 < self.dt_min <= 1, "a number in (0, 1]")
        check(
            "anchor_ratio",
            is_real(self.anchor_ratio) and 0 < self.anchor_ratio < 1,
            "a number in (0, 1) (the RCAF target's gain is 1/anchor_ratio; it diverges as anchor_ratio -> 0)",
        )
        check(
            "recursive_steps",
            self.recursive_steps is None or (is_int(self.recursive_steps) and self.recursive_steps >= 1),
            "None (the objective's N) or an integer >= 1",
        )
        check("residual_clamp", is_real(self.residual_clamp) and self.residual_clamp > 0, "a number > 0")
        check(
            "teacher_path",
            self.teacher_path is None
            or (isinstance(self.teacher_path, str) and bool(self.teacher_path) and self.uses_consistency),
            "None, or a checkpoint directory with a consistency part to serve (use_rcaf=True and an objective "
            f"other than 'flow_matching'; got objective={self.objective!r}, use_rcaf={self.use_rcaf!r})",
        )
        check("freq_weight", is_real(self.freq_weight) and self.freq_weight >= 0, "a number >= 0")
        check("freq_warmup_steps", is_int(self.freq_warmup_steps) and self.freq_warmup_steps >= 0, "an integer >= 0")
        check("focal_alpha", is_real(self.focal_alpha) and self.focal_alpha >= 0, "a number >= 0")
        check("mask_sigma", is_real(self.mask_sigma) and self.mask_sigma > 0, "a number > 0")
        check("cfm_margin", is_real(self.cfm_margin) and self.cfm_margin >= 0, "a number >= 0")
        check("cfm_weight", is_real(self.cfm_weight) and self.cfm_weight >= 0, "a number >= 0")
        # Training presets.
        check(
            "optimizer_lr",
            self.optimizer_lr is None or (is_real(self.optimizer_lr) and self.optimizer_lr > 0),
            "None (the size rule) or a number > 0",
        )
        check(
            "optimizer_weight_decay",
            is_real(self.optimizer_weight_decay) and self.optimizer_weight_decay >= 0,
            "a number >= 0",
        )
        check(
            "scheduler_warmup_steps",
            is_int(self.scheduler_warmup_steps) and self.scheduler_warmup_steps >= 0,
            "an integer >= 0",
        )
        check_bool("push_to_hub")

    # ========= what the objective trains =========

    @property
    def recipe(self) -> Objective:
        """The `Objective` that `objective` names."""
        return OBJECTIVES[self.objective]

    @property
    def uses_consistency(self) -> bool:
        """Whether training has a consistency part, conditioning the network on spans dt > 0 (and sampling
        therefore queries them)."""
        return self.use_rcaf and self.recipe.target != "none"

    @property
    def uses_dtfc(self) -> bool:
        """Whether the flow part trains DTFC (off under `objective="flow_matching"`)."""
        return self.use_dtfc and self.recipe.target != "none"

    @property
    def uses_cfm(self) -> bool:
        """Whether the flow part trains CFM's hinge (off under `objective="flow_matching"`)."""
        return self.use_cfm and self.recipe.target != "none"

    @property
    def uses_energy(self) -> bool:
        """Whether the consistency part adds the energy score (the default objective's)."""
        return self.uses_consistency and self.recipe.energy_weight > 0

    @property
    def tail_steps(self) -> int:
        """N of the recursive tail: `recursive_steps`, or the objective's when it is None."""
        return self.recipe.recursive_steps if self.recursive_steps is None else self.recursive_steps

    @property
    def peak_lr(self) -> float:
        """The learning rate the optimizer trains at: `optimizer_lr`, or the size rule's when it is None."""
        if self.optimizer_lr is not None:
            return self.optimizer_lr
        return SMALL_MODEL_LR if self.dim_model <= SMALL_MODEL_WIDTH else PAPER_LR

    def span_queries(self) -> list[str]:
        """Where the consistency target queries its teacher at spans dt > 0, which a teacher trained by flow
        matching alone never learnt; empty for the default objective."""
        return self.recipe.span_queries() if self.uses_consistency else []

    def min_batch_size(self) -> int:
        """Smallest batch `forward` can split into a flow part (>= 2 for in-batch negatives) and the rest."""
        flow_min = 2 if self.uses_cfm else 1
        if not self.uses_consistency:
            return flow_min
        n = 2
        while True:
            n_flow = flow_part_size(n, self.flow_batch_ratio)
            if n_flow >= flow_min and n - n_flow >= 1:
                return n
            n += 1

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.peak_lr,
            betas=OPTIMIZER_BETAS,
            eps=OPTIMIZER_EPS,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=GRAD_CLIP_NORM,
        )

    def get_scheduler_preset(self) -> LRSchedulerConfig:
        if self.recipe.schedule == "wsd":
            return WarmupStableDecaySchedulerConfig(
                num_warmup_steps=self.scheduler_warmup_steps,
                peak_lr=self.peak_lr,
                decay_lr=DECAY_LR,
                decay_fraction=WSD_DECAY_FRACTION,
            )
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=COSINE_DECAY_STEPS,
            peak_lr=self.peak_lr,
            decay_lr=DECAY_LR,
        )

    @property
    def point_cloud_feature(self) -> PolicyFeature | None:
        """The `observation.point_cloud` input feature, if any (LeRobot types it as STATE)."""
        return (self.input_features or {}).get(OBS_POINT_CLOUD)

    def validate_features(self) -> None:
        """Check the input/output features LeRobot filled in from the dataset or environment."""
        if self.action_feature is None:
            raise ValueError(
                f"onestep_flow needs an '{ACTION}' output feature; got output_features="
                f"{list((self.output_features or {}).keys())}."
            )
        if len(self.action_feature.shape) != 1:
            raise ValueError(f"'{ACTION}' must be a flat vector; got shape {tuple(self.action_feature.shape)}.")
        if (
            self.robot_state_feature is None
            and self.env_state_feature is None
            and not self.image_features
            and self.point_cloud_feature is None
        ):
            raise ValueError(
                f"onestep_flow needs at least one of '{OBS_STATE}', '{OBS_ENV_STATE}', a camera or "
                f"'{OBS_POINT_CLOUD}' among its input features; got {list((self.input_features or {}).keys())}."
            )
        for key, ft in (self.input_features or {}).items():
            if key != OBS_POINT_CLOUD and ft.type in (FeatureType.STATE, FeatureType.ENV) and len(ft.shape) != 1:
                raise ValueError(f"'{key}' must be a flat vector; got shape {tuple(ft.shape)}.")
        cloud = self.point_cloud_feature
        if cloud is not None:
            shape = tuple(cloud.shape)
            if cloud.type is not FeatureType.STATE:
                raise ValueError(
                    f"'{OBS_POINT_CLOUD}' must be a STATE feature (how LeRobot types a float array that is not "
                    f"an image); got {cloud.type}."
                )
            if len(shape) != 2 or shape[1] not in POINT_CLOUD_CHANNELS:
                raise ValueError(
                    f"'{OBS_POINT_CLOUD}' must have shape (num_points, 3) (xyz) or (num_points, 6) (xyz + rgb); "
                    f"got {shape}."
                )
            if shape[0] != self.point_cloud_num_points:
                raise ValueError(
                    f"'{OBS_POINT_CLOUD}' has {shape[0]} points (shape {shape}) but OneStepFlowConfig."
                    f"point_cloud_num_points={self.point_cloud_num_points}; set the field to the data's count."
                )
            if self.use_point_cloud_color and shape[1] != 6:
                raise ValueError(
                    f"OneStepFlowConfig.use_point_cloud_color=True needs a (num_points, 6) '{OBS_POINT_CLOUD}' "
                    f"(xyz + rgb); got shape {shape}."
                )
        images = self.image_features
        if images:
            first_key, first = next(iter(images.items()))
            for key, ft in images.items():
                if len(ft.shape) != 3 or ft.shape[0] != 3:
                    raise ValueError(f"Camera '{key}' must have shape (3, H, W); got {tuple(ft.shape)}.")
                if tuple(ft.shape) != tuple(first.shape):
                    raise ValueError(
                        f"All cameras must share one shape: '{key}' has {tuple(ft.shape)} but "
                        f"'{first_key}' has {tuple(first.shape)}."
                    )
            if self.crop_shape is not None and (
                self.crop_shape[0] > first.shape[1] or self.crop_shape[1] > first.shape[2]
            ):
                raise ValueError(
                    f"OneStepFlowConfig.crop_shape={self.crop_shape} does not fit the camera images of shape "
                    f"{tuple(first.shape)}."
                )

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        # The chunk starts at the current step: every predicted action lies in the future.
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None


def flow_part_size(batch_size: int, flow_batch_ratio: float) -> int:
    """Number of samples of a batch that go to the flow part (Algorithm 4, line 3)."""
    return int(round(batch_size * flow_batch_ratio))
