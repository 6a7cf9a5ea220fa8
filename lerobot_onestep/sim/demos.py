"""Demonstrations from the benchmark tasks' scripted experts (see `tasks`), written as a local LeRobotDataset."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from datasets.utils.tqdm import are_progress_bars_disabled, disable_progress_bars, enable_progress_bars
from tqdm import tqdm

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .configs import POINT_CLOUD_KEY, PIXELS_AGENT_POS, has_cameras, has_environment_state, parse_cameras
from .tasks import SimTask, get_task

# Written next to LeRobot's own metadata; LeRobotDataset leaves other files in meta/ alone.
DEMO_INFO_FILE = "meta/onestep_demos.json"

STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper"]
ENV_STATE_NAMES = [
    *(f"obj1_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")),
    *(f"obj2_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")),
    "goal_x",
    "goal_y",
    "goal_z",
]
ACTION_NAMES = ["dx", "dy", "dz", "grip"]


def dataset_features(
    task: SimTask,
    obs_type: str,
    image_size: int,
    cameras: list[str],
    num_points: int = 512,
    use_videos: bool = False,
) -> dict[str, dict]:
    """LeRobotDataset feature spec for a task's env observations under their LeRobot names: no
    `observation.environment_state` with "pixels_agent_pos", cameras as "video" or "image" features."""
    names = task.dataset_names()
    features = {OBS_STATE: {"dtype": "float32", "shape": (len(names["state"]),), "names": names["state"]}}
    if has_environment_state(obs_type):
        features[OBS_ENV_STATE] = {
            "dtype": "float32",
            "shape": (len(names["environment_state"]),),
            "names": names["environment_state"],
        }
    features[ACTION] = {"dtype": "float32", "shape": (len(names["action"]),), "names": names["action"]}
    if obs_type == "pointcloud_state":
        features[POINT_CLOUD_KEY] = {"dtype": "float32", "shape": (num_points, 3), "names": ["points", "xyz"]}
    if has_cameras(obs_type):
        for camera in cameras:
            features[f"{OBS_IMAGES}.{camera}"] = {
                "dtype": "video" if use_videos else "image",
                "shape": (image_size, image_size, 3),
                "names": ["height", "width", "channels"],
            }
    return features


def generate_demos(
    task: str,
    n_episodes: int,
    root: str | Path,
    *,
    seed_start: int = 0,
    obs_type: str = "state",
    image_size: int = 96,
    num_points: int | None = None,
    camera_name: str | None = None,
    use_videos: bool | None = None,
    max_steps: int | None = None,
    steps_after_success: int | None = None,
    max_attempts: int | None = None,
    repo_id: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Record `n_episodes` successful scripted-expert episodes of a benchmark task into a LeRobotDataset.

    Seeds seed_start, seed_start + 1, ... are tried in order; an episode is kept only if the expert
    succeeds (the env's own flag, e.g. Meta-World's `info["success"]`) within `max_steps`, and it is cut `steps_after_success`
    steps after the first success. Failed seeds are skipped until `n_episodes` episodes succeeded. Each
    frame holds the observation at step t and the expert's action at t (in the env's action units). The seeds
    kept (one per episode, in episode order) and the seeds that failed go to `meta/onestep_demos.json`
    (see `read_demo_info`), so evaluation can refuse to reuse them; so does each episode's route when the
    expert picks one (`expert.route`, the multimodal tasks).

    Args:
        task: Benchmark task name (`tasks.TASK_HELP`), e.g. "reach-v3".
        n_episodes: Number of successful episodes to record.
        root: Directory of the new dataset; must not exist unless `overwrite`.
        seed_start: First seed tried.
        obs_type: "state", "pixels_state" (adds camera images), "pixels_agent_pos" (SO-101: the cameras
            and the joint positions, no `observation.environment_state`) or, on Meta-World,
            "pointcloud_state" (adds `observation.point_cloud`, float32 (num_points, 3)).
        image_size: Side of the camera images.
        num_points: Points per cloud with "pointcloud_state"; default the env config's (512).
        camera_name: Comma-separated camera names; default the env config's ("front,wrist" for the
            SO-101's "pixels_agent_pos").
        use_videos: Store the cameras as videos (AV1, one file per camera, as lerobot-record does) rather
            than PNG frames; default True for "pixels_agent_pos", the track of what a real arm records,
            and False for "pixels_state", whose datasets stay as they were.
        max_steps: Steps allowed for the expert to succeed; default the env's horizon.
        steps_after_success: Frames recorded after the first success; default 5 on Meta-World (which
            keeps stepping after a success) and 0 elsewhere.
        max_attempts: Seeds tried before giving up; default 3 * n_episodes + 10.
        repo_id: Dataset repo id stored in its metadata; default "local/<task>".
        overwrite: Delete an existing `root` first.
        progress: Show a tqdm progress bar.

    Returns:
        The dataset root.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes={n_episodes} is invalid: expected an integer >= 1.")
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise FileExistsError(f"Dataset root {root} exists and is not empty; pass overwrite=True to replace it.")
        shutil.rmtree(root)
    elif root.exists():
        root.rmdir()  # LeRobotDataset.create insists on creating the directory itself
    max_attempts = 3 * n_episodes + 10 if max_attempts is None else max_attempts

    spec = get_task(task)
    env_kwargs: dict = {"obs_type": obs_type, "image_size": image_size}
    if camera_name is not None:
        env_kwargs["camera_name"] = camera_name
    if max_steps is not None:
        env_kwargs["episode_length"] = max_steps
    if num_points is not None:
        if obs_type != "pointcloud_state":
            raise ValueError(f"num_points={num_points!r} needs obs_type='pointcloud_state', got obs_type={obs_type!r}.")
        env_kwargs["num_points"] = num_points
    env_cfg = spec.env_config(**env_kwargs)  # validates the arguments, fills in the env's defaults
    max_steps, camera_name = env_cfg.episode_length, env_cfg.camera_name
    if steps_after_success is None:
        steps_after_success = 5 if spec.suite == "metaworld" else 0
    env = spec.make_env(**{k: v for k, v in env_cfg.gym_kwargs.items() if k != "task"})
    expert = spec.make_expert()
    cameras = parse_cameras(camera_name)
    use_videos = obs_type == PIXELS_AGENT_POS if use_videos is None else use_videos
    features = dataset_features(spec, obs_type, image_size, cameras, getattr(env_cfg, "num_points", 512), use_videos)
    dataset = LeRobotDataset.create(
        repo_id=repo_id or f"local/{task}",
        fps=env_cfg.fps,
        features=features,
        root=root,
        robot_type=spec.robot_type,
        use_videos=use_videos,
        image_writer_threads=2 if has_cameras(obs_type) else 0,
    )

    kept_seeds: list[int] = []
    routes: list[str] = []
    failed_seeds: list[int] = []
    lengths: list[int] = []
    bar = tqdm(total=n_episodes, desc=f"{task} expert demos", unit="ep", disable=not progress)
    # `save_episode` shows a progress bar of its own per episode; one bar over episodes is enough.
    restore_bars = not are_progress_bars_disabled()
    disable_progress_bars()
    seed = seed_start
    try:
        while len(kept_seeds) < n_episodes:
            if seed - seed_start >= max_attempts:
                raise RuntimeError(
                    f"The {task} expert succeeded on only {len(kept_seeds)} of {max_attempts} seeds "
                    f"({seed_start}..{seed - 1}); asked for {n_episodes} episodes. Raise max_attempts or max_steps."
                )
            frames, success = _expert_episode(env, expert, seed, max_steps, steps_after_success)
            if success:
                for frame in frames:
                    dataset.add_frame(frame)
                dataset.save_episode()
                kept_seeds.append(seed)
                if getattr(expert, "route", None) is not None:
                    routes.append(str(expert.route))
                lengths.append(len(frames))
                bar.update(1)
            else:
                failed_seeds.append(seed)
            bar.set_postfix(seed=seed, failed=len(failed_seeds))
            seed += 1
    finally:
        bar.close()
        env.close()
        dataset.finalize()
        if restore_bars:
            enable_progress_bars()

    info = {
        "task": task,
        "expert": type(getattr(expert, "policy", expert)).__name__,
        "obs_type": obs_type,
        "image_size": image_size if has_cameras(obs_type) else None,
        "camera_name": camera_name if has_cameras(obs_type) else None,
        **({"use_videos": use_videos} if has_cameras(obs_type) else {}),
        **(
            {"point_cloud_cameras": env_cfg.point_cloud_cameras, "num_points": env_cfg.num_points}
            if obs_type == "pointcloud_state"
            else {}
        ),
        "fps": env_cfg.fps,
        "max_steps": max_steps,
        "steps_after_success": steps_after_success,
        "seeds": kept_seeds,
        "failed_seeds": failed_seeds,
        "episode_lengths": lengths,
        **({"routes": routes} if routes else {}),
        "expert_success_rate": len(kept_seeds) / (len(kept_seeds) + len(failed_seeds)),
    }
    (root / DEMO_INFO_FILE).write_text(json.dumps(info, indent=2))
    return root


def _expert_episode(
    env, expert, seed: int, max_steps: int, steps_after_success: int
) -> tuple[list[dict], bool]:
    """Frames of one expert episode, and whether it succeeded."""
    observation, _ = env.reset(seed=seed)
    expert.reset(seed)
    frames: list[dict] = []
    steps_left: int | None = None
    for _ in range(max_steps):
        action = expert(env)
        frame = {OBS_STATE: observation["agent_pos"], ACTION: action}
        if "environment_state" in observation:
            frame[OBS_ENV_STATE] = observation["environment_state"]
        for camera, image in observation.get("pixels", {}).items():
            frame[f"{OBS_IMAGES}.{camera}"] = image
        if "point_cloud" in observation:
            frame[POINT_CLOUD_KEY] = observation["point_cloud"]
        frame["task"] = env.task_description
        frames.append(frame)
        # Meta-World's env keeps going after a success; our wrapper's termination is ignored here so
        # that the few frames after it are recorded too.
        observation, _, terminated, truncated, info = env.step(action)
        if terminated and not info["is_success"]:
            break  # e.g. the point mass touched its obstacle
        if steps_left is None and info["is_success"]:
            steps_left = steps_after_success
        elif steps_left is not None:
            steps_left -= 1
        if steps_left == 0 or (truncated and steps_left is None):
            break
    return frames, steps_left is not None


# The name of the first version, which recorded Meta-World tasks only.
generate_metaworld_demos = generate_demos


def read_demo_info(root: str | Path) -> dict:
    """The demo record `generate_demos` wrote (task, kept `seeds`, `failed_seeds`, ...)."""
    path = Path(root) / DEMO_INFO_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: {root} was not written by generate_demos.")
    return json.loads(path.read_text())
