"""Latency of one action chunk: onestep_flow at 1, 2, 4 and 10 NFE against LeRobot's Diffusion Policy and ACT.

Every number is the median wall time of `predict_action_chunk` (eval mode, torch.no_grad, batch 1,
after warm-up) on one observation window laid out like LeRobot's Meta-World env: `observation.state`
(4-d agent position) + `observation.environment_state` (39-d), two observation steps, horizon 16,
4-d actions. Diffusion Policy needs the environment state (or a camera); onestep_flow gets the same
inputs. Its U-Net widths are chosen so that its parameter count is within 25% of the CPU-size
onestep_flow's, and so is ACT's width (its default layout, `sim.methods.ACT_FEEDFORWARD_RATIO`; ACT reads
one observation step and decodes the chunk in one forward pass, its VAE encoder idle). The variants being
compared are timed round-robin (one call of each in turn), so background load affects them alike.

On CUDA (`--device cuda`) every call is synchronised before the clock stops; `--precision bf16` runs
the chunks under bfloat16 autocast and `--compile` times `torch.compile(policy.predict_action_chunk)`, as
`lerobot-rollout --use_torch_compile=true` installs it (FLOPs and DiTX calls are counted eagerly).

The onestep_flow latency includes the observation encoder, which runs once per chunk whatever the
NFE: NFE 1 costs encoder + 1 DiTX call, NFE 10 encoder + 10 calls. At NFE 1 the policy reuses DiTX's
(t, dt) conditioning across chunks (`OneStepFlowPolicy.use_inference_cache`); the ratio size's NFE 1 is
also timed with that cache off, in the same round-robin (`1_uncached`).

FLOPs per chunk come from `torch.utils.flop_counter.FlopCounterMode` (matmuls, convolutions and
attention); `roofline_fraction` is the CPU-size NFE-1 chunk's achieved FLOP/s over the FLOP/s this
machine reaches on a large float32 matmul.

The camera row (`--camera`, timed on its own) is the SO-101 `pixels_agent_pos` track's policies as
`lerobot-onestep bench success --size bench --train-arg=--policy.n_obs_steps=1` trains them:
`observation.state` (6 joint positions) and two 3x64x64 cameras (`observation.images.front`, `.wrist`),
one observation step, horizon 16 / 8 executed, 6-d actions; onestep_flow at bench size (DiTX 4 x 128) at
NFE 1 and 10 against ACT at bench size (width 104, chunking 16 / 8). Each policy's ResNet-18 (trained from
scratch: no download; `--vision-backbone spatial_softmax` gives onestep_flow its small keypoint CNN instead)
encodes both cameras inside the timed chunk, once per chunk whatever the NFE. The
row also times a training step of each at the camera harness's batch (32; forward, backward, clipping,
the optimizer step, the EMA update): what a pixel run costs a step on this machine.

    python -m lerobot_onestep.bench.latency [--quick] [--json PATH] [--device cuda] [--precision bf16] [--compile]
    python -m lerobot_onestep.bench.latency --camera [--quick] [--json PATH]

Exits with status 1 when a ratio target is missed (the camera row has none) or an NFE-N chunk does not
make exactly N DiTX calls.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence

import torch
from torch.utils.flop_counter import FlopCounterMode

from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.utils.constants import OBS_IMAGES

from ..modeling_onestep_flow import OneStepFlowPolicy
from ..sim.methods import ACT_FEEDFORWARD_RATIO, ACT_SIZES, SIZES
from ..sim.so101_config import ACTION_DIM as SO101_ACTION_DIM
from ..sim.so101_config import AGENT_POS_DIM, CAMERA, PIXELS_AGENT_POS_IMAGE_SIZE, WRIST_CAMERA
from . import (
    SizeSpec,
    machine_info,
    make_config,
    median,
    param_count,
    random_observation,
    resolve_sizes,
    train_step,
    vector_features,
    write_json,
)

STATE_DIM, ENV_STATE_DIM, ACTION_DIM = 4, 39, 4
HORIZON, N_OBS_STEPS, N_ACTION_STEPS = 16, 2, 8
NFES = (1, 2, 4, 10)
DIFFUSION_VARIANTS = {"ddpm100": ("DDPM", 100), "ddim10": ("DDIM", 10)}
PARAM_MATCH_TOLERANCE = 0.25
TARGETS = {"nfe1_over_nfe10": 0.15, "onestep_over_diffusion100": 0.05}
MATMUL_SIZE = 2048
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}

# The camera row: SO-101's pixels_agent_pos track at the benchmark's bench size, one observation step.
CAMERA_KEYS = (f"{OBS_IMAGES}.{CAMERA}", f"{OBS_IMAGES}.{WRIST_CAMERA}")
CAMERA_IMAGE_SHAPE = (3, PIXELS_AGENT_POS_IMAGE_SIZE, PIXELS_AGENT_POS_IMAGE_SIZE)
CAMERA_N_OBS_STEPS = 1
CAMERA_SIZE = "bench"
CAMERA_NFES = (1, 10)

# (warm-up rounds, timed rounds) per group of variants.
REPEATS = {
    "full": {"cpu": (3, 30), "paper": (2, 10), "matmul": (1, 7), "camera": (5, 50), "camera_train": (1, 5)},
    "quick": {"cpu": (2, 8), "paper": (1, 3), "matmul": (1, 3), "camera": (1, 3), "camera_train": (0, 1)},
}
# The batch of the camera row's training steps: the camera harness's (`bench success --batch-size 32`).
CAMERA_TRAIN_BATCH = 32


# ========= timing helpers ============


def on_device(fn: Callable[[], object], device: torch.device, precision: str = "fp32") -> Callable[[], object]:
    """`fn` under `precision`'s autocast (none for fp32), returning only once a CUDA device has finished it."""
    dtype = PRECISIONS[precision]

    def run() -> object:
        with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
            out = fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return out

    return run


