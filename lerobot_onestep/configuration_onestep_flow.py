"""Configuration of the one-step (1 NFE) flow policy `onestep_flow`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig, LRSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .errors import OneStepFlowConfigError
from .losses import (
    CFM_NEGATIVES,
    CONSISTENCY_DISTANCES,
    ENERGY_REFERENCES,
    MEANFLOW_VELOCITIES,
    RCAF_ANCHORS,
    RCAF_FORMS,
    RCAF_TAILS,
)
from .pointcloud import OBS_POINT_CLOUD, POINT_CLOUD_CHANNELS
from .schedule import WarmupStableDecaySchedulerConfig

CONSISTENCY_TARGETS = ("rcaf", "maniflow", "meanflow")
POINT_CLOUD_ENCODERS = ("dp3",)
NONFINITE_ACTION_MODES = ("raise", "hold")
SCHEDULER_TYPES = ("cosine", "wsd")
# The paper's recipe in the fields where this plugin offers departures from it: the objective of Algorithm 4
# with RCAF as written (Eq. 6-8) and the cosine learning-rate decay. Every named recipe (the bench's
# methods, `bench.recipes`, `OneStepFlowConfig.paper_preset()`) spells it out from here, so that it keeps
# its meaning whatever the defaults. As lerobot-train flags: `--policy.rcaf_anchor=data
# --policy.rcaf_form=residual --policy.rcaf_tail=span --policy.recursive_steps=2
# --policy.rcaf_query_fraction=0 --policy.consistency_loss=l2 --policy.consistency_warmup_steps=0
# --policy.energy_weight=0 --policy.scheduler_type=cosine`.
PAPER_OBJECTIVE = {
    "rcaf_anchor": "data",
    "rcaf_form": "residual",
    "rcaf_tail": "span",
    "recursive_steps": 2,
    "rcaf_query_fraction": 0.0,
    "consistency_loss": "l2",
    "consistency_warmup_steps": 0,
    "energy_weight": 0.0,
    "scheduler_type": "cosine",
}
# `PAPER_OBJECTIVE` in its loss fields only, less the learning-rate schedule: what the bench's quick screen
# (`bench.recipes`, which has no schedule) trains, and what the model card checks to call a checkpoint's
# objective the paper's whatever schedule it trained on.
PAPER_LOSS_OBJECTIVE = {k: v for k, v in PAPER_OBJECTIVE.items() if k != "scheduler_type"}
# The departures from the paper's RCAF target that the benchmark names (docs/method.md, "Where we depart from
# the paper"), in the fields of `PAPER_OBJECTIVE` less the schedule (they train on the config's): every bench
# method, `bench.recipes` and the tests build them from here. The flow-map recipe: the anchor step along the
# teacher's own instantaneous velocity, the unit-gain direct form, and a quarter of the consistency part at the
# inference query (t_s, dt) = (0, 1); the paper's span-conditioned 2-step tail and squared error.
FLOWMAP_OBJECTIVE = {
    "rcaf_anchor": "model",
    "rcaf_form": "direct",
    "rcaf_tail": "span",
    "recursive_steps": 2,
    "rcaf_query_fraction": 0.25,
    "consistency_loss": "l2",
    "consistency_warmup_steps": 0,
    "energy_weight": 0.0,
}
# The distillation recipe: the flow-map recipe with an instantaneous 9-step tail, so that the one-step target
# is 10 Euler steps of the flow part's own velocity field (what fm10 samples).
DISTILL_OBJECTIVE = {**FLOWMAP_OBJECTIVE, "rcaf_tail": "instantaneous", "recursive_steps": 9}
# The distillation recipe regressed with absolute error, its target warmed up from the sample's x1 - x0 over the
# first 500 optimizer steps: the config's default objective from 2026-12-17 to 2026-12-23, measured against the
# paper's objective on the same demos, steps and seeds (bench size, 3,000 steps, three training seeds;
# docs/benchmarks.md, "The default objective against the paper's"): level on push-v3 (0.96 against 0.97) and
# assembly-v3 (0.99 against 1.00), ahead on SO-101 (0.54 against 0.39) and on the two multimodal tasks (the point
# mass 0.82 against 0.69, the wall task 0.91 against 0.79). The bench's `onestep_flow_distill_w500_l1`.
DISTILL_L1_OBJECTIVE = {**DISTILL_OBJECTIVE, "consistency_loss": "l1", "consistency_warmup_steps": 500}
# The config's default objective (not the paper's): `DISTILL_L1_OBJECTIVE` plus the energy score of the student's
# one-step chunks from 8 noise draws per observation against the observation's demonstrated chunk, at weight 1
# (`energy_weight`, `energy_reference="data"`, `energy_draws`). Measured against `DISTILL_L1_OBJECTIVE` on the same
# demos, steps and seeds (docs/benchmarks.md, "The default objective since 2026-12-23"): the wall task's routes at
# 10,000 steps (route-share distance 0.08-0.10 on three seeds against 0.18-0.27, success 0.96 against 0.97), the
# unimodal Meta-World tasks level at 3,000 steps, SO-101 level at 10,000 steps on the seed measured.
# `OneStepFlowConfig()` has these values; `PAPER_OBJECTIVE` (or `paper_preset()`, the bench's
# `onestep_flow_paper`) restores the paper's.
DEFAULT_OBJECTIVE = {**DISTILL_L1_OBJECTIVE, "energy_weight": 1.0, "energy_reference": "data", "energy_draws": 8}
# MeanFlow's average-velocity target (`losses.meanflow_target`, not in the paper) with the EMA teacher's
# instantaneous velocity, MeanFlow's adaptive loss weight and the flow-map recipe's query coverage.
MEANFLOW_OBJECTIVE = {
    "consistency_target": "meanflow",
    "consistency_loss": "l2",
    "consistency_warmup_steps": 0,
    "meanflow_velocity": "model",
    "meanflow_loss_power": 1.0,
    "rcaf_query_fraction": 0.25,
    "energy_weight": 0.0,
}


@PreTrainedConfig.register_subclass("onestep_flow")
@dataclass
class OneStepFlowConfig(PreTrainedConfig):
    """Configuration for `OneStepFlowPolicy`, a DiTX flow policy that acts with one network call.

    Defaults are the paper's (appendix, "Detailed hyperparameters", RoboTwin column) except two measured
    departures: the learning-rate schedule, "wsd" instead of a cosine decay (see `scheduler_type`), and the
    consistency part's objective, `DEFAULT_OBJECTIVE`: the distillation recipe (`rcaf_anchor="model"`,
    `rcaf_form="direct"`, `rcaf_tail="instantaneous"`, `recursive_steps=9`, `rcaf_query_fraction=0.25`: the
    one-step target is the EMA teacher's 10-step Euler sampler) regressed with absolute error
    (`consistency_loss="l1"`) after a 500-step warm-up (`consistency_warmup_steps`), plus the energy score of
    the one-step map from 8 noise draws per observation against the demonstrated chunk (`energy_weight=1`,
    `energy_reference="data"`, `energy_draws=8`, since 2026-12-23). Against the paper's objective it kept
    push-v3 and assembly-v3 level and beat it on SO-101 and on multimodal demonstrations; the energy score
    then kept the three-route wall task's route shares at 10,000 steps (docs/benchmarks.md, "The default
    objective against the paper's" and "The default objective since 2026-12-23").
    `OneStepFlowConfig.paper_preset()` is the paper's objective and schedule whatever the defaults
    (`PAPER_OBJECTIVE` its fields, as lerobot-train flags in the comment above it; the bench's
    `onestep_flow_paper`); `DISTILL_L1_OBJECTIVE` is the default of 2026-12-17 to 2026-12-23, without the
    energy score (`--policy.energy_weight=0`). They describe a
    DiTX of about 180M parameters (plus 11M per ResNet-18) that takes tens of seconds a training step
    on a CPU at batch 64; for CPU work use the named preset `OneStepFlowConfig.cpu_preset()` or the
    flags `--policy.n_layers=4 --policy.dim_model=256 --policy.n_heads=4`.

    Inputs are any of `observation.state` (STATE), `observation.environment_state` (ENV), camera
    features (VISUAL, all of one shape) and a point cloud `observation.point_cloud`; the output is
    `action`. Each input yields one conditioning token per observation step; cameras go through a
    ResNet-18 first, the point cloud through DP3's point encoder. LeRobot has no point-cloud feature
    type, so a dataset's point cloud arrives as a STATE feature of shape (num_points, 3) or
    (num_points, 6); it is recognised by its key, is not the robot state, and is never normalised by
    the processors (per-element statistics over the index of an unordered point set mean nothing).

    Flow convention (paper Eq. 2): x_t = (1 - t) x0 + t x1 with t = 0 pure noise, t = 1 data; the network
    predicts a velocity v(x_t, t, dt, c), where the span dt = 0 asks for the instantaneous velocity and
    dt > 0 for the average velocity over [t, t + dt]. One-step inference is x1 = x0 + v(x0, 0, 1, c).

    Args:
        n_obs_steps: Number of observation steps (the current one and the ones before it) fed to the
            policy. Paper: 2.
        horizon: Length H of the predicted action chunk, counted from the current step. Paper: 16.
        n_action_steps: Actions of each chunk executed before the next chunk is predicted; at most
            `horizon`. The paper executes 16 of 16 on RoboTwin and 3 of 4 on Adroit; 8 of 16 is Diffusion
            Policy's closed-loop default and what we use.
        normalization_mapping: Normalisation mode per feature type. Actions and states are min-max
            scaled to [-1, 1] so that the unit Gaussian prior covers the data; images use mean/std.
        vision_backbone: torchvision ResNet variant encoding each camera image ("resnet18" in the paper).
        pretrained_backbone_weights: torchvision weights name for the backbone (e.g.
            "ResNet18_Weights.IMAGENET1K_V1"); None trains from scratch. Off by default since weights
            would be downloaded.
        use_group_norm: Replace the backbone's BatchNorm with GroupNorm (16 channels per group), which
            behaves the same in training and evaluation with small batches.
        use_separate_rgb_encoder_per_camera: One backbone per camera instead of one shared backbone.
        crop_shape: (height, width) crop applied to images before the backbone; None disables it.
        crop_is_random: Random crop in training (always a centre crop in evaluation).
        point_cloud_encoder: Encoder of `observation.point_cloud`: "dp3", 3D Diffusion Policy's (Ze et al.
            2024) per-point MLP + max-pool + projection, the encoder the paper's 3D setting follows.
        point_cloud_num_points: Points per cloud; the feature's shape must be (point_cloud_num_points, 3)
            or (point_cloud_num_points, 6), and a batch with another count is rejected. DP3 uses 512 on
            its simulated benchmarks.
        use_point_cloud_color: Feed the rgb channels (in [0, 1]) of a (num_points, 6) cloud to the encoder;
            off, only xyz is used (DP3's default, and the only choice for a (num_points, 3) cloud).
        point_cloud_hidden_dims: Widths of the per-point MLP's layers (each Linear + LayerNorm + ReLU)
            before the max-pool; DP3: (64, 128, 256).
        point_cloud_center: World-frame point c (metres) subtracted from every xyz before the encoder.
            Clouds are stored in world coordinates, cropped to a workspace box, and not normalised by
            the processors; the encoder sees (xyz - point_cloud_center) / point_cloud_scale. The default
            (0, 0, 0) with scale 1 feeds raw cropped coordinates, as DP3 does; centre (0, 0.6375, 0.2525)
            and scale 0.5 map the Meta-World box of `lerobot_onestep.sim.pointcloud_camera` into [-1, 1].
        point_cloud_scale: Length s (metres) that xyz is divided by after centring (see above); > 0.
        dim_model: Width of the DiTX transformer. Paper: 768.
        n_layers: Number of DiTX blocks. Paper: 12.
        n_heads: Attention heads per block; must divide `dim_model`. Paper: 8.
        mlp_ratio: Hidden width of each block's MLP relative to `dim_model`.
        dropout: Dropout inside attention and MLP.
        timestep_embed_dim: Size of the sinusoidal embeddings of t and dt before their MLPs. Paper: 128.
        num_inference_steps: Euler steps used to generate a chunk; 1 is the method's 1-NFE mode, N > 1
            takes N steps of span 1/N (N network calls) for comparisons.
        use_ema_for_inference: Act with the EMA weights (as Diffusion Policy and ManiFlow evaluate)
            rather than the student's. An inference setting only, for any checkpoint. Measured at bench size
            (docs/benchmarks.md, "Acting with the student's weights"): at the end of a 10,000-step run the
            student's weights kept more of a rare route (the wall task's route-share distance 0.15 against
            0.23, three seeds) at the same success; at the end of 3,000-step runs and at mid-run checkpoints
            they did worse (0.93 against 0.97; one mid-run seed 0.26 against 0.74), so the EMA stays the default.
        on_nonfinite_action: What `select_action` does when the network outputs NaN/inf: "raise" a
            RuntimeError, or "hold" the last finite action and log an error.
        noise_scale: Standard deviation of the starting noise x0 when acting (not in the paper, whose x0 is a
            standard normal: 1.0, the default). 0 acts deterministically, one chunk per observation (as ACT
            does with its latent at zero): on multimodal demonstrations that is one route for every episode.
            Scales between 0 and 1 move x0 towards where a one-step map splits between routes and gave more
            blends, not fewer (docs/benchmarks.md, "Inference noise"). An inference setting only, for any
            checkpoint (`--policy.noise_scale=0`); an explicit `noise=` argument is used as given.
        episode_noise: Draw the starting noise x0 once per episode (at the first chunk after `reset()`,
            which LeRobot calls on every env reset) and start every chunk of that episode from it, instead
            of a fresh draw per chunk (False, the default, as the paper and LeRobot's flow policies do).
            Not in the paper. On multimodal demonstrations a fresh draw per chunk re-chooses the route at
            every re-plan while the state is still ambiguous; the same x0 keeps choosing the same basin.
            Measured on the wall task's three routes (docs/benchmarks.md, "What did not bring the left route
            back"): no change (the rare route 1 of 50 rollouts against 0), so it stays off. For a real arm it
            makes an episode's chunks start from one x0, so that re-plans differ only through the observation.
            An inference setting only, for any checkpoint (`--policy.episode_noise=true`); `noise_scale`
            applies to the drawn noise, and an explicit `noise=` argument to `select_action` is used as given.
        ema_decay: Decay beta of the EMA teacher. Paper: 0.9999.
        ema_warmup: Ramp the decay as min(ema_decay, (1 + n) / (10 + n)) over optimizer steps n (the
            rule of diffusers' EMAModel), so that a short run's EMA is not stuck at initialisation.
        use_rcaf: Enable the consistency part of the batch (span-conditioned training). With
            `consistency_target="rcaf"` this is the paper's RCAF (Algorithm 1).
        use_dtfc: Enable Dual-Timestep Frequency Consistency (Algorithm 2) on the flow part.
        use_cfm: Enable the contrastive hinge of Contrastive Flow Matching (Algorithm 3) on the flow
            part; without it the flow part uses plain flow matching (paper Eq. 3).
            With all three switches off the objective is plain conditional flow matching over the whole
            batch, the 10-step baseline of the paper's ablation.
        consistency_target: Target of the consistency part: "rcaf" (the paper), "maniflow" (ManiFlow's
            consistency-flow target, the predecessor it is compared against) or "meanflow" (not in the paper:
            MeanFlow's average-velocity identity u = v + dt (d_x u . v + d_t u - d_dt u) as MP1 uses it,
            `losses.meanflow_target`, its total derivative a jvp through the EMA teacher; spans and starts
            are sampled as for RCAF, `rcaf_query_fraction` included).
        flow_batch_ratio: Fraction r_flow of each batch used for the flow part (CFM + DTFC); the rest
            is the consistency part. Paper: 0.75.
        dt_min: Smallest span sampled for RCAF, span ~ U[dt_min, 1]. Not given in the paper; 0.05 keeps
            the anchor step (rho * span) and each of the N tail steps above 0.005.
        anchor_ratio: rho, the anchor step's share of the span (Eq. 7). Paper: 0.2. Must lie in (0, 1):
            the paper reports divergence as rho -> 0, since the target's gain is 1/rho.
        recursive_steps: N, the number of teacher steps in RCAF's recursive tail. Paper: 2; default 9 (with the
            model anchor, the one-step target is then 10 Euler steps: `DEFAULT_OBJECTIVE`).
        residual_clamp: gamma, the bound on the residual correction xi. Paper: 5.0.
        rcaf_anchor: Velocity of RCAF's anchor step (`losses.rcaf_target`): "data", the sample's OT velocity
            x1 - x0 (the paper); "model", the EMA teacher's instantaneous velocity v(x_s, t_s, 0), whose
            fixed point is the flow map instead of a blend of modes (the default); "scheduled", a blend that
            moves from the data velocity to the model's over `rcaf_anchor_warmup_steps`. See docs/method.md,
            "Where we depart from the paper".
        rcaf_form: "residual", the paper's v_long - clamp(xi); "direct" (the default), the unit-gain target
            rho * v_anchor + D_rec / dt with the same fixed point and no v_long call.
        rcaf_tail: Velocity of the recursive tail's N steps: "span", the teacher's span-conditioned
            v(x, t, dt/N) (the paper); "instantaneous" (the default), its v(x, t, 0). With the model anchor
            and the direct form the target is then N + 1 Euler steps of the flow part's own velocity: the
            one-step student distills the flow part's multi-step sampler.
        consistency_warmup_steps: Optimizer steps over which the consistency part's target moves linearly from
            the sample's OT velocity x1 - x0 (at the query (0, 1): the conditional mean chunk, what 1-NFE flow
            matching learns) to the teacher's target (RCAF, ManiFlow or MeanFlow); 0 (the paper): the
            teacher's target from the first step. Not in the paper: a young teacher's target is noise that
            the network shared with the flow part also fits. Default 500: on push-v3 it removed the 0.10 that
            the absolute-error distillation recipe lost at 3,000 steps without it. Measured in 1,000- to
            10,000-step runs only; a run much shorter than 1,000 steps spends half of itself or more warming
            up, so shrink it with the run.
        rcaf_anchor_warmup_steps: Optimizer steps over which a "scheduled" anchor's model share grows
            linearly from 0 to 1; 0 means the model velocity from the first step. Ignored by the others.
        rcaf_query_fraction: Share of the consistency part drawn exactly at (t_s, dt) = (0, 1), the only
            query of 1-NFE inference; the rest keeps dt ~ U[dt_min, 1], t_s ~ U[0, 1 - dt]. 0: the paper;
            default 0.25.
        teacher_path: Two-stage distillation (not in the paper): a finished onestep_flow checkpoint directory
            (`.../checkpoints/<step>/pretrained_model`, a `checkpoints/<step>` folder, or the teacher run's
            lerobot-train `--output_dir`, read at its `checkpoints/last`; typically plain flow matching, the
            fm10 of the benchmark) that replaces the EMA teacher in the consistency part's target, frozen, and whose
            weights (the EMA's, if it acts with them) initialise the student at step 0. It must share the
            student's features, architecture and normalisation statistics (the same dataset); a flow-matching
            teacher needs a target that queries it at dt = 0 only, the distillation recipe (`rcaf_anchor=model`,
            `rcaf_form=direct`, `rcaf_tail=instantaneous`), which the defaults are. Measured at 10,000 student
            steps after a 10,000-step fm teacher, the defaults' absolute error beat the distillation recipe's
            squared error (`docs/benchmarks.md`, "Two-stage distillation at 10,000 steps"). Read only by
            training: a saved student does not need the teacher to act. None: one-stage training with the EMA
            teacher.
        teacher_freeze_step: Two-stage distillation in one run (not in the paper): an optimizer step K > 0
            before which the whole batch trains the flow part (flow matching, with CFM and DTFC as set), and at
            which the student is set to the EMA's weights and the EMA stops updating: from K on the frozen EMA
            is the consistency part's teacher, as `teacher_path`'s checkpoint is for a second run, and
            `consistency_warmup_steps` counts from K. A policy past K acts with the student's weights whatever
            `use_ema_for_inference` says (the frozen EMA is the flow-matching teacher, whose one-step chunk is
            1-NFE flow matching's); before K it follows `use_ema_for_inference`. Costs no extra memory and no
            second command; steps before K cost what flow matching costs. Needs use_rcaf=True; not with
            `teacher_path`. 0 (the default): off, one-stage training. The benchmark's `onestep_flow_freezeNN`
            sets K to NN% of its run (`docs/benchmarks.md`, "Two-stage distillation in one run").
        consistency_loss: Distance of the consistency part's regression onto an RCAF or ManiFlow target
            (`losses.rcaf_loss`): "l2", the squared error of the paper's Eq. 6, or "l1" (the default), the
            absolute error (not in the paper; ACT's loss), which where the student cannot resolve a target that
            jumps between modes settles on one of them instead of their mean. MeanFlow keeps its own weighted
            squared error (`meanflow_loss_power`), so "l1" with `consistency_target="meanflow"` is refused: set
            `consistency_loss=l2` with it (`MEANFLOW_OBJECTIVE` does).
        energy_weight: Weight of a distributional term on the one-step map (not in the paper;
            `losses.energy_distance`): each observation of the consistency part is also queried at
            (t_s, dt) = (0, 1) from `energy_draws` fresh noise draws, and the energy distance between the
            student's one-step chunks and the teacher's targets for the same draws (the RCAF target, warm-up
            included; or the demonstrated chunk, `energy_reference`) is added to the loss with this weight. The
            paired regression alone lets a student that cannot place the boundary between two routes in noise
            space give the noise it cannot resolve to the majority route; the energy distance charges for the
            route's missing share instead. 1 (the default, `DEFAULT_OBJECTIVE`, with `energy_reference="data"`
            and `energy_draws=8`); 0 turns it off (the default of 2026-12-17 to 2026-12-23,
            `DISTILL_L1_OBJECTIVE`). It trains only on the RCAF consistency part (`use_rcaf` and
            `consistency_target="rcaf"`, `uses_energy`): plain flow matching, ManiFlow's and MeanFlow's targets
            ignore it. Each draw adds one chunk to the student's batched call (and, against the teacher, to the
            teacher's target calls).
            Measured against the teacher's targets (`energy_reference="teacher"`) with weight 1: at 10,000 steps
            the wall task 0.98 on three seeds at route-share distance 0.11 / 0.16 / 0.14 (without the term:
            1.00 / 0.98 / 0.92 at 0.25 / 0.27 / 0.18), but at 3,000 steps it costs the unimodal tasks (push-v3
            0.69 against 0.96, SO-101 0.41 against 0.54, three seeds); against the demonstrated chunk with 8
            draws, the default, see `energy_reference`; docs/benchmarks.md, "An energy-distance term on the
            one-step map".
        energy_draws: Noise draws per observation for `energy_weight` (an integer >= 2: the term compares the
            student's draws with each other). Default 8: against the data (`energy_reference="data"`) 2 draws
            let the point mass blend at 3,000 steps (0.67 +- 0.14 over three seeds against 0.81 +- 0.05 with
            8). Each draw adds a chunk per observation of the consistency part to the student's call (8 draws
            against the data: 4.58x plain flow matching's FLOPs a step at CPU size, without the term 2.58x;
            about 1.3x the wall-clock step at bench size). Ignored while the term is off (`uses_energy`).
        energy_power: Exponent b on each chunk distance in the energy term, in (0, 2) (`losses.energy_distance`):
            1 (the default) is the energy distance, whose per-sample pull and push keep their size however well
            the student's chunks already match the teacher's; b > 1 is the generalized energy distance, whose
            force fades with the chunks' spread (2 would compare only the means, and is refused). Ignored while
            the term is off (`uses_energy`). Measured at 1.5 with weight 1 against the teacher's targets (3,000
            steps): no better than 1 on push-v3 (0.75 +- 0.06 against 0.69 +- 0.10, three seeds; without the
            term 0.96) and below it on the point mass
            (0.85 +- 0.07 against 0.92 +- 0.02, three seeds); docs/benchmarks.md, "An energy-distance term on
            the one-step map".
        energy_start_step: Optimizer step from which the energy term is added (an integer >= 0; 0, the default:
            from the first step). Before it the step is the same as without the term, and costs the same. A
            late start leaves the early learning to the rest of the objective. Measured at half the run with
            weight 1 against the teacher's targets: push-v3 at 3,000 steps 0.89 +- 0.06 over three seeds (from
            the start 0.69, without the term 0.96), the wall task at 10,000 steps 0.94 at route-share distance
            0.08 and 0.98 at 0.27 on two seeds (without the term 1.00 at 0.25 and 0.98 at 0.27);
            docs/benchmarks.md, "An energy-distance term on the one-step map". Ignored while the term is off
            (`uses_energy`).
        energy_reference: What the energy term compares the student's one-step chunks with: "data" (the
            default), the observation's own demonstrated chunk, one sample of the demos' distribution for that
            observation; or "teacher", the teacher's RCAF targets for the same noise draws. With "data" the
            term is the energy score, a proper scoring rule: in expectation over the demos its minimum is the
            demos' own distribution of chunks for each observation, however good or bad the teacher still is.
            Its pull is a regression of each one-step chunk onto the demo by their RMS distance, its push keeps
            an observation's draws from collapsing to their mean. It adds no teacher calls (the draws are
            only in the student's call). Measured with weight 1 and 2 draws at 3,000 steps, three seeds: push-v3
            0.94 +- 0.05 (without the term 0.96 +- 0.02, against the teacher 0.69 +- 0.10), the point mass 0.67
            +- 0.14 with its route shares kept but more blends (without the term 0.82 +- 0.04, against the
            teacher 0.92 +- 0.02). With `energy_draws=8`, the default: the wall task at 10,000 steps
            0.96 +- 0.02 over three seeds at route-share distance 0.10 / 0.08 / 0.08 (without the term 0.97 +-
            0.04 at 0.25 / 0.27 / 0.18, fm10 1.00 at 0.09-0.15); at 3,000 steps push-v3 0.97 +- 0.01, assembly-v3
            1.00, the point mass 0.81 +- 0.05 without the blends (at 10,000 steps 0.95 +- 0.01 at distance
            0.02-0.06 over three seeds, without the term 0.93 +- 0.02, fm10 1.00 +- 0.01 at 0.01-0.04), SO-101
            (state) 0.43 +- 0.09 against 0.54 +- 0.10 without the term at 3,000 steps but 0.60 against 0.54 at
            10,000 on the one seed measured with both on one machine (its seed 1001: 0.54); docs/benchmarks.md,
            "The default objective since 2026-12-23". Ignored while the term is off (`uses_energy`).
        meanflow_velocity: Instantaneous velocity v in the MeanFlow target (and the jvp's tangent): "data",
            the sample's x1 - x0 (MeanFlow, MP1), or "model", the EMA teacher's v(x_t, t, 0), which carries no
            variance from x1. See docs/method.md, "MeanFlow". Ignored by the other targets.
        meanflow_loss_power: p of MeanFlow's adaptive loss weight 1 / (e + 1e-3)^p on each sample's squared
            error e (`losses.meanflow_loss`); 1 is MeanFlow's, 0 plain squared error (which diverged on the
            quick screen: the target is built from the network's own derivative). Ignored by the other targets.
        freq_weight: lambda_freq, the base weight of the DTFC loss. Paper: 0.2.
        freq_warmup_steps: Optimizer steps of DTFC's linear curriculum alpha_curr = min(1, step /
            freq_warmup_steps). The paper warms up for 200 of 1010 epochs (about 20% of training); our
            default 20,000 is 20% of lerobot-train's default 100,000 steps. 0 disables the warm-up.
        focal_alpha: alpha of DTFC's focal weight (1 + E / max E)^alpha. Paper: 2.0.
        mask_sigma: sigma of DTFC's Gaussian timestep mask over normalised band indices. Paper: 0.3.
        cfm_margin: m, the margin of the CFM hinge max(0, m - L_neg). Paper: 0.4.
        cfm_weight: lambda_CFM, the weight of the hinge. Paper: 0.1.
        cfm_negatives: CFM's negatives (`losses.cfm_terms`): "rolled_target", another sample's x1 - x0 (the
            paper; its hinge is almost never active, see docs/method.md), or "shared_noise", another
            sample's action reached from this sample's noise, roll(x1) - x0.
        optimizer_lr: AdamW learning rate. Paper: 5e-5.
        optimizer_betas: AdamW betas.
        optimizer_eps: AdamW epsilon.
        optimizer_weight_decay: AdamW weight decay.
        optimizer_grad_clip_norm: Gradient clipping norm applied by lerobot-train.
        scheduler_type: Learning-rate schedule: "wsd" (default), warm-up, stable at `optimizer_lr`, then a
            cosine decay to `scheduler_decay_lr` over the last `scheduler_decay_fraction` of the run,
            whatever its length (`lerobot_onestep.schedule`); or "cosine", LeRobot's cosine decay with
            warm-up over `scheduler_decay_steps`, the paper's kind, which compresses the whole decay into
            a shorter run (a 1,000-step run is below half its peak from step 500 on). Departure from the
            paper, measured on push-v3 at 1,000 steps (bench size, 30 demos, 50 episodes): plain flow
            matching at 1 NFE 0.38 with the cosine at 2e-4, 0.76 at a constant 2e-4, 0.96 with "wsd" at
            1e-3 (docs/benchmarks.md, "Learning-rate schedule"). A 100k-step run is at its peak for 90%
            of it either way. The peak itself depends on the model and the run: `optimizer_lr`'s 5e-5 is
            the paper's for its 180M-parameter DiTX; small models in short runs want far more (the
            benchmark's bench size: 2e-4 to 1e-3).
        scheduler_warmup_steps: Linear learning-rate warm-up steps ("cosine": scaled down for shorter
            runs; "wsd": at most 5% of the run).
        scheduler_decay_steps: Length of the cosine decay (scaled down for shorter runs); "cosine" only.
        scheduler_decay_lr: Learning rate at the end of the decay.
        scheduler_decay_fraction: Share of the run, at its end, over which "wsd" decays; 0 keeps the
            peak to the end (a constant learning rate after the warm-up). Ignored by "cosine". 0.3 sent
            more of the wall task's rollouts down its rare route at 10,000 steps (route-share distance 0.17
            against 0.23, three seeds) for 0.03 less success (docs/benchmarks.md, "A longer learning-rate
            decay"); not the default: still above the 0.15 the benchmark asks for, and the point mass lost
            0.07 with it (0.87 against 0.94, one seed).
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
    crop_is_random: bool = True

    # Point-cloud encoder (DP3).
    point_cloud_encoder: str = "dp3"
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
    episode_noise: bool = False

    # EMA teacher.
    ema_decay: float = 0.9999
    ema_warmup: bool = True

    # Objective (Algorithm 4) and its ablation switches.
    use_rcaf: bool = True
    use_dtfc: bool = True
    use_cfm: bool = True
    consistency_target: str = "rcaf"
    flow_batch_ratio: float = 0.75
    dt_min: float = 0.05
    anchor_ratio: float = 0.2
    recursive_steps: int = DEFAULT_OBJECTIVE["recursive_steps"]
    residual_clamp: float = 5.0
    rcaf_anchor: str = DEFAULT_OBJECTIVE["rcaf_anchor"]
    rcaf_form: str = DEFAULT_OBJECTIVE["rcaf_form"]
    rcaf_tail: str = DEFAULT_OBJECTIVE["rcaf_tail"]
    rcaf_anchor_warmup_steps: int = 0
    consistency_warmup_steps: int = DEFAULT_OBJECTIVE["consistency_warmup_steps"]
    rcaf_query_fraction: float = DEFAULT_OBJECTIVE["rcaf_query_fraction"]
    teacher_path: str | None = None
    teacher_freeze_step: int = 0
    consistency_loss: str = DEFAULT_OBJECTIVE["consistency_loss"]
    energy_weight: float = DEFAULT_OBJECTIVE["energy_weight"]
    energy_draws: int = DEFAULT_OBJECTIVE["energy_draws"]
    energy_power: float = 1.0
    energy_start_step: int = 0
    energy_reference: str = DEFAULT_OBJECTIVE["energy_reference"]
    meanflow_velocity: str = "model"
    meanflow_loss_power: float = 1.0
    freq_weight: float = 0.2
    freq_warmup_steps: int = 20_000
    focal_alpha: float = 2.0
    mask_sigma: float = 0.3
    cfm_margin: float = 0.4
    cfm_weight: float = 0.1
    cfm_negatives: str = "rolled_target"

    # Training presets.
    optimizer_lr: float = 5e-5
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int = 500
    scheduler_decay_steps: int = 100_000
    scheduler_decay_lr: float = 5e-6
    scheduler_type: str = "wsd"
    scheduler_decay_fraction: float = 0.1

    # LeRobot's default (True) makes lerobot-train fail without a repo id.
    push_to_hub: bool = False

    @classmethod
    def cpu_preset(cls, **overrides) -> OneStepFlowConfig:
        """A CPU-sized model (4 layers, 4 heads, 256 wide) with the default objective unchanged."""
        values = {"n_layers": 4, "n_heads": 4, "dim_model": 256, "device": "cpu"}
        values.update(overrides)
        return cls(**values)

    @classmethod
    def paper_preset(cls, **overrides) -> OneStepFlowConfig:
        """The paper's objective and schedule (`PAPER_OBJECTIVE`), whatever the defaults: RCAF with the data
        anchor, the residual form, a span-conditioned 2-step tail, squared error, no query coverage, and
        the cosine decay; `overrides` on top."""
        values = dict(PAPER_OBJECTIVE)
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

        check("n_obs_steps", is_int(self.n_obs_steps) and self.n_obs_steps >= 1, "an integer >= 1")
        check("horizon", is_int(self.horizon) and self.horizon >= 1, "an integer >= 1")
        check(
            "n_action_steps",
            is_int(self.n_action_steps) and 1 <= self.n_action_steps <= self.horizon,
            f"an integer in [1, horizon={self.horizon}]",
        )
        for key, mode in self.normalization_mapping.items():
            if key not in FeatureType.__members__ or mode not in {*NormalizationMode, *(m.value for m in NormalizationMode)}:
                raise OneStepFlowConfigError(
                    f"OneStepFlowConfig.normalization_mapping has entry {key!r}: {mode!r}; expected keys among "
                    f"{list(FeatureType.__members__)} mapped to one of {[m.value for m in NormalizationMode]}."
                )
            self.normalization_mapping[key] = NormalizationMode(mode)
        check(
            "vision_backbone",
            isinstance(self.vision_backbone, str) and self.vision_backbone.startswith("resnet"),
            "a torchvision ResNet name such as 'resnet18'",
        )
        check(
            "pretrained_backbone_weights",
            self.pretrained_backbone_weights is None
            or (isinstance(self.pretrained_backbone_weights, str) and "_Weights." in self.pretrained_backbone_weights),
            "None or a torchvision weights name such as 'ResNet18_Weights.IMAGENET1K_V1'",
        )
        if self.crop_shape is not None:
            self.crop_shape = tuple(self.crop_shape)
            check(
                "crop_shape",
                len(self.crop_shape) == 2 and all(is_int(d) and d > 0 for d in self.crop_shape),
                "None or a pair of positive integers (height, width)",
            )
        check("point_cloud_encoder", self.point_cloud_encoder in POINT_CLOUD_ENCODERS, f"one of {POINT_CLOUD_ENCODERS}")
        check(
            "point_cloud_num_points",
            is_int(self.point_cloud_num_points) and self.point_cloud_num_points >= 1,
            "an integer >= 1",
        )
        check("use_point_cloud_color", isinstance(self.use_point_cloud_color, bool), "True or False")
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
        check(
            "num_inference_steps",
            is_int(self.num_inference_steps) and self.num_inference_steps >= 1,
            "an integer >= 1",
        )
        check("on_nonfinite_action", self.on_nonfinite_action in NONFINITE_ACTION_MODES, f"one of {NONFINITE_ACTION_MODES}")
        check("noise_scale", is_real(self.noise_scale) and self.noise_scale >= 0, "a number >= 0")
        check("episode_noise", isinstance(self.episode_noise, bool), "True or False")
        check("ema_decay", is_real(self.ema_decay) and 0 <= self.ema_decay < 1, "a number in [0, 1)")
        check("consistency_target", self.consistency_target in CONSISTENCY_TARGETS, f"one of {CONSISTENCY_TARGETS}")
        check("flow_batch_ratio", is_real(self.flow_batch_ratio) and 0 < self.flow_batch_ratio < 1, "a number in (0, 1)")
        check("dt_min", is_real(self.dt_min) and 0 < self.dt_min <= 1, "a number in (0, 1]")
        check(
            "anchor_ratio",
            is_real(self.anchor_ratio) and 0 < self.anchor_ratio < 1,
            "a number in (0, 1) (the RCAF target's gain is 1/anchor_ratio; it diverges as anchor_ratio -> 0)",
        )
        check("recursive_steps", is_int(self.recursive_steps) and self.recursive_steps >= 1, "an integer >= 1")
        check("residual_clamp", is_real(self.residual_clamp) and self.residual_clamp > 0, "a number > 0")
        check("rcaf_anchor", self.rcaf_anchor in RCAF_ANCHORS, f"one of {RCAF_ANCHORS}")
        check("rcaf_form", self.rcaf_form in RCAF_FORMS, f"one of {RCAF_FORMS}")
        check("rcaf_tail", self.rcaf_tail in RCAF_TAILS, f"one of {RCAF_TAILS}")
        check(
            "consistency_warmup_steps",
            is_int(self.consistency_warmup_steps) and self.consistency_warmup_steps >= 0,
            "an integer >= 0",
        )
        check(
            "rcaf_anchor_warmup_steps",
            is_int(self.rcaf_anchor_warmup_steps) and self.rcaf_anchor_warmup_steps >= 0,
            "an integer >= 0",
        )
        check(
            "rcaf_query_fraction",
            is_real(self.rcaf_query_fraction) and 0 <= self.rcaf_query_fraction <= 1,
            "a number in [0, 1]",
        )
        check(
            "consistency_loss",
            self.consistency_loss in CONSISTENCY_DISTANCES
            and (self.consistency_loss == "l2" or self.consistency_target != "meanflow"),
            f"one of {CONSISTENCY_DISTANCES}, and 'l2' with consistency_target='meanflow' (MeanFlow weights its own "
            "squared error; the default is 'l1', so set --policy.consistency_loss=l2 with it)",
        )
        check("energy_weight", is_real(self.energy_weight) and self.energy_weight >= 0, "a number >= 0")
        check("energy_draws", is_int(self.energy_draws) and self.energy_draws >= 2, "an integer >= 2")
        check(
            "energy_power",
            is_real(self.energy_power) and 0 < self.energy_power < 2,
            "a number in (0, 2) (at 2 the energy distance compares only the means)",
        )
        check(
            "energy_start_step", is_int(self.energy_start_step) and self.energy_start_step >= 0, "an integer >= 0"
        )
        check("energy_reference", self.energy_reference in ENERGY_REFERENCES, f"one of {ENERGY_REFERENCES}")
        check("meanflow_velocity", self.meanflow_velocity in MEANFLOW_VELOCITIES, f"one of {MEANFLOW_VELOCITIES}")
        check("meanflow_loss_power", is_real(self.meanflow_loss_power) and self.meanflow_loss_power >= 0, "a number >= 0")
        check("cfm_negatives", self.cfm_negatives in CFM_NEGATIVES, f"one of {CFM_NEGATIVES}")
        check(
            "teacher_path",
            self.teacher_path is None or (isinstance(self.teacher_path, str) and self.teacher_path and self.use_rcaf),
            "None, or a checkpoint directory with use_rcaf=True (the teacher serves the consistency part)",
        )
        check(
            "teacher_freeze_step",
            is_int(self.teacher_freeze_step)
            and self.teacher_freeze_step >= 0
            and (self.teacher_freeze_step == 0
                 or (self.use_rcaf and self.teacher_path is None and not self.span_queries())),
            "an integer >= 0, and 0 unless use_rcaf=True, teacher_path is None (the frozen EMA serves the "
            "consistency part, in place of a teacher checkpoint) and the target queries the teacher at dt = 0 only "
            f"(the EMA learnt no spans before the freeze; this config queries spans with {self.span_queries()}): "
            "the distillation recipe, the default's --policy.rcaf_anchor=model --policy.rcaf_form=direct "
            "--policy.rcaf_tail=instantaneous",
        )
        check("freq_weight", is_real(self.freq_weight) and self.freq_weight >= 0, "a number >= 0")
        check("freq_warmup_steps", is_int(self.freq_warmup_steps) and self.freq_warmup_steps >= 0, "an integer >= 0")
        check("focal_alpha", is_real(self.focal_alpha) and self.focal_alpha >= 0, "a number >= 0")
        check("mask_sigma", is_real(self.mask_sigma) and self.mask_sigma > 0, "a number > 0")
        check("cfm_margin", is_real(self.cfm_margin) and self.cfm_margin >= 0, "a number >= 0")
        check("cfm_weight", is_real(self.cfm_weight) and self.cfm_weight >= 0, "a number >= 0")
        check("optimizer_lr", is_real(self.optimizer_lr) and self.optimizer_lr > 0, "a number > 0")
        check(
            "scheduler_warmup_steps",
            is_int(self.scheduler_warmup_steps) and self.scheduler_warmup_steps >= 0,
            "an integer >= 0",
        )
        check(
            "scheduler_decay_steps",
            is_int(self.scheduler_decay_steps) and self.scheduler_decay_steps >= 1,
            "an integer >= 1",
        )
        check("scheduler_type", self.scheduler_type in SCHEDULER_TYPES, f"one of {SCHEDULER_TYPES}")
        check(
            "scheduler_decay_lr",
            is_real(self.scheduler_decay_lr) and self.scheduler_decay_lr >= 0,
            "a number >= 0",
        )
        check(
            "scheduler_decay_fraction",
            is_real(self.scheduler_decay_fraction) and 0 <= self.scheduler_decay_fraction <= 1,
            "a number in [0, 1]",
        )

    @property
    def uses_consistency(self) -> bool:
        """Whether training conditions the network on spans dt > 0 (and sampling therefore uses them)."""
        return self.use_rcaf

    def teacher_frozen_at(self, step: int) -> bool:
        """Whether at optimizer step `step` a `teacher_freeze_step` run has frozen its EMA into the teacher
        (step >= K > 0); False when the field is off."""
        return self.teacher_freeze_step > 0 and step >= self.teacher_freeze_step

    @property
    def uses_energy(self) -> bool:
        """Whether training adds the energy term (`energy_weight`): a weight > 0 on the RCAF consistency part
        (`use_rcaf` and `consistency_target="rcaf"`). Plain flow matching (`use_rcaf=False`), ManiFlow's and
        MeanFlow's targets train without it whatever the weight."""
        return self.energy_weight > 0 and self.use_rcaf and self.consistency_target == "rcaf"

    def span_queries(self) -> list[str]:
        """The settings under which the consistency target queries its teacher at spans dt > 0, which a teacher
        trained by flow matching alone (a `teacher_path` with use_rcaf=False, or the EMA frozen at
        `teacher_freeze_step`) never learnt; empty for the distillation recipe (the default)."""
        if self.consistency_target != "rcaf":
            return [f"consistency_target={self.consistency_target!r}"]
        out = []
        if self.rcaf_form == "residual":
            out.append("rcaf_form='residual' (its long-span prediction)")
        if self.rcaf_tail == "span":
            out.append("rcaf_tail='span'")
        return out

    def min_batch_size(self) -> int:
        """Smallest batch `forward` can split into a flow part (>= 2 for in-batch negatives) and the rest."""
        if not self.uses_consistency:
            return 2 if self.use_cfm else 1
        n = 2
        while True:
            n_flow = flow_part_size(n, self.flow_batch_ratio)
            if n_flow >= (2 if self.use_cfm else 1) and n - n_flow >= 1:
                return n
            n += 1

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> LRSchedulerConfig:
        if self.scheduler_type == "wsd":
            return WarmupStableDecaySchedulerConfig(
                num_warmup_steps=self.scheduler_warmup_steps,
                peak_lr=self.optimizer_lr,
                decay_lr=self.scheduler_decay_lr,
                decay_fraction=self.scheduler_decay_fraction,
            )
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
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
