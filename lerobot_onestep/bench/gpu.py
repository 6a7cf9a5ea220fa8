"""The first GPU run in one command: chunk latency at paper size, and a bench-size training run on push-v3.

    lerobot-onestep bench gpu --json docs/bench_results/gpu.json [--out outputs/bench_gpu]
    lerobot-onestep bench gpu --tiny --json /tmp/gpu_tiny.json    # CPU smoke run, tiny model

It writes one JSON holding the device (`torch.cuda.get_device_name`), the torch and CUDA versions and three
stages, each written as soon as it is measured (an interrupted run keeps what it finished):

1. `latency`: the median ms per `predict_action_chunk` (batch 1, eager, synchronised) of onestep_flow at the
   paper's size (`OneStepFlowConfig()`: DiTX 12 x 768) at NFE 1 and 10, each with the inference cache on and off
   (`OneStepFlowPolicy.use_inference_cache`; it only acts at NFE 1, so NFE 10's pair is a control), beside
   LeRobot's ACT and diffusion (DDIM-10 / DDPM-100) at a matched parameter count, on the latency benchmark's
   observation (`bench.latency`), all in float32 and under bfloat16 autocast, in one round-robin.
2. `training`: onestep_flow at bench size (DiTX 4 x 128) trained on push-v3 for 3,000 steps with
   `--device cuda` and evaluated at 1,000 and 3,000 steps by `sim.benchmark.run_success_benchmark` with the
   headline harness (30 demos, 50 episodes, batch 32): the wall time and the success rates.
3. `latency.onestep_flow.compiled`: the same onestep_flow chunk under `torch.compile(predict_action_chunk)`
   (as `lerobot-rollout --use_torch_compile=true` installs it) at NFE 1 and 10 in both precisions. Compiling
   comes last, and a variant whose compile would run past the plan's time budget is skipped and listed, so
   the command ends in under 8 minutes on one H100; a compile that fails on CUDA records its error.

Without CUDA the command refuses (ValueError naming the missing device) unless `--tiny`: then it runs on the
CPU at the tiny size, with few repetitions, a 4-step training run on 2 demos and 2 evaluation episodes, and
compiles with the "aot_eager" backend (it traces the graph as inductor would, without the minutes of C++
code generation inductor takes on a small CPU); where compiling fails there, it records "unavailable" with
the reason.
"""

from __future__ import annotations

import gc
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from . import MODEL_SIZES, machine_info, param_count, random_observation, write_json
from .latency import (
    ACTION_DIM,
    ENV_STATE_DIM,
    HORIZON,
    N_OBS_STEPS,
    PRECISIONS,
    STATE_DIM,
    act_inference_params,
    acting_and_idle,
    build_act,
    build_diffusion_samplers,
    build_onestep,
    chunk_at_nfe,
    current_frame,
    ditx_calls_per_chunk,
    match_act_width,
    match_diffusion_width,
    observation_features,
    on_device,
    policy_chunk,
    round_robin_ms,
    without_inference_cache,
)

NFES = (1, 10)
TRAINED_METHOD = "onestep_flow"


@dataclass(frozen=True)
class GpuBenchPlan:
    """What one `bench gpu` run measures.

    Args:
        model: size of the timed onestep_flow, a name of `bench.MODEL_SIZES` ("paper": `OneStepFlowConfig()`).
        repeats: (warm-up, timed) rounds of the eager round-robin and of the compiled one.
        compile_backend: `torch.compile`'s backend (a name or a backend callable).
        time_budget_s: a compiled variant is started only while the run's elapsed time plus the longest compile
            so far (a minute before the first) stays under this.
        task, steps, eval_at, demos, episodes, size: `run_success_benchmark`'s task, training steps, evaluation
            steps, demonstrations, evaluation episodes and model size (`sim.methods.SIZES`).
        episode_length: evaluation steps before failure (None: the task's).
        device: where everything runs.
    """

    model: str
    repeats: tuple[int, int]
    compile_backend: str | Callable
    time_budget_s: float
    task: str = "push-v3"
    steps: int = 3000
    eval_at: tuple[int, ...] = (1000, 3000)
    demos: int = 30
    episodes: int = 50
    size: str = "bench"
    episode_length: int | None = None
    device: str = "cuda"