def round_robin_ms(fns: Mapping[str, Callable[[], object]], warmup: int, repeats: int) -> dict[str, float]:
    """Median ms of each callable, calling them in turn `repeats` times after `warmup` untimed rounds."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            samples[name].append(1e3 * (time.perf_counter() - start))
    return {name: median(values) for name, values in samples.items()}


def count_flops(fn: Callable[[], object]) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def matmul_flops_per_s(
    n: int = MATMUL_SIZE, warmup: int = 1, repeats: int = 5, device: torch.device = torch.device("cpu"),
    precision: str = "fp32",
) -> float:
    """FLOP/s of an (n x n) @ (n x n) matmul on `device` in `precision` (2 n^3 FLOPs), median of `repeats`."""
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn(n, n, generator=g).to(device) for _ in range(2))
    ms = round_robin_ms({"matmul": on_device(lambda: a @ b, device, precision)}, warmup, repeats)["matmul"]
    return 2 * n**3 / (ms / 1e3)


# ========= policies ============


def observation_features() -> dict:
    return vector_features(STATE_DIM, ACTION_DIM, env_state_dim=ENV_STATE_DIM)


def build_onestep(
    overrides: Mapping, features: Mapping, seed: int = 0, n_obs_steps: int = N_OBS_STEPS
) -> OneStepFlowPolicy:
    config = make_config(overrides, features, horizon=HORIZON, n_obs_steps=n_obs_steps, n_action_steps=N_ACTION_STEPS)
    torch.manual_seed(seed)
    return OneStepFlowPolicy(config).eval()


def build_diffusion(
    features: Mapping, down_dims: tuple[int, ...], scheduler: str = "DDPM", steps: int = 100, seed: int = 0
) -> DiffusionPolicy:
    config = DiffusionConfig(
        device="cpu",
        **features,
        n_obs_steps=N_OBS_STEPS,
        horizon=HORIZON,
        n_action_steps=N_ACTION_STEPS,
        down_dims=tuple(down_dims),
        noise_scheduler_type=scheduler,
        num_train_timesteps=100,
        num_inference_steps=steps,
        pretrained_backbone_weights=None,
    )
    torch.manual_seed(seed)
    return DiffusionPolicy(config).eval()


def build_diffusion_samplers(
    features: Mapping, down_dims: tuple[int, ...], seed: int = 0, device: torch.device | str = "cpu", prefix: str = ""
) -> dict[str, DiffusionPolicy]:
    """One diffusion policy of U-Net `down_dims` per sampler of DIFFUSION_VARIANTS (the same weights), named
    prefix + sampler."""
    return {
        prefix + name: build_diffusion(features, down_dims, kind, steps, seed).to(device)
        for name, (kind, steps) in DIFFUSION_VARIANTS.items()
    }


def diffusion_down_dims(width: int) -> tuple[int, int, int]:
    """Diffusion Policy's U-Net widths (w, 2w, 4w), the shape of its default (512, 1024, 2048)."""
    return (width, 2 * width, 4 * width)


def match_diffusion_width(target_params: int, features: Mapping) -> tuple[tuple[int, ...], int]:
    """U-Net widths (w, 2w, 4w; w a multiple of 8, GroupNorm's group count) whose parameter count is closest
    to `target_params`, and that count."""
    width, count = nearest_width(target_params, lambda w: param_count(build_diffusion(features, diffusion_down_dims(w))))
    return diffusion_down_dims(width), count


def nearest_width(target_params: int, count_at: Callable[[int], int], probe: int = 64) -> tuple[int, int]:
    """The multiple of 8 whose `count_at(width)` is closest to `target_params`, and that count.

    Parameter counts grow about quadratically in the width, so one probe gives a guess and its neighbours
    settle it.
    """
    counts: dict[int, int] = {}

    def count(width: int) -> int:
        if width not in counts:
            counts[width] = count_at(width)
        return counts[width]

    guess = max(8, 8 * round(probe * math.sqrt(target_params / count(probe)) / 8))
    for width in (guess - 8, guess, guess + 8):
        if width >= 8:
            count(width)
    best = min(counts, key=lambda w: abs(counts[w] - target_params))
    return best, counts[best]


