"""What the policy sees: the frames the simulated SO-101 renders beside the frames its dataset stored.

Replays the first demonstration of a `pixels_agent_pos` dataset written by `lerobot-onestep bench success`
(or `generate_demos`): resets the env with the demonstration's seed, steps it with the stored actions, and
at a few steps puts the rendered front and wrist frames next to the ones LeRobot's loader decodes from the
dataset's videos. Writes a PNG and prints the mean absolute difference of each pair (0-255 levels).

    MUJOCO_GL=egl python examples/so101/frames_side_by_side.py \
        outputs/bench_so101_pixels/data/so101-pick-place docs/so101_frames.png
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from lerobot_onestep.sim.demos import read_demo_info  # noqa: E402
from lerobot_onestep.sim.so101_env import SO101PickPlaceEnv  # noqa: E402

CAMERAS = ("front", "wrist")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="root of a pixels_agent_pos LeRobotDataset of so101-pick-place")
    parser.add_argument("out", help="PNG to write")
    parser.add_argument("--steps", default="0,15,30", help="comma-separated steps of the first episode")
    parser.add_argument("--scale", type=int, default=3, help="nearest-neighbour upscaling of each frame")
    args = parser.parse_args()

    info = read_demo_info(args.dataset)
    dataset = LeRobotDataset(repo_id="local/so101-pick-place", root=args.dataset, episodes=[0])
    steps = [int(s) for s in args.steps.split(",")]
    env = SO101PickPlaceEnv(obs_type="pixels_agent_pos", image_size=info["image_size"], camera_name=info["camera_name"])
    observation, _ = env.reset(seed=info["seeds"][0])
    rows = []
    for step in range(max(steps) + 1):
        item = dataset[step]
        if step in steps:
            tiles = []
            for camera in CAMERAS:
                stored = (item[f"observation.images.{camera}"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                rendered = observation["pixels"][camera]
                error = np.abs(rendered.astype(int) - stored).mean()
                print(f"step {step} {camera}: mean |rendered - stored| = {error:.2f} / 255")
                tiles += [rendered, stored]
            rows.append(np.concatenate(tiles, axis=1))
        observation, *_ = env.step(item["action"].numpy())
    env.close()

    grid = np.concatenate(rows, axis=0).repeat(args.scale, axis=0).repeat(args.scale, axis=1)
    side = info["image_size"] * args.scale
    header = 18
    canvas = Image.new("RGB", (grid.shape[1], grid.shape[0] + header), "white")
    canvas.paste(Image.fromarray(grid), (0, header))
    draw = ImageDraw.Draw(canvas)
    for i, label in enumerate(("front: env", "front: dataset", "wrist: env", "wrist: dataset")):
        draw.text((i * side + 4, 3), label, fill="black")
    for r, step in enumerate(steps):
        draw.text((4, header + r * side + 4), f"step {step}", fill="white")
    canvas.save(args.out)
    print(f"Wrote {args.out}")


if __name__ == "__main__":
    main()