PLANS = {
    # The headline harness (`bench success`'s defaults) at 1,000 / 3,000 steps on push-v3.
    "gpu": GpuBenchPlan(model="paper", repeats=(3, 20), compile_backend="inductor", time_budget_s=450.0),
    "tiny": GpuBenchPlan(
        model="tiny", repeats=(1, 3), compile_backend="aot_eager", time_budget_s=600.0, steps=4, eval_at=(2, 4),
        demos=2, episodes=2, episode_length=20, device="cpu",
    ),
}
FIRST_COMPILE_GUESS_S = 60.0


def require_cuda() -> str:
    """Return "cuda", or raise a ValueError naming the missing CUDA device: a CPU run must not pass for the GPU
    figures."""
    if not torch.cuda.is_available():
        raise ValueError(
            "bench gpu measures the GPU figures and needs a CUDA device, but torch.cuda.is_available() is False on "
            f"this machine (torch {torch.__version__}, built for CUDA {torch.version.cuda}). Run it on a machine "
            "with a CUDA GPU, or pass --tiny for a CPU smoke run at a tiny size (not the GPU figures)."
        )
    return "cuda"


# ========= 1. eager latency ============


def time_eager_chunks(plan: GpuBenchPlan, seed: int = 0, log: Callable[..., None] = print) -> tuple[dict, dict]:
    """Stage 1 (module docstring); returns (the `latency` entry, {"policy", "observation"} for stage 3)."""
    device = torch.device(plan.device)
    features = observation_features()
    observation = random_observation(features, 1, N_OBS_STEPS, torch.Generator().manual_seed(seed))
    observation = {key: value.to(device) for key, value in observation.items()}
    onestep = build_onestep(MODEL_SIZES[plan.model], features, seed).to(device)
    target = param_count(onestep.model)
    log(f"[latency] onestep_flow {plan.model}: {target / 1e6:.1f}M parameters; matching ACT and diffusion ...")
    down_dims, diffusion_params = match_diffusion_width(target, features)
    act_width, act_params = match_act_width(target, features)
    diffusion = build_diffusion_samplers(features, down_dims, seed, device)
    act = build_act(features, act_width, seed).to(device)

    acting, idle = acting_and_idle(onestep)
    ditx_calls = {str(n): ditx_calls_per_chunk(onestep, observation, n) for n in NFES}
    fns: dict[str, Callable[[], object]] = {}
    for precision in PRECISIONS:
        for n in NFES:
            chunk = chunk_at_nfe(onestep, observation, n)
            fns[f"{precision}/onestep/{n}"] = on_device(chunk, device, precision)
            uncached = without_inference_cache(onestep, chunk)
            fns[f"{precision}/onestep/{n}_uncached"] = on_device(uncached, device, precision)
        for name, policy in diffusion.items():
            fns[f"{precision}/diffusion/{name}"] = on_device(policy_chunk(policy, observation), device, precision)
        fns[f"{precision}/act"] = on_device(policy_chunk(act, current_frame(observation)), device, precision)
    log(f"[latency] timing {len(fns)} chunks round-robin, {plan.repeats[0]} + {plan.repeats[1]} rounds ...")
    ms = round_robin_ms(fns, *plan.repeats)

    def of(prefix: str) -> dict[str, dict[str, float]]:
        return {
            precision: {key.removeprefix(f"{precision}/{prefix}/"): value for key, value in ms.items()
                        if key.startswith(f"{precision}/{prefix}/")}
            for precision in PRECISIONS
        }

    entry = {
        "observation": {
            "state_dim": STATE_DIM, "environment_state_dim": ENV_STATE_DIM, "action_dim": ACTION_DIM,
            "n_obs_steps": N_OBS_STEPS, "horizon": HORIZON, "batch_size": 1,
        },
        "repeats": {"warmup": plan.repeats[0], "timed": plan.repeats[1]},
        "onestep_flow": {
            "size": plan.model,
            "model": {k: getattr(onestep.config, k) for k in ("n_layers", "dim_model", "n_heads")},
            "params": target,
            "acting_model": "ema_model" if onestep.config.use_ema_for_inference else "model",
            "ditx_calls": ditx_calls,
            "ditx_calls_ok": all(c[acting] == int(n) and c[idle] == 0 for n, c in ditx_calls.items()),
            "ms": of("onestep"),
        },
        "diffusion": {
            "down_dims": list(down_dims),
            "params": diffusion_params,
            "params_over_onestep": diffusion_params / target,
            "ms": of("diffusion"),
        },
        "act": {
            "dim_model": act.config.dim_model,
            "dim_feedforward": act.config.dim_feedforward,
            "chunk_size": act.config.chunk_size,
            "params": act_params,
            "params_at_inference": act_inference_params(act),
            "params_over_onestep": act_params / target,
            "ms": {precision: ms[f"{precision}/act"] for precision in PRECISIONS},
        },
    }
    del diffusion, act, fns
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return entry, {"policy": onestep, "observation": observation}