def build_act(features: Mapping, dim_model: int, seed: int = 0) -> ACTPolicy:
    """LeRobot's ACT with onestep_flow's chunking (HORIZON predicted, N_ACTION_STEPS executed), its default
    layout at width `dim_model`, and no pretrained backbone."""
    config = ACTConfig(
        device="cpu",
        **features,
        chunk_size=HORIZON,
        n_action_steps=N_ACTION_STEPS,
        dim_model=dim_model,
        dim_feedforward=round(ACT_FEEDFORWARD_RATIO * dim_model),
        pretrained_backbone_weights=None,
    )
    torch.manual_seed(seed)
    return ACTPolicy(config).eval()


def act_inference_params(policy: ACTPolicy) -> int:
    """ACT's parameters less its VAE encoder's, which only training runs (the latent is zero at inference)."""
    return sum(p.numel() for name, p in policy.model.named_parameters() if not name.startswith("vae_encoder"))


def match_act_width(target_params: int, features: Mapping) -> tuple[int, int]:
    """ACT's `dim_model` (a multiple of 8, its head count) whose parameter count is closest to
    `target_params`, and that count."""
    return nearest_width(target_params, lambda width: param_count(build_act(features, width)))


def install_ditx_counter(policy: OneStepFlowPolicy) -> tuple[dict[str, int], Callable[[], None]]:
    """Count forward calls of the student's and the EMA teacher's DiTX; returns (counts, remove)."""
    counts = {"student": 0, "ema": 0}
    handles = []
    for name, module in (("student", policy.model.ditx), ("ema", policy.ema_model.ditx)):

        def hook(_m, _a, _o, name=name):
            counts[name] += 1

        handles.append(module.register_forward_hook(hook))

    def remove() -> None:
        for handle in handles:
            handle.remove()

    return counts, remove


def current_frame(observation: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The last frame of an observation window (B, n_obs_steps, ...): what ACT reads (n_obs_steps 1, no time axis)."""
    return {key: value[:, -1] for key, value in observation.items()}


def policy_chunk(policy: DiffusionPolicy | ACTPolicy, observation: dict) -> Callable[[], torch.Tensor]:
    """One `predict_action_chunk` of a LeRobot baseline under no_grad. Its queues stay empty (select_action is
    never called), so the observation given is the one used."""

    def run() -> torch.Tensor:
        with torch.no_grad():
            return policy.predict_action_chunk(observation)

    return run


def chunk_at_nfe(policy: OneStepFlowPolicy, observation: dict, nfe: int) -> Callable[[], torch.Tensor]:
    def run() -> torch.Tensor:
        policy.config.num_inference_steps = nfe
        with torch.no_grad():
            return policy.predict_action_chunk(observation)

    return run


def without_inference_cache(policy: OneStepFlowPolicy, fn: Callable[[], torch.Tensor]) -> Callable[[], torch.Tensor]:
    """`fn` with `policy`'s 1-NFE conditioning cache switched off while it runs."""

    def run() -> torch.Tensor:
        policy.use_inference_cache = False
        try:
            return fn()
        finally:
            del policy.use_inference_cache  # back to the class default

    return run


def acting_and_idle(policy: OneStepFlowPolicy) -> tuple[str, str]:
    """The keys of `ditx_calls_per_chunk` for the model a chunk must call and the one it must not."""
    return ("ema", "student") if policy.config.use_ema_for_inference else ("student", "ema")


def machine_on(device: torch.device) -> dict:
    """`machine_info()` with the timed device named (the GPU's name on CUDA)."""
    machine = machine_info()
    machine["device"] = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    return machine


def ditx_calls_per_chunk(policy: OneStepFlowPolicy, observation: dict, nfe: int) -> dict[str, int]:
    counts, remove = install_ditx_counter(policy)
    try:
        chunk_at_nfe(policy, observation, nfe)()
    finally:
        remove()
    return dict(counts)


def policy_flag_overrides(flags: Sequence[str]) -> dict[str, int]:
    """Config overrides {name: value} from integer `--policy.name=value` lerobot-train flags (a size of
    `sim.methods.SIZES` or `ACT_SIZES`), so the camera row builds what the benchmark trains."""
    overrides = {}
    for flag in flags:
        name, sep, value = flag.removeprefix("--policy.").partition("=")
        if not flag.startswith("--policy.") or not sep or not value.isdigit():
            raise ValueError(f"flag {flag!r} is not of the form '--policy.NAME=INTEGER'.")
        overrides[name] = int(value)
    return overrides


def camera_features() -> dict:
    """SO-101 pixels_agent_pos: 6 joint positions, the front and wrist cameras, 6-d joint targets."""
    return vector_features(
        AGENT_POS_DIM, SO101_ACTION_DIM, image_shape=CAMERA_IMAGE_SHAPE, camera_keys=CAMERA_KEYS
    )


def build_camera_policies(
    seed: int = 0, vision_backbone: str = "resnet18"
) -> tuple[OneStepFlowPolicy, ACTPolicy]:
    """onestep_flow (its cameras through `vision_backbone`) and ACT (its own ResNet-18) of the camera row, at
    the benchmark's bench size (`SIZES`, `ACT_SIZES`)."""
    features = camera_features()
    overrides = {**policy_flag_overrides(SIZES[CAMERA_SIZE][0]), "vision_backbone": vision_backbone}
    onestep = build_onestep(overrides, features, seed, n_obs_steps=CAMERA_N_OBS_STEPS)
    act_size = policy_flag_overrides(ACT_SIZES[CAMERA_SIZE])
    act = build_act(features, act_size["dim_model"], seed)
    if act.config.dim_feedforward != act_size["dim_feedforward"]:
        raise ValueError(
            f"ACT dim_feedforward={act.config.dim_feedforward} differs from the benchmark's "
            f"{act_size['dim_feedforward']} (ACT_SIZES[{CAMERA_SIZE!r}])."
        )
    return onestep, act


def camera_training_batches(onestep: OneStepFlowPolicy, act: ACTPolicy, batch_size: int, seed: int = 0) -> tuple[dict, dict]:
    """One random training batch per camera-row policy: onestep_flow's observation windows (B, 1, ...) and
    ACT's current frames (B, ...), the same images, each with its own chunk of actions (horizon 16)."""
    g = torch.Generator().manual_seed(seed)
    window = random_observation(camera_features(), batch_size, CAMERA_N_OBS_STEPS, g)
    actions = torch.rand(batch_size, HORIZON, SO101_ACTION_DIM, generator=g) * 2 - 1
    is_pad = torch.zeros(batch_size, HORIZON, dtype=torch.bool)
    onestep_batch = {**window, "action": actions, "action_is_pad": is_pad}
    chunk = act.config.chunk_size
    act_batch = {**current_frame(window), "action": actions[:, :chunk], "action_is_pad": is_pad[:, :chunk]}
    return onestep_batch, act_batch


def training_step_fn(policy, batch: dict, device: torch.device) -> Callable[[], torch.Tensor]:
    """One lerobot-train step (`bench.train_step`) of `policy` on `batch` with the policy's own optimizer
    preset, synchronised on CUDA; returns the loss."""
    batch = {key: value.to(device) for key, value in batch.items()}
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())

    def run() -> torch.Tensor:
        policy.train()
        loss = train_step(policy, optimizer, batch)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return loss

    return run


