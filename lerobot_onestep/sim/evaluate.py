"""Closed-loop evaluation of a LeRobot policy on a Meta-World task, along lerobot-eval's code path.

Observations go env -> `preprocess_observation` -> env processors -> the checkpoint's preprocessor ->
`policy.select_action` -> postprocessor -> env, exactly as in `lerobot.scripts.lerobot_eval.rollout`,
which runs each batch of episodes. On top of lerobot-eval's numbers this reports a 95% Wilson interval
for the success rate, episode lengths and the latency of each action-chunk prediction.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs import close_envs, make_env, make_env_pre_post_processors
from lerobot.policies import make_policy, make_pre_post_processors
from lerobot.scripts.lerobot_eval import rollout
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from lerobot.utils.random_utils import set_seed

from .configs import PIXELS_AGENT_POS, POINT_CLOUD_KEY, OneStepSimEnvConfig
from .demos import DEMO_INFO_FILE
from .tasks import get_task

DEFAULT_EVAL_SEED_START = 1000  # lerobot-eval's default seed, far above the demo seeds 0, 1, ...
# Policy types that decode an action chunk in one forward pass and so have no num_inference_steps setting:
# asking them for 1 NFE is what they do; asking for more is an error.
ONE_PASS_POLICY_TYPES = frozenset({"act"})


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (z = 1.96: 95%).

    centre = (p + z^2 / 2n) / (1 + z^2 / n),  half = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n).
    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at p = 0 or 1.
    """
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At p = 0 or 1 the bound at that end is exactly p; computed, it can miss by a rounding error.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


class ChunkLatency:
    """Records the wall-clock time of every `predict_action_chunk` call of a policy while installed.

    The wrapper is an instance attribute shadowing the method, so calls the policy makes on itself
    (`select_action` -> `self.predict_action_chunk`) are timed too; it is removed on exit.
    """

    def __init__(self, policy: nn.Module):
        self.policy = policy
        self.ms: list[float] = []

    def __enter__(self) -> ChunkLatency:
        original = self.policy.predict_action_chunk

        def timed(*args, **kwargs):
            start = time.perf_counter()
            chunk = original(*args, **kwargs)
            if isinstance(chunk, torch.Tensor) and chunk.is_cuda:
                torch.cuda.synchronize(chunk.device)
            self.ms.append(1000.0 * (time.perf_counter() - start))
            return chunk

        self.policy.predict_action_chunk = timed
        return self

    def __exit__(self, *exc) -> None:
        if "predict_action_chunk" in vars(self.policy):
            del self.policy.predict_action_chunk