# ========= 2. training ============


def train_and_evaluate(plan: GpuBenchPlan, out: str | Path, log: Callable[..., None] = print) -> dict:
    """Stage 2 (module docstring): `run_success_benchmark` of onestep_flow on `plan.task`, timed."""
    from ..sim.benchmark import run_success_benchmark

    out = Path(out)
    threads = torch.get_num_threads()  # run_success_benchmark evaluates on one thread
    log(f"[training] {TRAINED_METHOD} ({plan.size}) on {plan.task}, {plan.steps} steps on {plan.device} -> {out}")
    start = time.perf_counter()
    try:
        rows = run_success_benchmark(
            [plan.task], [TRAINED_METHOD], out, steps=plan.steps, episodes=plan.episodes, demos=plan.demos,
            size=plan.size, episode_length=plan.episode_length, eval_at=list(plan.eval_at), device=plan.device,
        )
    finally:
        torch.set_num_threads(threads)
    wall_s = time.perf_counter() - start
    meta = json.loads((out / "results.json").read_text())
    return {
        "task": plan.task,
        "method": TRAINED_METHOD,
        "size": plan.size,
        "steps": plan.steps,
        "eval_at": list(plan.eval_at),
        "demos": plan.demos,
        "episodes": plan.episodes,
        "device": plan.device,
        "wall_s": wall_s,  # demonstrations, training and evaluations
        "train_s": sum(meta["train_s"].values()),  # lerobot-train alone
        "success": {str(row["step"]): row["success_rate"] for row in rows},
        "success_ci95": {str(row["step"]): row["success_ci95"] for row in rows},
        "results": str(out / "results.json"),
    }


# ========= 3. compiled latency ============


def time_compiled_chunks(
    plan: GpuBenchPlan, policy, observation: dict, run_start: float, log: Callable[..., None] = print
) -> dict:
    """Stage 3 (module docstring): `torch.compile(policy.predict_action_chunk)` at each NFE and precision.

    Each variant's first call (its compile) is timed alone, then the compiled variants round-robin. A failure
    is recorded, not raised: "error" on CUDA, "unavailable" elsewhere (a CPU without a working compiler).
    """
    device = torch.device(plan.device)
    backend = plan.compile_backend
    name = backend if isinstance(backend, str) else backend.__name__
    entry: dict = {"backend": name, "first_call_s": {}, "skipped": []}
    fns: dict[str, Callable[[], object]] = {}
    variant = None
    torch._dynamo.reset()
    policy.predict_action_chunk = torch.compile(policy.predict_action_chunk, backend=backend)
    try:
        for variant in [f"{p}/{n}" for n in NFES for p in PRECISIONS]:
            expected = max(entry["first_call_s"].values(), default=FIRST_COMPILE_GUESS_S)
            if time.perf_counter() - run_start + expected > plan.time_budget_s:
                entry["skipped"].append(variant)
                log(f"[compile] skipping {variant}: it would end past the {plan.time_budget_s:.0f} s budget")
                continue
            precision, nfe = variant.split("/")
            fn = on_device(chunk_at_nfe(policy, observation, int(nfe)), device, precision)
            start = time.perf_counter()
            fn()
            entry["first_call_s"][variant] = time.perf_counter() - start
            log(f"[compile] {variant}: first call {entry['first_call_s'][variant]:.1f} s")
            fns[variant] = fn
        variant = "round-robin"
        ms = round_robin_ms(fns, *plan.repeats) if fns else {}
    except Exception as err:  # noqa: BLE001 - any compile failure is a result, not a crash of the run
        # Dynamo's message names the backend's own exception on its second line.
        message = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
        reason = f"{type(err).__name__} at {variant}: {message}"[:1000]
        log(f"[compile] failed: {reason}")
        return {**entry, "status": "error" if device.type == "cuda" else "unavailable", "reason": reason}
    finally:
        del policy.predict_action_chunk  # back to the eager method
    entry["ms"] = {p: {v.split("/")[1]: t for v, t in ms.items() if v.startswith(f"{p}/")} for p in PRECISIONS}
    entry["status"] = "ok" if not entry["skipped"] else "partial"
    return entry


