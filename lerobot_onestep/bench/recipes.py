"""Mode commitment of 1-NFE objectives on synthetic bimodal action chunks, in one process, in minutes.

`python -m lerobot_onestep.bench.recipes [--steps 3000] [--recipes paper,default,...] [--json PATH]`

Each recipe is a set of `OneStepFlowConfig` overrides: one per value of `objective`. Every recipe trains the
same small DiTX (2 layers x 64, batch 32) with `OneStepFlowPolicy.forward` and the EMA update on the same
synthetic data: a chunk that bends left or right with equal probability (the mode is independent of the
observation), plus a small observation-dependent offset. The screen has no learning-rate schedule: every
recipe trains with AdamW at one constant `LEARNING_RATE`, so an objective's own schedule (the paper's cosine
decay, the others' warm-up-stable-decay) and the config's learning-rate rule do not enter, and the recipes
differ in their objective only. At a few points of training it samples 500 chunks at 1 NFE and at 10 NFE and
counts the chunks within `COMMIT_RADIUS` (RMS) of one of the two mode chunks: the mode commitment. A chunk
between the modes is a blend. This is the quick screen used before a recipe goes to `bench success`; it is
not a success rate on a task.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from lerobot.configs.types import FeatureType, PolicyFeature

from ..configuration_onestep_flow import OBJECTIVES, OneStepFlowConfig
from ..modeling_onestep_flow import OneStepFlowPolicy

# One recipe per objective, named after it: "default", "paper" (Algorithm 4 as written), "maniflow",
# "flow_matching" (fm1 and fm10 in the commitment at 1 and 10 NFE).
RECIPES: dict[str, dict] = {name: {"objective": name} for name in OBJECTIVES}
LEARNING_RATE = 2e-4
BATCH_SIZE = 32
HORIZON, ACTION_DIM, STATE_DIM = 16, 2, 4
COMMIT_RADIUS = 0.15
# The two mode chunks: a forward ramp with a lateral arc of +-0.7 (normalised units).
_S = torch.linspace(0, 1, HORIZON)
MODE = torch.stack([torch.sin(math.pi * _S) * 0.7, _S * 0.8 - 0.4], -1)


def synthetic_batch(batch_size: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(observations (B, 2, STATE_DIM), action chunks (B, HORIZON, ACTION_DIM)) of the bimodal task."""
    obs = torch.randn(batch_size, 2, STATE_DIM, generator=generator) * 0.3
    side = (torch.randint(0, 2, (batch_size,), generator=generator) * 2 - 1).float()
    actions = MODE[None].repeat(batch_size, 1, 1)
    actions[..., 0] = actions[..., 0] * side[:, None]
    actions = actions + 0.03 * torch.randn(batch_size, HORIZON, ACTION_DIM, generator=generator)
    return obs, actions + 0.1 * obs[:, -1, :2][:, None, :]


def mode_commitment(chunks: torch.Tensor, obs: torch.Tensor) -> float:
    """Fraction of chunks within COMMIT_RADIUS (RMS over the chunk) of one of the two modes."""
    offset = 0.1 * obs[:, -1, :2][:, None, :]
    mirrored = MODE.clone()
    mirrored[:, 0] *= -1
    d1 = (chunks - (MODE + offset)).square().mean((1, 2)).sqrt()
    d2 = (chunks - (mirrored + offset)).square().mean((1, 2)).sqrt()
    return (torch.minimum(d1, d2) < COMMIT_RADIUS).float().mean().item()


def run_recipe(overrides: dict, steps: int, n_points: int = 4, seed: int = 0) -> list[dict]:
    """Train one recipe for `steps` steps; return its commitment at 1 and 10 NFE at `n_points` points."""
    torch.manual_seed(seed)
    cfg = OneStepFlowConfig(
        n_layers=2, dim_model=64, n_heads=4, device="cpu", freq_warmup_steps=steps // 5,
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **overrides,
    )
    policy = OneStepFlowPolicy(cfg)
    optimizer = torch.optim.AdamW(policy.model.parameters(), LEARNING_RATE)
    curve = []
    for i in range(steps):
        obs, actions = synthetic_batch(BATCH_SIZE)
        loss, info = policy.forward({"observation.state": obs, "action": actions})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        if (i + 1) % max(1, steps // n_points) == 0 or i + 1 == steps:
            obs, _ = synthetic_batch(500, torch.Generator().manual_seed(1))
            policy.eval()
            with torch.no_grad():
                one = policy.sample_chunk({"observation.state": obs}, num_steps=1)
                ten = policy.sample_chunk({"observation.state": obs}, num_steps=10)
            policy.train()
            point = {"step": i + 1, "commitment_1nfe": mode_commitment(one, obs), "commitment_10nfe": mode_commitment(ten, obs)}
            point.update({k: v for k, v in info.items() if k.startswith(("cfm_", "rcaf_", "loss_"))})
            curve.append(point)
            print(point, flush=True)
    return curve


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--recipes", default=",".join(RECIPES), help=f"comma-separated, from {list(RECIPES)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write {recipe: curve} here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    names = [n.strip() for n in args.recipes.split(",") if n.strip()]
    unknown = [n for n in names if n not in RECIPES]
    if unknown:
        parser.error(f"unknown recipes {unknown}; expected names from {list(RECIPES)}")
    results = {}
    for name in names:
        print(f"== {name}: {RECIPES[name]}", flush=True)
        results[name] = {"overrides": RECIPES[name], "curve": run_recipe(RECIPES[name], args.steps, seed=args.seed)}
        if args.json:
            Path(args.json).write_text(json.dumps({"steps": args.steps, "seed": args.seed, "recipes": results}, indent=1) + "\n")
    print("\n| recipe | commitment at 1 NFE | at 10 NFE |\n| --- | --- | --- |")
    for name, r in results.items():
        last = r["curve"][-1]
        print(f"| {name} | {last['commitment_1nfe']:.2f} | {last['commitment_10nfe']:.2f} |")


if __name__ == "__main__":
    main()