def evaluate_loaded_policy(
    policy: nn.Module,
    env_cfg: OneStepSimEnvConfig,
    seeds: Sequence[int],
    *,
    preprocessor: Callable | None = None,
    postprocessor: Callable | None = None,
    batch_size: int = 1,
    progress: bool = True,
    return_trajectories: bool = False,
) -> dict[str, Any]:
    """Roll a policy out on `env_cfg`'s task once per seed and summarise the episodes.

    Args:
        policy: Any module with LeRobot's policy interface (`reset`, `select_action`,
            `predict_action_chunk`); a `PreTrainedPolicy` in practice.
        env_cfg: The environment; built with LeRobot's `make_env`.
        seeds: One episode per seed.
        preprocessor, postprocessor: The policy's processor pipelines (identity if None).
        batch_size: Episodes run side by side in one vector env; extra slots of the last batch run on
            the following seeds and are discarded.
        progress: Show a tqdm progress bar over episodes.
        return_trajectories: Also keep each episode's `observation.state` at every step (`length` rows,
            the env's units, the observation each action answered) and the executed actions under
            `per_episode[i]["states"]` / `["actions"]`.

    Returns:
        A dict with `n_episodes`, `successes`, `success_rate`, `success_ci95` (Wilson), `mean_episode_length`,
        `median_chunk_latency_ms`, `n_chunks` and `per_episode` (seed, success, length, sum_reward). On an env
        that reports its progress (SO-101 pick-place: `progress_stages`), each episode also has `progress`
        (the last stage it reached, or None) and the summary `progress_rates` ({stage: the fraction of
        episodes that reached it}).
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate_loaded_policy needs at least one seed.")
    preprocessor = preprocessor or _identity
    postprocessor = postprocessor or _identity
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg, getattr(policy, "config", None))
    envs = make_env(env_cfg, n_envs=batch_size, use_async_envs=False)
    vec_env = envs[env_cfg.type][0]

    per_episode: list[dict[str, Any]] = []
    stages = _env_attribute(vec_env, "progress_stages")
    stages = tuple(stages[0]) if stages else None
    was_training = policy.training
    policy.eval()
    bar = tqdm(total=len(seeds), desc=f"eval {env_cfg.task}", unit="ep", disable=not progress)
    try:
        with ChunkLatency(policy) as latency, torch.no_grad():
            for first in range(0, len(seeds), batch_size):
                batch_seeds = seeds[first : first + batch_size]
                padded = batch_seeds + [batch_seeds[-1] + 1 + i for i in range(batch_size - len(batch_seeds))]
                finished_before = _env_attribute(vec_env, "finished_progress")
                data = rollout(
                    env=vec_env,
                    policy=policy,
                    env_preprocessor=env_preprocessor,
                    env_postprocessor=env_postprocessor,
                    preprocessor=preprocessor,
                    postprocessor=postprocessor,
                    seeds=padded,
                    return_observations=return_trajectories,
                )
                # `done` is cumulative: its first True is the episode's last step.
                lengths = torch.argmax(data["done"].to(torch.int), dim=1) + 1
                reached = _episode_progress(vec_env, finished_before)
                for i, seed in enumerate(batch_seeds):
                    n = int(lengths[i])
                    per_episode.append(
                        {
                            "seed": seed,
                            "success": bool(data["success"][i, :n].any()),
                            "length": n,
                            "sum_reward": float(data["reward"][i, :n].sum()),
                            **({"progress": reached[i]} if reached is not None else {}),
                        }
                    )
                    if return_trajectories:
                        # The observation after the last step is the next episode's first under
                        # LeRobot's same-step autoreset: the n observations the actions answered are kept.
                        per_episode[-1]["states"] = data["observation"][OBS_STATE][i, :n].tolist()
                        per_episode[-1]["actions"] = data["action"][i, :n].tolist()
                bar.update(len(batch_seeds))
                bar.set_postfix(success=f"{np.mean([e['success'] for e in per_episode]):.2f}")
    finally:
        bar.close()
        policy.train(was_training)
        close_envs(envs)

    n_success = sum(e["success"] for e in per_episode)
    low, high = wilson_interval(n_success, len(per_episode))
    return {
        "task": env_cfg.task,
        "n_episodes": len(per_episode),
        "successes": n_success,
        "success_rate": n_success / len(per_episode),
        "success_ci95": [low, high],
        "mean_episode_length": float(np.mean([e["length"] for e in per_episode])),
        "median_chunk_latency_ms": float(np.median(latency.ms)) if latency.ms else float("nan"),
        "n_chunks": len(latency.ms),
        "seeds": [seeds[0], seeds[-1]],
        **({"progress_rates": progress_rates(stages, [e["progress"] for e in per_episode])} if stages else {}),
        "per_episode": per_episode,
    }


def progress_rates(stages: Sequence[str], reached: Sequence[str | None]) -> dict[str, float]:
    """{stage: the fraction of episodes whose last stage reached is that one or a later one of `stages`}."""
    if not reached:
        raise ValueError("progress_rates needs at least one episode.")
    index = {stage: i for i, stage in enumerate(stages)}
    unknown = sorted({r for r in reached if r is not None and r not in index})
    if unknown:
        raise ValueError(f"progress stages {unknown} are not among {list(stages)}.")
    depth = [index[r] + 1 if r is not None else 0 for r in reached]
    return {stage: sum(d > i for d in depth) / len(depth) for i, stage in enumerate(stages)}


def _env_attribute(vec_env, name: str) -> list | None:
    """`name` of every sub-env (through its wrappers; a list as a copy), or None when the env has no such
    attribute."""
    try:
        return [list(v) if isinstance(v, list) else v for v in vec_env.get_attr(name)]
    except AttributeError:
        return None


def _episode_progress(vec_env, finished_before: list | None) -> list | None:
    """The last progress stage of the episode each sub-env just ran: the first episode it finished since
    `finished_before` (its `finished_progress` before the rollout), else the one still running."""
    if finished_before is None:
        return None
    finished_after = _env_attribute(vec_env, "finished_progress")
    running = _env_attribute(vec_env, "progress")
    return [
        after[len(before)] if len(after) > len(before) else current
        for before, after, current in zip(finished_before, finished_after, running, strict=True)
    ]


def multimodal_summary(
    spec, per_episode: list[dict[str, Any]], fps: float, demo_routes: Sequence[str] | None = None
) -> dict[str, Any]:
    """Mode commitment (fraction of episodes on one of the expert's routes rather than a blend), the count
    of each route, and the mean jerk of executed trajectories; each episode gets its `route` and `jerk`.
    With `demo_routes` (the route of each demonstration) also their counts and the route-share distance
    of the committed rollouts to them (`pointmass_env.route_share_distance`)."""
    from .pointmass_env import mode_commitment, route_share_distance

    for episode in per_episode:
        # Results written before the autoreset row was dropped hold length + 1 states; the last is the
        # next episode's start.
        states = episode["states"][: episode["length"]]
        episode.update(spec.episode_metrics(states, fps))
    labels = [e["route"] for e in per_episode]
    summary = {
        "mode_commitment": float(mode_commitment(labels, spec.routes)),
        "route_counts": {label: labels.count(label) for label in sorted(set(labels))},
        "mean_jerk": float(np.mean([e["jerk"] for e in per_episode])),
    }
    if demo_routes:
        demo_routes = list(demo_routes)
        summary["demo_route_counts"] = {route: demo_routes.count(route) for route in sorted(set(demo_routes))}
        summary["route_share_distance"] = route_share_distance(
            summary["route_counts"], summary["demo_route_counts"], spec.routes
        )
    return summary


def _identity(x):
    return x


def demo_info_of_checkpoint(checkpoint_dir: str | Path, task: str) -> dict[str, Any]:
    """The `generate_demos` record (seeds, routes, ...) of the `task` demonstrations a checkpoint was trained
    on, from the dataset its train_config.json points to (empty when that dataset has no such record)."""
    train_config = Path(checkpoint_dir) / "train_config.json"
    if not train_config.exists():
        return {}
    root = json.loads(train_config.read_text()).get("dataset", {}).get("root")
    info_path = Path(root) / DEMO_INFO_FILE if root else None
    if info_path is None or not info_path.exists():
        return {}
    info = json.loads(info_path.read_text())
    return info if info.get("task") == task else {}


def check_disjoint_seeds(eval_seeds: Iterable[int], demo_seeds: Iterable[int]) -> None:
    """Raise a ValueError if any evaluation seed is also a demonstration seed."""
    overlap = sorted(set(eval_seeds) & set(demo_seeds))
    if overlap:
        shown = ", ".join(map(str, overlap[:10])) + (", ..." if len(overlap) > 10 else "")
        raise ValueError(
            f"{len(overlap)} evaluation seed(s) are also demonstration seeds ({shown}): the policy would be "
            "scored on initial configurations it was trained on. Choose a seed_start past the demo seeds."
        )


def evaluate_policy(
    checkpoint_dir: str | Path,
    task: str,
    n_episodes: int,
    seed_start: int = DEFAULT_EVAL_SEED_START,
    obs_type: str | None = None,
    *,
    num_inference_steps: int | None = None,
    config_overrides: dict[str, Any] | None = None,
    episode_length: int | None = None,
    exclude_seeds: Iterable[int] = (),
    device: str | None = None,
    batch_size: int = 1,
    progress: bool = True,
    return_trajectories: bool = False,
) -> dict[str, Any]:
    """Evaluate a saved LeRobot policy (any type) on a benchmark task over seeds seed_start, seed_start + 1, ...

    The checkpoint's processors are loaded with `make_pre_post_processors(policy_cfg, pretrained_path=...)`
    and the policy with `make_policy`, as lerobot-eval does. The evaluation seeds must be disjoint from the
    demonstration seeds recorded with the training dataset (found through the checkpoint's
    train_config.json) and from `exclude_seeds`; overlapping seeds raise a ValueError.

    Args:
        checkpoint_dir: A `pretrained_model` directory (config.json, model.safetensors, processors).
        task: Benchmark task name (`tasks.TASK_HELP`).
        n_episodes: Number of episodes, one per seed.
        seed_start: First evaluation seed.
        obs_type: "state", "pixels_state", "pixels_agent_pos" or "pointcloud_state"; default: from the
            policy's inputs (cameras: pixels_state, or pixels_agent_pos without
            `observation.environment_state`; `observation.point_cloud`: pointcloud_state).
        num_inference_steps: Override of the policy config's `num_inference_steps` (NFE), e.g. 1 or 10; a
            policy of ONE_PASS_POLICY_TYPES accepts 1 only.
        config_overrides: Policy config fields to set before the policy is built, e.g.
            `{"noise_scheduler_type": "DDPM"}` to sample a diffusion checkpoint with another scheduler;
            each must be a field of the checkpoint's config.
        episode_length: Steps before an episode counts as a failure; default the env's horizon.
        exclude_seeds: More seeds to refuse.
        device: Torch device; default the checkpoint's, or "cpu" when CUDA is unavailable.
        batch_size: Episodes run side by side.
        progress: Show a progress bar.
        return_trajectories: Keep each episode's states and actions (see `evaluate_loaded_policy`).

    Returns:
        `evaluate_loaded_policy`'s summary plus `checkpoint`, `policy_type` and `num_inference_steps` (1 for
        ONE_PASS_POLICY_TYPES).
    """
    checkpoint_dir = Path(checkpoint_dir)
    if n_episodes < 1:
        raise ValueError(f"n_episodes={n_episodes} is invalid: expected an integer >= 1.")
    seeds = list(range(seed_start, seed_start + n_episodes))
    # The demonstrations' record, read once: its seeds are refused here, its routes score multimodal rollouts.
    demo_info = demo_info_of_checkpoint(checkpoint_dir, task)
    check_disjoint_seeds(seeds, [*demo_info.get("seeds", []), *exclude_seeds])

    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint_dir)
    policy_cfg.pretrained_path = checkpoint_dir
    if device is None:
        device = policy_cfg.device if torch.cuda.is_available() else "cpu"
    policy_cfg.device = device
    one_pass = policy_cfg.type in ONE_PASS_POLICY_TYPES and not hasattr(policy_cfg, "num_inference_steps")
    if num_inference_steps is not None and not (one_pass and num_inference_steps == 1):
        if not hasattr(policy_cfg, "num_inference_steps"):
            raise ValueError(
                f"num_inference_steps={num_inference_steps} was given but policy type {policy_cfg.type!r} has no "
                "num_inference_steps setting."
            )
        policy_cfg.num_inference_steps = num_inference_steps
    for field, value in (config_overrides or {}).items():
        if not hasattr(policy_cfg, field):
            raise ValueError(
                f"config_overrides names {field!r}, which the {policy_cfg.type!r} config of {checkpoint_dir} does not have."
            )
        setattr(policy_cfg, field, value)

    cameras = [key.split(".")[-1] for key in policy_cfg.image_features]
    point_cloud = policy_cfg.input_features.get(POINT_CLOUD_KEY)
    if obs_type is None:
        if cameras:
            obs_type = "pixels_state" if OBS_ENV_STATE in policy_cfg.input_features else PIXELS_AGENT_POS
        else:
            obs_type = "pointcloud_state" if point_cloud else "state"
    env_kwargs: dict[str, Any] = {"obs_type": obs_type}
    if point_cloud is not None:
        env_kwargs["num_points"] = int(point_cloud.shape[0])
    if episode_length is not None:
        env_kwargs["episode_length"] = episode_length
    if cameras:
        env_kwargs["camera_name"] = ",".join(cameras)
        env_kwargs["image_size"] = int(next(iter(policy_cfg.image_features.values())).shape[-1])
    spec = get_task(task)
    env_cfg = spec.env_config(**env_kwargs)

    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg)
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=policy_cfg,
        pretrained_path=str(checkpoint_dir),
        preprocessor_overrides={
            "device_processor": {"device": str(device)},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    set_seed(seed_start)
    result = evaluate_loaded_policy(
        policy,
        env_cfg,
        seeds,
        preprocessor=preprocessor,
        postprocessor=postprocessor,
        batch_size=batch_size,
        progress=progress,
        return_trajectories=return_trajectories or spec.multimodal,
    )
    if spec.multimodal:
        result.update(multimodal_summary(spec, result["per_episode"], env_cfg.fps, demo_info.get("routes")))
        if not return_trajectories:
            for episode in result["per_episode"]:
                del episode["actions"]
    return {
        "checkpoint": str(checkpoint_dir),
        "policy_type": policy_cfg.type,
        "num_inference_steps": 1 if one_pass else getattr(policy_cfg, "num_inference_steps", None),
        **({"config_overrides": dict(config_overrides)} if config_overrides else {}),
        **result,
        "task": task,
    }
