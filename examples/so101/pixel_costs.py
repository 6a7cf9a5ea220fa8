"""What the simulated SO-101's camera track costs on a CPU: rendering, a training step, loading an item.

Each part prints its rows and writes them as JSON; docs/bench_results/so101_pixels_costs.json holds
the measured rows, the command of each part beside them.

    render:  ms per frame of each camera at several sizes, with and without multisampling
    step:    s per training step (forward, backward, AdamW) of bench-size onestep_flow, batch 32, one
             observation step, for one or two cameras at 64 and 96 px
    loader:  ms per item of LeRobot's loader and of the frame cache, on a pixels_agent_pos dataset
    train:   steps/s of a 30-step lerobot-train run on that dataset (`--cache 1` or `0`, `--workers N`)

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python examples/so101/pixel_costs.py render out.json
    OMP_NUM_THREADS=1 python examples/so101/pixel_costs.py loader out.json --dataset DIR
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def render_costs(args) -> list[dict]:
    from lerobot_onestep.sim.so101_env import SO101PickPlaceEnv

    rows = []
    env = SO101PickPlaceEnv(obs_type="pixels_agent_pos", image_size=64)
    env.reset(seed=0)
    for samples in (8, 0):
        for size in (32, 64, 96, 128):
            for camera in ("front", "wrist"):
                env._camera_image(camera, size, samples)
                n = 15
                start = time.perf_counter()
                for _ in range(n):
                    env._camera_image(camera, size, samples)
                rows.append({"samples": samples, "image_size": size, "camera": camera,
                             "ms": 1000 * (time.perf_counter() - start) / n})  # fmt: skip
                print(rows[-1], flush=True)
    env.close()
    return rows


def step_costs(args) -> list[dict]:
    import torch

    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_onestep import OneStepFlowConfig
    from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

    torch.set_num_threads(1)
    rows = []
    for size, n_cameras in [(64, 1), (64, 2), (96, 1), (96, 2)]:
        cameras = ["front", "wrist"][:n_cameras]
        inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (6,))}
        inputs |= {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, size, size)) for c in cameras}
        config = OneStepFlowConfig(
            input_features=inputs, output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))},
            n_layers=4, dim_model=128, n_heads=4, n_obs_steps=1, device="cpu",
        )  # fmt: skip
        policy = OneStepFlowPolicy(config).train()
        optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
        batch = {"observation.state": torch.randn(32, 1, 6), "action": torch.randn(32, 16, 6),
                 "action_is_pad": torch.zeros(32, 16, dtype=torch.bool)}  # fmt: skip
        batch |= {f"observation.images.{c}": torch.rand(32, 1, 3, size, size) for c in cameras}
        times = []
        for _ in range(4):
            start = time.perf_counter()
            loss, _ = policy.forward(batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            times.append(time.perf_counter() - start)
        # The median of the three steps after the first (which allocates).
        rows.append({"image_size": size, "cameras": n_cameras, "batch": 32, "step_s": sorted(times[1:])[1]})
        print(rows[-1], flush=True)
    return rows


def loader_costs(args) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_onestep import frame_cache

    # What a bench run's onestep_flow reads with --policy.n_obs_steps=1: one frame per camera, 16 actions.
    deltas = {"observation.state": [0.0], "observation.images.front": [0.0], "observation.images.wrist": [0.0],
              "action": [k / 10 for k in range(16)]}  # fmt: skip
    dataset = LeRobotDataset(repo_id="local/so101-pick-place", root=args.dataset, delta_timestamps=deltas)
    reader = dataset._ensure_reader()
    indices = list(range(0, len(dataset), max(1, len(dataset) // 200)))
    start = time.perf_counter()
    for idx in indices:
        dataset[idx]
    lerobot_ms = 1000 * (time.perf_counter() - start) / len(indices)
    start = time.perf_counter()
    frame_cache.cached_frame_item(reader, 0)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    for idx in indices:
        frame_cache.cached_frame_item(reader, idx)
    cached_ms = 1000 * (time.perf_counter() - start) / len(indices)
    frames_mb = sum(f.numel() for f in reader._onestep_frames.frames.values()) / 2**20
    row = {"frames": len(dataset), "items_timed": len(indices), "lerobot_ms_per_item": lerobot_ms,
           "cache_ms_per_item": cached_ms, "cache_build_s": build_s, "cache_mb": frames_mb}  # fmt: skip
    print(row)
    return row


def train_speed(args) -> dict:
    from lerobot_onestep.sim.train import train_policy

    os.environ["LEROBOT_ONESTEP_FRAME_CACHE"] = args.cache
    flags = ["--policy.type=onestep_flow", "--policy.n_layers=4", "--policy.dim_model=128", "--policy.n_heads=4",
             "--policy.n_obs_steps=1", "--policy.freq_warmup_steps=5"]  # fmt: skip
    run = Path(args.run_dir)
    start = time.perf_counter()
    train_policy(args.dataset, run, flags, steps=30, batch_size=32, log_freq=5, echo=False, num_workers=args.workers)
    wall = time.perf_counter() - start
    log = run.with_name(run.name + ".log").read_text()
    lines = [line for line in log.splitlines() if "updt_s" in line]

    def column(name: str) -> list[float]:
        return [float(re.search(name + r":([0-9.]+)", line).group(1)) for line in lines]

    update, data = column("updt_s"), column("data_s")
    # The first logged interval holds the start-up (the cache is built, the worker starts): left out.
    mean_step = sum(update[1:]) / len(update[1:]) + sum(data[1:]) / len(data[1:])
    row = {"frame_cache": args.cache == "1", "num_workers": int(re.search(r"--num_workers=(\d+)", log).group(1)),
           "steps": 30, "batch_size": 32, "updt_s": update, "data_s": data, "steps_per_s": 1 / mean_step,
           "wall_s": wall}  # fmt: skip
    print(row)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", choices=["render", "step", "loader", "train"])
    parser.add_argument("out", help="JSON file to write")
    parser.add_argument("--dataset", help="a pixels_agent_pos LeRobotDataset root (loader, train)")
    parser.add_argument("--cache", default="1", choices=["0", "1"], help="train: LEROBOT_ONESTEP_FRAME_CACHE")
    parser.add_argument("--workers", type=int, help="train: data loader workers (default: train_policy's choice)")
    parser.add_argument("--run-dir", default="outputs/pixel_costs_run", help="train: lerobot-train output_dir")
    args = parser.parse_args()
    part = {"render": render_costs, "step": step_costs, "loader": loader_costs, "train": train_speed}[args.part]
    Path(args.out).write_text(json.dumps(part(args), indent=1))


if __name__ == "__main__":
    main()
