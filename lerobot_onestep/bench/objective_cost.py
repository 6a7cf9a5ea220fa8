"""Training-step cost of each objective (`OneStepFlowConfig.objective`) relative to plain flow matching.

The objectives share the network (same size, same initial weights), the batch and the optimizer settings;
only `objective` differs: "default", "paper" and the baseline "flow_matching" (plain flow matching over the
whole batch). A training step is what lerobot-train does per batch: forward, backward, gradient clipping,
AdamW step, `policy.update()` (the EMA teacher). The objectives alternate step by step (ABCABC...) after
warm-up, so background load hits them alike, and medians are reported.

The target (a ratio of at most 2) applies to the default. For scale, the paper's objective makes one batched student DiTX call over 1.75x the
samples (75% flow part, doubled by DTFC's second timestep, + 25% consistency part), three teacher DiTX
calls on the 25% consistency part under no_grad (about 0.25 of a student forward+backward over the full
batch) and one teacher encoder pass; the optimizer and EMA costs are shared. The default adds ten teacher calls
on the consistency part (the 10-step Euler sampler it distills) and the energy score's 8 draws per
observation in the student's call; the breakdown says where its step's time goes.

    python -m lerobot_onestep.bench.objective_cost [--quick] [--image] [--profile] [--json PATH]
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from collections.abc import Mapping

import torch

from lerobot.utils.constants import ACTION

from ..configuration_onestep_flow import GRAD_CLIP_NORM
from ..modeling_onestep_flow import OneStepFlowPolicy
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

# The objectives timed, each against BASELINE; TARGET_RATIO applies to TARGET_OBJECTIVE's ratio.
OBJECTIVES_TIMED = ("default", "paper", "flow_matching")
BASELINE = "flow_matching"
TARGET_OBJECTIVE = "default"
TARGET_RATIO = 2.0
STATE_DIM, ACTION_DIM, IMAGE_SHAPE = 39, 4, (3, 84, 84)
DEFAULT_BATCH = 64
# The paper-size model falls back to this batch when one step of the paper's objective at
# DEFAULT_BATCH takes longer than PAPER_STEP_BUDGET_S on this machine.
PAPER_FALLBACK_BATCH = 16
PAPER_STEP_BUDGET_S = 20.0
DEFAULT_SIZES = ("bench", "cpu")
DEFAULT_STEPS = {"bench": 20, "cpu": 20, "paper": 5}
DEFAULT_WARMUP = {"bench": 3, "cpu": 3, "paper": 1}


def training_step(policy: OneStepFlowPolicy, optimizer: torch.optim.Optimizer, batch: dict) -> float:
    """One lerobot-train step (`bench.train_step`: forward, backward, clip, AdamW, EMA update); returns its
    wall time in s."""
    start = time.perf_counter()
    train_step(policy, optimizer, batch)
    return time.perf_counter() - start


def synthetic_batch(config, features: Mapping, batch_size: int, seed: int = 0) -> dict:
    """A training batch of random observations and actions in [-1, 1] (timings do not depend on values)."""
    g = torch.Generator().manual_seed(seed)
    batch = random_observation(features, batch_size, config.n_obs_steps, g)
    action_dim = config.action_feature.shape[0]
    batch[ACTION] = torch.rand(batch_size, config.horizon, action_dim, generator=g) * 2 - 1
    batch[f"{ACTION}_is_pad"] = torch.zeros(batch_size, config.horizon, dtype=torch.bool)
    return batch


def phase_breakdown(policy: OneStepFlowPolicy, optimizer: torch.optim.Optimizer, batch: dict) -> dict[str, float]:
    """Milliseconds of one training step split into encoder / DiTX (student, teacher) / rest of forward /
    backward / optimizer / EMA, from forward hooks on the four sub-networks."""
    spent = {"student_encoder": 0.0, "teacher_encoder": 0.0, "student_ditx": 0.0, "teacher_ditx": 0.0}
    calls = {"student_ditx": 0, "teacher_ditx": 0}
    started: dict[str, float] = {}
    handles = []
    modules = {
        "student_encoder": policy.model.encoder,
        "teacher_encoder": policy.ema_model.encoder,
        "student_ditx": policy.model.ditx,
        "teacher_ditx": policy.ema_model.ditx,
    }
    for name, module in modules.items():

        def pre(_m, _a, name=name):
            started[name] = time.perf_counter()

        def post(_m, _a, _o, name=name):
            spent[name] += time.perf_counter() - started[name]
            if name in calls:
                calls[name] += 1

        handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    try:
        t0 = time.perf_counter()
        loss, _ = policy.forward(batch)
        t1 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(policy.get_optim_params(), GRAD_CLIP_NORM)
        optimizer.step()
        t3 = time.perf_counter()
        policy.update()
        t4 = time.perf_counter()
    finally:
        for handle in handles:
            handle.remove()
    ms = {name: 1e3 * seconds for name, seconds in spent.items()}
    ms["forward_rest"] = 1e3 * (t1 - t0) - sum(ms.values())  # targets, losses, diagnostics, .item()
    ms["backward"] = 1e3 * (t2 - t1)
    ms["clip_and_adamw"] = 1e3 * (t3 - t2)
    ms["ema_update"] = 1e3 * (t4 - t3)
    ms["total"] = 1e3 * (t4 - t0)
    ms["student_ditx_calls"] = calls["student_ditx"]
    ms["teacher_ditx_calls"] = calls["teacher_ditx"]
    return ms


def step_flops(policy: OneStepFlowPolicy, batch: dict) -> int:
    """FLOPs (matmuls, convolutions, attention) of one forward + backward, counted by FlopCounterMode.

    Unlike wall time this does not depend on machine load; the optimizer and EMA update (elementwise,
    the same for every objective) are not counted.
    """
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        loss, _ = policy.forward(batch)
        loss.backward()
    policy.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


def profile_step(policy: OneStepFlowPolicy, optimizer: torch.optim.Optimizer, batch: dict, row_limit: int = 15) -> str:
    """torch.profiler table (top ops by self CPU time) of one training step."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        training_step(policy, optimizer, batch)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=row_limit)


