"""Peak memory of onestep_flow training: host RSS on the CPU, allocated memory on a GPU.

    python -m lerobot_onestep.bench.memory [--size paper|cpu] [--batch-size 64] [--image] [--json PATH]

Each measurement runs in a fresh subprocess so that the peak RSS belongs to that configuration only.
Besides the measured peak, the report lists the bytes of the student, the EMA teacher and AdamW's two
moments: the EMA copy lives on the policy's device, once.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time

import torch


def _features(image: bool):
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (35,)),
    }
    if image:
        inputs["observation.images.top"] = PolicyFeature(FeatureType.VISUAL, (3, 84, 84))
    return {"input_features": inputs, "output_features": {"action": PolicyFeature(FeatureType.ACTION, (4,))}}


def _current_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def measure(size: str, batch_size: int, image: bool, steps: int, device: str) -> dict:
    """Run `steps` full-objective training steps in this process and report its peak memory."""
    from lerobot_onestep import OneStepFlowConfig
    from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

    rss_before_mb = _current_rss_mb()  # the interpreter, torch and lerobot, before any model exists
    overrides = {"device": device, "freq_warmup_steps": 0}
    cfg = OneStepFlowConfig.cpu_preset(**overrides) if size == "cpu" else OneStepFlowConfig(**overrides)
    cfg.input_features, cfg.output_features = _features(image).values()
    torch.manual_seed(0)
    policy = OneStepFlowPolicy(cfg).to(device).train()
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    n_obs, horizon = cfg.n_obs_steps, cfg.horizon
    batch = {
        "observation.state": torch.randn(batch_size, n_obs, 4, device=device),
        "observation.environment_state": torch.randn(batch_size, n_obs, 35, device=device),
        "action": torch.randn(batch_size, horizon, 4, device=device),
        "action_is_pad": torch.zeros(batch_size, horizon, dtype=torch.bool, device=device),
    }
    if image:
        batch["observation.images.top"] = torch.rand(batch_size, n_obs, 3, 84, 84, device=device)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        policy.update()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)

    def nbytes(params) -> int:
        return sum(p.numel() * p.element_size() for p in params)

    ema_devices = {str(p.device) for p in policy.ema_model.parameters()}
    student_devices = {str(p.device) for p in policy.model.parameters()}
    adam_bytes = sum(
        state[k].numel() * state[k].element_size()
        for state in optimizer.state.values()
        for k in ("exp_avg", "exp_avg_sq")
    )
    result = {
        "size": size,
        "batch_size": batch_size,
        "image": image,
        "device": device,
        "params_student": sum(p.numel() for p in policy.model.parameters()),
        "bytes_student": nbytes(policy.model.parameters()),
        "bytes_ema": nbytes(policy.ema_model.parameters()),
        "bytes_adam_state": adam_bytes,
        "ema_on_student_device": ema_devices == student_devices,
        "rss_before_model_mb": rss_before_mb,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "step_s": times,
    }
    if device.startswith("cuda"):
        result["peak_gpu_allocated_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def run_memory(size: str = "paper", batch_size: int = 64, image: bool = False, steps: int = 2,
               device: str | None = None, json_path: str | None = None) -> dict:
    """Measure in a fresh subprocess and return (and optionally write) the report."""
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    args = [sys.executable, "-m", "lerobot_onestep.bench.memory", "--_child", "--size", size,
            "--batch-size", str(batch_size), "--steps", str(steps), "--device", device]
    if image:
        args.append("--image")
    proc = subprocess.run(args, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"memory measurement failed:\n{proc.stderr[-4000:]}")
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    report["machine"] = {"platform": platform.platform(), "torch": torch.__version__,
                         "threads": torch.get_num_threads()}
    if json_path:
        with open(json_path, "w") as f:
            json.dump(report, f, indent=2)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=("paper", "cpu"), default="paper")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--image", action="store_true")
    parser.add_argument("--device", default=None)
    parser.add_argument("--json", default=None)
    parser.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args._child:
        print(json.dumps(measure(args.size, args.batch_size, args.image, args.steps, args.device)))
        return 0
    r = run_memory(args.size, args.batch_size, args.image, args.steps, args.device, args.json)
    mb = 2**20
    print(f"onestep_flow {r['size']} size ({r['params_student'] / 1e6:.1f}M params), batch {r['batch_size']}, "
          f"{'state + 84x84 camera' if r['image'] else 'state only'}, {r['device']}")
    print(f"  peak RSS            {r['peak_rss_mb']:.0f} MB ({r['rss_before_model_mb']:.0f} MB before the model)")
    if "peak_gpu_allocated_mb" in r:
        print(f"  peak GPU allocated  {r['peak_gpu_allocated_mb']:.0f} MB")
    print(f"  student / EMA / Adam {r['bytes_student'] / mb:.0f} / {r['bytes_ema'] / mb:.0f} / "
          f"{r['bytes_adam_state'] / mb:.0f} MB; EMA on the student's device: {r['ema_on_student_device']}")
    print(f"  step time           {', '.join(f'{t:.2f}' for t in r['step_s'])} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