# ========= benchmark ============


def run_latency(
    quick: bool = False,
    json_path: str | None = None,
    sizes: SizeSpec | None = None,
    nfes: tuple[int, ...] = NFES,
    diffusion_down_dims_override: tuple[int, ...] | None = None,
    act_dim_model_override: int | None = None,
    diffusion_win_width: int | None = None,
    repeats: Mapping[str, tuple[int, int]] | None = None,
    seed: int = 0,
    device: str = "cpu",
    precision: str = "fp32",
    compile: bool = False,
    verbose: bool = True,
) -> dict:
    """Measure chunk latency, FLOPs and DiTX calls; see the module docstring for the JSON schema.

    Args:
        quick: fewer repeats (`REPEATS["quick"]`) and, unless `sizes` is given, the CPU size only; finishes
            in under a minute on 2 idle cores. The ratios only involve the CPU size.
        json_path: where to write the result, or None.
        sizes: onestep_flow sizes (default ("cpu", "paper"), ("cpu",) in quick mode); the first one gives the
            ratios, the roofline fraction and the parameter count Diffusion Policy is matched to. Tests pass
            {"cpu": tiny, "paper": tiny}.
        nfes: numbers of Euler steps; must contain 1 and 10 for the ratios.
        diffusion_down_dims_override: fixed U-Net widths instead of matching the parameter count.
        act_dim_model_override: a fixed ACT width instead of matching the parameter count.
        diffusion_win_width: also time the success tables' diffusion (U-Net W/2W/4W, not matched to
            onestep_flow; the bench's diffusion_win methods) in the same round-robin, as `diffusion_win`.
        repeats: {"cpu" | "paper" | "matmul": (warm-up, timed)} overriding the mode's defaults.
        seed: seed of the weights and of the observation.
        device: torch device of the policies ("cpu", "cuda", ...).
        precision: "fp32", or "bf16" (bfloat16 autocast).
        compile: time `torch.compile(policy.predict_action_chunk)` of every policy.
        verbose: print progress and the final table.
    """
    log = print if verbose else (lambda *a, **k: None)
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is invalid: expected one of {sorted(PRECISIONS)}.")
    device = torch.device(device)
    plan = {**REPEATS["quick" if quick else "full"], **(repeats or {})}
    features = observation_features()
    observation = random_observation(features, 1, N_OBS_STEPS, torch.Generator().manual_seed(seed))
    observation = {key: value.to(device) for key, value in observation.items()}
    machine = machine_on(device)
    result: dict = {
        "machine": machine,
        "mode": "quick" if quick else "full",
        "precision": precision,
        "compile": compile,
        "observation": {
            "state_dim": STATE_DIM,
            "environment_state_dim": ENV_STATE_DIM,
            "action_dim": ACTION_DIM,
            "n_obs_steps": N_OBS_STEPS,
            "horizon": HORIZON,
            "batch_size": 1,
        },
        "onestep_flow": {},
    }
    size_specs = resolve_sizes(sizes if sizes is not None else (("cpu",) if quick else ("cpu", "paper")))
    ratio_label = next(iter(size_specs))
    ditx_ok = True
    timings: dict[str, dict[str, float]] = {}

    # 1. onestep_flow at each size; the ratio size is timed together with Diffusion Policy (step 2).
    policies: dict[str, OneStepFlowPolicy] = {}
    for label, overrides in size_specs.items():
        policy = build_onestep(overrides, features, seed).to(device)
        entry = {
            "model": {k: getattr(policy.config, k) for k in ("n_layers", "dim_model", "n_heads")},
            "params": param_count(policy.model),
            "acting_model": "ema_model" if policy.config.use_ema_for_inference else "model",
            "ditx_calls": {},
            "flops_per_chunk": {},
        }
        for nfe in nfes:
            calls = ditx_calls_per_chunk(policy, observation, nfe)
            acting, idle = acting_and_idle(policy)
            entry["ditx_calls"][str(nfe)] = calls
            if calls[acting] != nfe or calls[idle] != 0:
                ditx_ok = False
                log(f"[{label}] NFE {nfe} made {calls} DiTX calls; expected {nfe} on the {acting} model only")
            chunk = on_device(chunk_at_nfe(policy, observation, nfe), device, precision)
            entry["flops_per_chunk"][str(nfe)] = count_flops(chunk)
        if compile:
            policy.predict_action_chunk = torch.compile(policy.predict_action_chunk)
        result["onestep_flow"][label] = entry
        log(f"[{label}] {entry['params'] / 1e6:.2f}M params; DiTX calls per chunk {entry['ditx_calls']}")
        if label == ratio_label:
            policies[label] = policy
        else:
            warm, timed = plan["paper"]
            fns = {str(n): on_device(chunk_at_nfe(policy, observation, n), device, precision) for n in nfes}
            timings[label] = round_robin_ms(fns, warm, timed)
            del policy
            gc.collect()

    # 2. Diffusion Policy and ACT at a matched parameter count, timed round-robin with the ratio size.
    target = result["onestep_flow"][ratio_label]["params"]
    if diffusion_down_dims_override is None:
        down_dims, diffusion_params = match_diffusion_width(target, features)
    else:
        down_dims = tuple(diffusion_down_dims_override)
        diffusion_params = param_count(build_diffusion(features, down_dims))

    diffusion = build_diffusion_samplers(features, down_dims, seed, device)
    if act_dim_model_override is None:
        act_width, act_params = match_act_width(target, features)
    else:
        act_width = act_dim_model_override
        act_params = param_count(build_act(features, act_width))
    act = build_act(features, act_width, seed).to(device)
    if diffusion_win_width is not None:
        win_dims = diffusion_down_dims(diffusion_win_width)
        diffusion.update(build_diffusion_samplers(features, win_dims, seed, device, prefix="win_"))
    act_chunk = policy_chunk(act, current_frame(observation))

    # Same U-Net, 10x the calls: the FLOP counter's dispatch overhead over 100 calls is not worth paying.
    ddim_flops = count_flops(on_device(policy_chunk(diffusion["ddim10"], observation), device, precision))
    act_flops = count_flops(on_device(act_chunk, device, precision))
    if compile:
        for policy in (*diffusion.values(), act):
            policy.predict_action_chunk = torch.compile(policy.predict_action_chunk)
    fns = {f"{ratio_label}/{n}": chunk_at_nfe(policies[ratio_label], observation, n) for n in nfes}
    if 1 in nfes:
        fns[f"{ratio_label}/1_uncached"] = without_inference_cache(
            policies[ratio_label], chunk_at_nfe(policies[ratio_label], observation, 1)
        )
    fns.update({name: policy_chunk(p, observation) for name, p in diffusion.items()})
    fns["act"] = act_chunk
    fns = {name: on_device(fn, device, precision) for name, fn in fns.items()}
    warm, timed = plan["cpu"]
    measured = round_robin_ms(fns, warm, timed)
    timings[ratio_label] = {str(n): measured[f"{ratio_label}/{n}"] for n in nfes}
    if 1 in nfes:
        timings[ratio_label]["1_uncached"] = measured[f"{ratio_label}/1_uncached"]
    result["diffusion"] = {
        **{name: measured[name] for name in DIFFUSION_VARIANTS},
        "params": diffusion_params,
        "down_dims": list(down_dims),
        "params_over_onestep": diffusion_params / target,
        "params_within_25pct": abs(diffusion_params / target - 1) <= PARAM_MATCH_TOLERANCE,
    }
    result["diffusion"]["flops_per_chunk"] = {"ddim10": ddim_flops, "ddpm100": 10 * ddim_flops}
    if diffusion_win_width is not None:
        win_params = param_count(diffusion["win_ddim10"])
        result["diffusion_win"] = {
            **{name: measured[f"win_{name}"] for name in DIFFUSION_VARIANTS},
            "params": win_params,
            "down_dims": list(win_dims),
            "params_over_onestep": win_params / target,
        }
    result["act"] = {
        "ms": measured["act"],
        "params": act_params,
        "params_at_inference": act_inference_params(act),
        "dim_model": act.config.dim_model,
        "dim_feedforward": act.config.dim_feedforward,
        "chunk_size": act.config.chunk_size,
        "params_over_onestep": act_params / target,
        "params_within_25pct": abs(act_params / target - 1) <= PARAM_MATCH_TOLERANCE,
        "flops_per_chunk": act_flops,
    }
    for label in size_specs:
        result["onestep_flow"][label] = {**timings[label], **result["onestep_flow"][label]}

    # 3. Machine roofline and ratios (all against the ratio size at NFE 1).
    warm, timed = plan["matmul"]
    result["matmul_flops_per_s"] = matmul_flops_per_s(warmup=warm, repeats=timed, device=device, precision=precision)
    ref = result["onestep_flow"][ratio_label]
    nfe1_s = ref["1"] / 1e3
    result["roofline_fraction"] = (ref["flops_per_chunk"]["1"] / nfe1_s) / result["matmul_flops_per_s"]
    result["ratios"] = {
        "nfe1_over_nfe10": ref["1"] / ref["10"],
        "onestep_over_diffusion100": ref["1"] / result["diffusion"]["ddpm100"],
        "onestep_over_diffusion10": ref["1"] / result["diffusion"]["ddim10"],
        "onestep_over_act": ref["1"] / result["act"]["ms"],
    }
    if "diffusion_win" in result:
        result["ratios"]["onestep_over_diffusion_win100"] = ref["1"] / result["diffusion_win"]["ddpm100"]
        result["ratios"]["onestep_over_diffusion_win10"] = ref["1"] / result["diffusion_win"]["ddim10"]
    result["targets"] = {f"{name}<={bound}": result["ratios"][name] <= bound for name, bound in TARGETS.items()}
    result["ditx_calls_ok"] = ditx_ok
    result["machine"]["loadavg_1min_at_end"] = round(os.getloadavg()[0], 2)
    write_json(result, json_path)
    if verbose:
        print(format_table(result, nfes))
    return result