def _per_size(value, label: str, default: Mapping[str, int], fallback: int) -> int:
    if value is None:
        return default.get(label, fallback)
    if isinstance(value, Mapping):
        return value.get(label, default.get(label, fallback))
    return int(value)


def run_objective_cost(
    sizes: SizeSpec = DEFAULT_SIZES,
    batch_size: int | Mapping[str, int] | None = None,
    steps: int | Mapping[str, int] | None = None,
    warmup: int | Mapping[str, int] | None = None,
    image: bool = False,
    json_path: str | None = None,
    profile: bool = False,
    seed: int = 0,
    verbose: bool = True,
) -> dict:
    """Median ms per training step of each objective in `OBJECTIVES_TIMED`, per model size.

    Args:
        sizes: model sizes (names of `bench.MODEL_SIZES`: "bench", "cpu", "paper") or {label: config overrides}.
        batch_size: one batch size for every size, {label: batch size}, or None: 64, except that the
            "paper" size drops to 16 when a warm-up step of the paper's objective at 64 takes >= 20 s.
        steps: timed steps per objective (int or per label); None: 20 at bench and CPU size, 5 at paper size.
        warmup: untimed steps per objective before timing (int or per label); None: 3 / 1.
        image: add one 84x84 camera (and with it the ResNet-18 encoder) to the state-only inputs.
        json_path: where to write the result, or None.
        profile: also return a torch.profiler table of one step of each objective.
        seed: seed of the (shared) initial weights and of the batch.
        verbose: print progress and the final table.

    Returns:
        {"machine", "features", "step", "sizes": {label: {"model", "params", "batch_size", "batch_note", "steps",
        "warmup", "ms_per_step": {objective: ms}, "ms_samples", "ratio_over_flow_matching",
        "flop_ratio_over_flow_matching", "target_met", "breakdown_ms", "flops_per_step"}},
        "target": "default/flow_matching <= 2.0", "target_met"}.
    """
    features = vector_features(STATE_DIM, ACTION_DIM, image_shape=IMAGE_SHAPE if image else None)
    result = {
        "machine": machine_info(),
        "features": {
            "state_dim": STATE_DIM,
            "action_dim": ACTION_DIM,
            "camera": f"{IMAGE_SHAPE[1]}x{IMAGE_SHAPE[2]}" if image else None,
        },
        "step": "forward + backward + clip_grad_norm + AdamW step + policy.update() (EMA)",
        "target": f"{TARGET_OBJECTIVE}/{BASELINE} <= {TARGET_RATIO}",
        "sizes": {},
    }
    log = print if verbose else (lambda *a, **k: None)

    for label, overrides in resolve_sizes(sizes).items():
        n_steps = _per_size(steps, label, DEFAULT_STEPS, 5)
        n_warmup = _per_size(warmup, label, DEFAULT_WARMUP, 1)
        auto_batch = batch_size is None and label == "paper"
        batch = _per_size(batch_size, label, {}, DEFAULT_BATCH)

        policies, optimizers = {}, {}
        for objective in OBJECTIVES_TIMED:
            config = make_config(overrides, features, objective=objective)
            torch.manual_seed(seed)  # identical initial weights for every objective
            policies[objective] = OneStepFlowPolicy(config).train()
            optimizers[objective] = config.get_optimizer_preset().build(policies[objective].get_optim_params())
        config = policies[BASELINE].config
        n_params = param_count(policies[BASELINE].model)
        assert {param_count(policy.model) for policy in policies.values()} == {n_params}
        log(
            f"[{label}] {config.n_layers} layers x {config.dim_model} wide x {config.n_heads} heads, "
            f"{n_params / 1e6:.2f}M params (student), batch {batch}, {n_warmup} warm-up + {n_steps} timed steps each"
        )

        data = synthetic_batch(config, features, batch, seed)
        batch_note = (
            f"{DEFAULT_BATCH}: one {TARGET_OBJECTIVE} step took < {PAPER_STEP_BUDGET_S:.0f} s" if auto_batch else "requested"
        )
        warm_times = {objective: [] for objective in policies}
        for i in range(max(n_warmup, 1 if auto_batch else 0)):
            for objective in policies:
                warm_times[objective].append(training_step(policies[objective], optimizers[objective], data))
            if auto_batch and i == 0 and warm_times[TARGET_OBJECTIVE][-1] >= PAPER_STEP_BUDGET_S:
                batch = PAPER_FALLBACK_BATCH
                batch_note = (
                    f"{PAPER_FALLBACK_BATCH} (CPU budget): one {TARGET_OBJECTIVE} step at batch {DEFAULT_BATCH} took "
                    f"{warm_times[TARGET_OBJECTIVE][-1]:.1f} s >= {PAPER_STEP_BUDGET_S:.0f} s"
                )
                log(f"[{label}] {batch_note}")
                data = synthetic_batch(config, features, batch, seed)
        log(f"[{label}] warm-up s: " + ", ".join(f"{o} {[round(t, 3) for t in ts]}" for o, ts in warm_times.items()))

        samples = {objective: [] for objective in policies}
        for _ in range(n_steps):
            for objective in policies:  # ABCABC...
                samples[objective].append(1e3 * training_step(policies[objective], optimizers[objective], data))
        ms = {objective: median(values) for objective, values in samples.items()}
        ratios = {objective: ms[objective] / ms[BASELINE] for objective in ms}
        breakdown = {o: phase_breakdown(policies[o], optimizers[o], data) for o in policies}
        flops = {objective: step_flops(policies[objective], data) for objective in policies}
        entry = {
            "model": {"n_layers": config.n_layers, "dim_model": config.dim_model, "n_heads": config.n_heads},
            "params": n_params,
            "batch_size": batch,
            "batch_note": batch_note,
            "steps": n_steps,
            "warmup": n_warmup,
            "ms_per_step": ms,
            "ms_samples": {o: [round(x, 2) for x in xs] for o, xs in samples.items()},
            "ratio_over_flow_matching": ratios,
            "flop_ratio_over_flow_matching": {objective: flops[objective] / flops[BASELINE] for objective in flops},
            "target_met": ratios[TARGET_OBJECTIVE] <= TARGET_RATIO,
            "breakdown_ms": breakdown,
            "flops_per_step": flops,
        }
        if profile:
            entry["profile"] = {o: profile_step(policies[o], optimizers[o], data) for o in policies}
            for objective, table in entry["profile"].items():
                log(f"[{label}] profile of one {objective} step:\n{table}")
        result["sizes"][label] = entry
        log(f"[{label}] " + ", ".join(f"{o} {ms[o]:.1f} ms ({ratios[o]:.3f}x)" for o in ms))
        del policies, optimizers, data
        gc.collect()

    result["target_met"] = all(entry["target_met"] for entry in result["sizes"].values())
    result["machine"]["loadavg_1min_at_end"] = round(os.getloadavg()[0], 2)
    write_json(result, json_path)
    if verbose:
        print(format_table(result))
    return result