# ========= the command ============


def run_gpu_bench(json_path: str | Path, out: str | Path = "outputs/bench_gpu", tiny: bool = False,
                  verbose: bool = True) -> dict:
    """Run the three stages of the module docstring and write their JSON to `json_path` after each.

    Args:
        json_path: the results JSON.
        out: the training run's folder (demonstrations, lerobot-train runs, results.json).
        tiny: `PLANS["tiny"]` on the CPU instead of `PLANS["gpu"]` on CUDA.
        verbose: print progress and the final table.
    """
    log = print if verbose else (lambda *a, **k: None)
    plan = PLANS["tiny" if tiny else "gpu"]
    if not tiny:
        require_cuda()
    run_start = time.perf_counter()
    device = torch.device(plan.device)
    machine = machine_info()
    machine["device"] = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    result: dict = {
        "command": "lerobot-onestep bench gpu" + (" --tiny" if tiny else ""),
        "tiny": tiny,
        "device": machine["device"],
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "machine": machine,
        "plan": asdict(plan),
        "complete": False,
    }
    result["latency"], timed = time_eager_chunks(plan, log=log)
    write_json(result, json_path)
    result["training"] = train_and_evaluate(plan, out, log=log)
    write_json(result, json_path)
    result["latency"]["onestep_flow"]["compiled"] = time_compiled_chunks(
        plan, timed["policy"], timed["observation"], run_start, log=log
    )
    result["wall_s"] = time.perf_counter() - run_start
    result["complete"] = True
    write_json(result, json_path)
    log(format_table(result))
    return result


def format_table(result: Mapping) -> str:
    lat, train = result["latency"], result["training"]
    e = lat["onestep_flow"]
    compiled = e["compiled"]
    model = e["model"]
    lines = [
        f"ms per action chunk (median of {lat['repeats']['timed']}, batch 1) on {result['device']}, torch "
        f"{result['torch']}",
        f"{'policy':<44}" + "".join(f"{p:>10}" for p in PRECISIONS),
    ]
    for key in e["ms"]["fp32"]:
        label = f"onestep_flow {model['n_layers']}x{model['dim_model']} NFE {key.replace('_uncached', ', cache off')}"
        lines.append(f"{label:<44}" + "".join(f"{e['ms'][p][key]:>10.2f}" for p in PRECISIONS))
    for key in compiled.get("ms", {}).get("fp32", {}):
        label = f"onestep_flow compiled NFE {key}"
        lines.append(f"{label:<44}" + "".join(f"{compiled['ms'][p].get(key, float('nan')):>10.2f}" for p in PRECISIONS))
    if compiled["status"] not in ("ok", "partial"):
        lines.append(f"torch.compile ({compiled['backend']}): {compiled['status']}: {compiled['reason']}")
    d = lat["diffusion"]
    for key in d["ms"]["fp32"]:
        label = f"diffusion {tuple(d['down_dims'])} {key}"
        lines.append(f"{label:<44}" + "".join(f"{d['ms'][p][key]:>10.2f}" for p in PRECISIONS))
    a = lat["act"]
    lines.append(f"{'act (dim ' + str(a['dim_model']) + ')':<44}" + "".join(f"{a['ms'][p]:>10.2f}" for p in PRECISIONS))
    success = ", ".join(f"{rate:.2f} at {step}" for step, rate in train["success"].items())
    lines.append(
        f"{train['method']} ({train['size']}) on {train['task']}: success {success}; training "
        f"{train['train_s']:.0f} s, {train['wall_s']:.0f} s with demos and evaluations ({train['device']})"
    )
    return "\n".join(lines)