def run_camera_latency(
    quick: bool = False,
    json_path: str | None = None,
    repeats: tuple[int, int] | None = None,
    seed: int = 0,
    device: str = "cpu",
    precision: str = "fp32",
    compile: bool = False,
    verbose: bool = True,
    train_repeats: tuple[int, int] | None = None,
    train_batch_size: int = CAMERA_TRAIN_BATCH,
    vision_backbone: str = "resnet18",
) -> dict:
    """Time the camera row (module docstring): onestep_flow at NFE 1 and 10 and ACT, round-robin, then one
    training step of each (the default objective; ACT's own loss) at the camera harness's batch.

    Args:
        quick: `REPEATS["quick"]["camera"]` rounds instead of the full mode's.
        json_path: where to write the result, or None.
        repeats: (warm-up, timed) rounds overriding the mode's.
        seed: seed of the weights and of the observation.
        device: torch device of the policies ("cpu", "cuda", ...).
        precision: "fp32", or "bf16" (bfloat16 autocast).
        compile: time `torch.compile(policy.predict_action_chunk)` of both policies.
        verbose: print the block.
        train_repeats: (warm-up, timed) training steps of each policy, overriding the mode's.
        train_batch_size: the training steps' batch.
        vision_backbone: onestep_flow's camera encoder (`OneStepFlowConfig.vision_backbone`); ACT keeps its own.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is invalid: expected one of {sorted(PRECISIONS)}.")
    device = torch.device(device)
    warm, timed = repeats if repeats is not None else REPEATS["quick" if quick else "full"]["camera"]
    features = camera_features()
    onestep, act = (policy.to(device) for policy in build_camera_policies(seed, vision_backbone))
    observation = random_observation(features, 1, CAMERA_N_OBS_STEPS, torch.Generator().manual_seed(seed))
    observation = {key: value.to(device) for key, value in observation.items()}
    machine = machine_on(device)

    acting, idle = acting_and_idle(onestep)
    ditx_calls = {str(n): ditx_calls_per_chunk(onestep, observation, n) for n in CAMERA_NFES}
    ditx_ok = all(calls[acting] == int(n) and calls[idle] == 0 for n, calls in ditx_calls.items())

    fns = {str(n): on_device(chunk_at_nfe(onestep, observation, n), device, precision) for n in CAMERA_NFES}
    fns["act"] = on_device(policy_chunk(act, current_frame(observation)), device, precision)
    flops = {name: count_flops(fn) for name, fn in fns.items()}
    if compile:
        for policy in (onestep, act):
            policy.predict_action_chunk = torch.compile(policy.predict_action_chunk)
    measured = round_robin_ms(fns, warm, timed)

    # What a pixel training step costs (the camera harness's batch), after the chunks were timed: training
    # moves the weights, which the chunk timings above do not depend on.
    train_warm, train_timed = (
        train_repeats if train_repeats is not None else REPEATS["quick" if quick else "full"]["camera_train"]
    )
    onestep_batch, act_batch = camera_training_batches(onestep, act, train_batch_size, seed)
    train_ms = round_robin_ms(
        {"onestep_flow": training_step_fn(onestep, onestep_batch, device), "act": training_step_fn(act, act_batch, device)},
        train_warm,
        train_timed,
    )
    onestep.eval()
    act.eval()

    encoder = onestep.model.encoder
    result = {
        "machine": machine,
        "mode": "quick" if quick else "full",
        "precision": precision,
        "compile": compile,
        "repeats": {"warmup": warm, "timed": timed},
        "observation": {
            "track": "so101 pixels_agent_pos",
            "state_dim": AGENT_POS_DIM,
            "cameras": list(CAMERA_KEYS),
            "image_shape": list(CAMERA_IMAGE_SHAPE),
            "action_dim": SO101_ACTION_DIM,
            "n_obs_steps": CAMERA_N_OBS_STEPS,
            "horizon": HORIZON,
            "n_action_steps": N_ACTION_STEPS,
            "batch_size": 1,
        },
        "onestep_flow": {
            **{str(n): measured[str(n)] for n in CAMERA_NFES},
            "size": CAMERA_SIZE,
            "model": {k: getattr(onestep.config, k) for k in ("n_layers", "dim_model", "n_heads")},
            "vision_backbone": onestep.config.vision_backbone,
            "image_features": list(onestep.config.image_features),
            "params": param_count(onestep.model),
            "image_encoder_params": param_count(encoder.image_encoders),
            "acting_model": "ema_model" if onestep.config.use_ema_for_inference else "model",
            "ditx_calls": ditx_calls,
            "flops_per_chunk": {str(n): flops[str(n)] for n in CAMERA_NFES},
            "training_step_ms": train_ms["onestep_flow"],
            "objective": onestep.config.objective,
        },
        "act": {
            "ms": measured["act"],
            "size": CAMERA_SIZE,
            "dim_model": act.config.dim_model,
            "dim_feedforward": act.config.dim_feedforward,
            "chunk_size": act.config.chunk_size,
            "n_action_steps": act.config.n_action_steps,
            "vision_backbone": act.config.vision_backbone,
            "image_features": list(act.config.image_features),
            "params": param_count(act),
            "params_at_inference": act_inference_params(act),
            "image_encoder_params": param_count(act.model.backbone),
            "flops_per_chunk": flops["act"],
            "training_step_ms": train_ms["act"],
        },
        "training": {
            "batch_size": train_batch_size,
            "repeats": {"warmup": train_warm, "timed": train_timed},
            "step": "forward + backward + clip_grad_norm + the policy's optimizer step (+ EMA update for onestep_flow)",
        },
        "ratios": {
            "onestep_nfe1_over_act": measured["1"] / measured["act"],
            "nfe10_over_nfe1": measured["10"] / measured["1"],
            "training_step_onestep_over_act": train_ms["onestep_flow"] / train_ms["act"],
        },
        "ditx_calls_ok": ditx_ok,
    }
    result["machine"]["loadavg_1min_at_end"] = round(os.getloadavg()[0], 2)
    write_json(result, json_path)
    if verbose:
        print(format_camera_table(result))
    return result


def format_camera_table(result: Mapping) -> str:
    m, o, e, a = result["machine"], result["observation"], result["onestep_flow"], result["act"]
    c, h, w = o["image_shape"]
    lines = [
        f"camera row: ms per action chunk (median of {result['repeats']['timed']}, batch 1, {result['mode']} mode, "
        f"{result['precision']}{', compiled' if result['compile'] else ''}); {m['device']}, {m['platform']}, "
        f"torch {m['torch']}, {m['torch_threads']} threads",
        f"SO-101 pixels_agent_pos: {o['state_dim']}-d state + {len(o['cameras'])} cameras {c}x{h}x{w}, "
        f"{o['n_obs_steps']} obs step, horizon {o['horizon']} / {o['n_action_steps']}, {o['action_dim']}-d actions",
        f"{'policy':<30}{'params':>10}{'cameras':>10}{'ms':>10}{'GFLOP':>10}",
    ]
    model = e["model"]
    for n in CAMERA_NFES:
        label = f"onestep_flow {model['n_layers']}x{model['dim_model']} NFE {n}"
        lines.append(
            f"{label:<30}{e['params'] / 1e6:>9.2f}M{e['image_encoder_params'] / 1e6:>9.2f}M{e[str(n)]:>10.2f}"
            f"{e['flops_per_chunk'][str(n)] / 1e9:>10.3f}"
        )
    label = f"act (dim {a['dim_model']}, chunk {a['chunk_size']}/{a['n_action_steps']})"
    lines.append(
        f"{label:<30}{a['params'] / 1e6:>9.2f}M{a['image_encoder_params'] / 1e6:>9.2f}M{a['ms']:>10.2f}"
        f"{a['flops_per_chunk'] / 1e9:>10.3f}  ({a['params_at_inference'] / 1e6:.2f}M at inference)"
    )
    t = result["training"]
    lines.append(
        f"training step, batch {t['batch_size']} (median of {t['repeats']['timed']}): onestep_flow "
        f"({e['objective']}) {e['training_step_ms'] / 1e3:.2f} s, act {a['training_step_ms'] / 1e3:.2f} s"
    )
    lines.extend(f"{name}: {value:.4f}" for name, value in result["ratios"].items())
    lines.append(f"NFE N makes exactly N DiTX calls: {result['ditx_calls_ok']}")
    return "\n".join(lines)


def format_table(result: Mapping, nfes: tuple[int, ...] = NFES) -> str:
    m = result["machine"]
    lines = [
        f"ms per action chunk (median, batch 1, {result['mode']} mode, {result['precision']}"
        f"{', compiled' if result['compile'] else ''}); {m['device']}, {m['platform']}, torch {m['torch']}, "
        f"{m['torch_threads']} threads",
        f"{'policy':<24}{'params':>10}" + "".join(f"{'NFE ' + str(n):>10}" for n in nfes),
    ]
    for label, e in result["onestep_flow"].items():
        ms = "".join(f"{e[str(n)]:>10.2f}" for n in nfes)
        gflop = "".join(f"{e['flops_per_chunk'][str(n)] / 1e9:>10.3f}" for n in nfes)
        lines.append(f"{'onestep_flow/' + label:<24}{e['params'] / 1e6:>9.2f}M{ms}")
        lines.append(f"{'  GFLOP per chunk':<34}{gflop}")
        if "1_uncached" in e:
            lines.append(f"{'  NFE 1, cache off':<34}{e['1_uncached']:>10.2f}")
    d = result["diffusion"]
    lines.append(
        f"{'diffusion ' + str(tuple(d['down_dims'])):<24}{d['params'] / 1e6:>9.2f}M  DDPM-100 {d['ddpm100']:.2f} ms, "
        f"DDIM-10 {d['ddim10']:.2f} ms (params {d['params_over_onestep']:.2f}x onestep)"
    )
    if w := result.get("diffusion_win"):
        lines.append(
            f"{'diffusion ' + str(tuple(w['down_dims'])):<24}{w['params'] / 1e6:>9.2f}M  DDPM-100 {w['ddpm100']:.2f} ms, "
            f"DDIM-10 {w['ddim10']:.2f} ms (the success tables' diffusion_win; {w['params_over_onestep']:.2f}x onestep)"
        )
    a = result["act"]
    lines.append(
        f"{'act (dim ' + str(a['dim_model']) + ')':<24}{a['params'] / 1e6:>9.2f}M  one pass {a['ms']:.2f} ms "
        f"(params {a['params_over_onestep']:.2f}x onestep, {a['params_at_inference'] / 1e6:.2f}M at inference)"
    )
    lines.append(
        f"matmul {MATMUL_SIZE}^3: {result['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s; roofline fraction at NFE 1: "
        f"{result['roofline_fraction']:.4f}"
    )
    for name, value in result["ratios"].items():
        bound = TARGETS.get(name)
        verdict = "" if bound is None else f"  (target <= {bound}: {'met' if value <= bound else 'MISSED'})"
        lines.append(f"{name}: {value:.4f}{verdict}")
    lines.append(f"NFE N makes exactly N DiTX calls: {result['ditx_calls_ok']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="CPU size only (with --camera: the camera row), few repeats; under a minute.",
    )
    parser.add_argument("--json", default=None, help="Write the result as JSON here.")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice).")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda (default cpu).")
    parser.add_argument("--precision", default="fp32", choices=sorted(PRECISIONS), help="fp32 or bf16 autocast.")
    parser.add_argument("--compile", action="store_true", help="time torch.compile(predict_action_chunk).")
    parser.add_argument(
        "--diffusion-win",
        type=int,
        metavar="WIDTH",
        help="also time the success tables' diffusion, U-Net WIDTH/2x/4x (e.g. 128), beside the matched one",
    )
    parser.add_argument(
        "--camera",
        action="store_true",
        help="time only the camera row: SO-101 pixels_agent_pos (2 cameras 64 px), onestep_flow NFE 1 / 10 and ACT",
    )
    parser.add_argument(
        "--vision-backbone",
        default="resnet18",
        choices=["resnet18", "spatial_softmax"],
        help="with --camera: onestep_flow's camera encoder (ACT keeps its ResNet-18); default resnet18",
    )
    args = parser.parse_args(argv)
    if args.camera and args.diffusion_win is not None:
        parser.error("--diffusion-win times the state row; --camera times only the camera row.")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    common = {
        "quick": args.quick,
        "json_path": args.json,
        "device": args.device,
        "precision": args.precision,
        "compile": args.compile,
    }
    if args.camera:
        result = run_camera_latency(**common, vision_backbone=args.vision_backbone)
        if not result["ditx_calls_ok"]:
            print("FAILED: NFE N != N DiTX calls", file=sys.stderr)
            return 1
        return 0
    result = run_latency(**common, diffusion_win_width=args.diffusion_win)
    failed = [name for name, ok in result["targets"].items() if not ok]
    if not result["ditx_calls_ok"]:
        failed.append("NFE N != N DiTX calls")
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