def format_table(result: Mapping) -> str:
    m = result["machine"]
    lines = [
        f"Training step = {result['step']}; {m['platform']}, torch {m['torch']}, {m['torch_threads']} threads",
        f"{'size':<7}{'params':>10}{'batch':>7}  {'objective':<15}{'ms':>10}{'x ' + BASELINE:>18}{'FLOP ratio':>12}",
    ]
    for label, e in result["sizes"].items():
        for i, objective in enumerate(e["ms_per_step"]):
            size = f"{label:<7}{e['params'] / 1e6:>9.2f}M{e['batch_size']:>7}" if i == 0 else " " * 24
            lines.append(
                f"{size}  {objective:<15}{e['ms_per_step'][objective]:>10.1f}"
                f"{e['ratio_over_flow_matching'][objective]:>18.3f}{e['flop_ratio_over_flow_matching'][objective]:>12.3f}"
            )
        if e["batch_note"] != "requested":
            lines.append(f"{'':7}batch {e['batch_note']}")
    lines.append("breakdown of one step (ms):")
    for label, e in result["sizes"].items():
        for objective, b in e["breakdown_ms"].items():
            parts = ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in b.items())
            lines.append(f"  {label}/{objective}: {parts}")
    lines.append(f"target {result['target']}: {'met' if result['target_met'] else 'NOT met'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="CPU size only, 1 warm-up + 6 timed steps.")
    parser.add_argument("--image", action="store_true", help="Add one 84x84 camera to the inputs.")
    parser.add_argument("--profile", action="store_true", help="Print a torch.profiler table of one step per objective.")
    parser.add_argument(
        "--sizes", nargs="+", default=None, choices=["bench", "cpu", "paper"], help="default: bench cpu"
    )
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--warmup", type=int, default=None)
    parser.add_argument("--json", default=None, help="Write the result as JSON here.")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice).")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    sizes = args.sizes or (["cpu"] if args.quick else list(DEFAULT_SIZES))
    steps = args.steps if args.steps is not None else (6 if args.quick else None)
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else None)
    # The verdict is printed; a missed target is a finding to report, not a failed run.
    run_objective_cost(
        sizes=sizes, batch_size=args.batch_size, steps=steps, warmup=warmup, image=args.image, json_path=args.json,
        profile=args.profile,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
