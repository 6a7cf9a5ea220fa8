"""Pictures of the multimodal track from a `lerobot-onestep bench success` run on `pointmass-bimodal`.

    lerobot-onestep bench figures --bench outputs/bench_pointmass [more runs ...] --out docs/multimodal

* `rollouts.png`: every evaluation episode of every method drawn on the 2-D map, coloured by route
  (left, right, blend), the executed paths being the `observation.state` rows the evaluation kept.
* `flows.png`: the paths of 100 noise samples through each model's sampler (Euler steps of onestep_flow
  and flow matching, DDIM steps of diffusion) for two observations from the demonstrations: the start,
  where the expert goes either way, and a point on the left route, where only one way is right. Drawn is
  the first action of the chunk, (vx, vy) in normalised units, from the noise (grey) to the sample.
* `spectrum.png`: the mean magnitude of the orthonormal DCT-II over each chunk's horizon, per frequency,
  of the chunks each model samples for demonstration observations, against the expert's chunks there
  (both in normalised action units).

The paths of a model are recorded while it samples: `OneStepFlowPolicy.sample_path` for onestep_flow and
its ablations; for LeRobot's diffusion, by wrapping its noise scheduler's `step` for the duration.
"""

from __future__ import annotations

import argparse
import json
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..losses import dct_ii
from ..sim.evaluate import multimodal_summary
from ..sim.report import markdown_table
from ..sim.tasks import get_task

ROUTE_COLOURS = {"left": "tab:blue", "right": "tab:orange", "blend": "tab:red", "over": "tab:green"}


def load_run(checkpoint: str | Path, num_inference_steps: int | None = None):
    """(policy, preprocessor) of a `pretrained_model` directory, on the CPU, in eval mode."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.factory import get_policy_class

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.device = "cpu"
    if num_inference_steps is not None:
        cfg.num_inference_steps = num_inference_steps
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    policy.eval()
    preprocessor, _ = make_pre_post_processors(
        policy_cfg=cfg, pretrained_path=str(checkpoint), preprocessor_overrides={"device_processor": {"device": "cpu"}}
    )
    return policy, preprocessor


@contextmanager
def _recording_scheduler(scheduler, states: list[Tensor]):
    """Append every `prev_sample` of a diffusers scheduler's `step` to `states` while installed."""
    original = scheduler.step

    def step(*args, **kwargs):
        out = original(*args, **kwargs)
        states.append(out.prev_sample.detach().clone())
        return out

    scheduler.step = step
    try:
        yield
    finally:
        del scheduler.step


@torch.no_grad()
def sampling_path(policy, batch: dict[str, Tensor], noise: Tensor) -> Tensor:
    """(steps + 1, B, horizon, action_dim): a policy's sampler from `noise` to the chunk, normalised units.

    `batch` is a preprocessed batch with observation windows (B, n_obs_steps, ...), as from a
    LeRobotDataset with the policy's delta timestamps.
    """
    if policy.config.type == "diffusion":
        model = policy.diffusion
        window = {k: v for k, v in batch.items() if k.startswith("observation.")}
        global_cond = model._prepare_global_conditioning(window)
        states = [noise]
        with _recording_scheduler(model.noise_scheduler, states):
            model.conditional_sample(noise.shape[0], global_cond=global_cond, noise=noise)
        return torch.stack(states)
    window = policy._observation_window(batch)
    return torch.stack(policy.sample_path(window, noise=noise))


def chunk_spectrum(chunks: Tensor) -> np.ndarray:
    """Mean |DCT-II| per frequency over the horizon of (B, horizon, action_dim) chunks (mean over B and dims)."""
    return dct_ii(chunks.to(torch.float64), dim=-2).abs().mean(dim=(0, 2)).numpy()


def _policy_dataset(policy, dataset_root: Path):
    """The LeRobotDataset at `dataset_root` with the policy's observation and action windows."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(f"local/{dataset_root.name}", root=dataset_root)
    cfg = policy.config
    deltas = {}
    for key in cfg.input_features:
        if cfg.observation_delta_indices is not None:
            deltas[key] = [i / meta.fps for i in cfg.observation_delta_indices]
    deltas["action"] = [i / meta.fps for i in cfg.action_delta_indices]
    return LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root, delta_timestamps=deltas)


def _collate(dataset, indices: list[int]) -> dict[str, Any]:
    """Frames `indices` of `dataset`, stacked into one batch."""
    items = [dataset[i] for i in indices]
    batch: dict[str, Any] = {}
    for key in items[0]:
        values = [item[key] for item in items]
        batch[key] = torch.stack(values) if isinstance(values[0], Tensor) else values
    return batch


def _runs(bench: dict[str, Any], task: str) -> list[dict[str, Any]]:
    return [r for r in bench["results"] if r["task"] == task]


def figure_rollouts(rows: list[dict[str, Any]], path: Path) -> Path:
    """One panel per method: its evaluation paths on the map, coloured by route label."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..sim.pointmass_env import GOAL, OBSTACLE_CENTER, OBSTACLE_RADIUS, START

    cols = min(4, len(rows))
    n_rows = -(-len(rows) // cols)
    fig, axes = plt.subplots(n_rows, cols, figsize=(3.0 * cols, 3.2 * n_rows), squeeze=False)
    for ax, row in zip(axes.flat, rows, strict=False):
        for episode in row["per_episode"]:
            xy = np.asarray(episode["states"][: episode["length"]])[:, :2]
            ax.plot(xy[:, 0], xy[:, 1], color=ROUTE_COLOURS.get(episode["route"], "k"), lw=0.6, alpha=0.5)
        ax.add_patch(plt.Circle(OBSTACLE_CENTER, OBSTACLE_RADIUS, color="0.3"))
        ax.plot(*START, "k^", ms=5)
        ax.plot(*GOAL, "g*", ms=10)
        counts = ", ".join(f"{k} {v}" for k, v in row["route_counts"].items())
        ax.set_title(f"{row['method']}: success {row['success_rate']:.2f}\n{counts}", fontsize=8)
        ax.set_xlim(-1.2, 1.2)
        ax.set_ylim(-1.3, 1.3)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in list(axes.flat)[len(rows) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _observation_indices(dataset_root: Path) -> tuple[int, int]:
    """Dataset frames for the flow figure: the first frame of episode 0 (the start, where either route is
    right) and the frame of the first left-route episode nearest the obstacle's level (y = 0)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((dataset_root / "meta" / "onestep_demos.json").read_text())
    dataset = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root)
    left = info["routes"].index("left")
    episodes = dataset.meta.episodes
    start, end = int(episodes[left]["dataset_from_index"]), int(episodes[left]["dataset_to_index"])
    ys = [float(dataset.hf_dataset[i]["observation.state"][1]) for i in range(start, end)]
    return int(episodes[0]["dataset_from_index"]), start + int(np.argmin(np.abs(ys)))


def figure_spectrum(spectra: dict[str, np.ndarray], expert: np.ndarray, path: Path) -> Path:
    """Mean |DCT-II| per frequency index of sampled chunks against the expert's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    ax.semilogy(np.arange(len(expert)), expert, "k-", lw=2.5, label="expert")
    for label, spectrum in spectra.items():
        ax.semilogy(np.arange(len(spectrum)), spectrum, lw=1.2, label=label)
    ax.set_xlabel("DCT-II frequency index k (horizon 16)")
    ax.set_ylabel("mean |coefficient|")
    ax.legend(fontsize=7, ncols=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def make_figures(
    bench_dirs: str | Path | list[str | Path],
    out_dir: str | Path,
    task: str = "pointmass-bimodal",
    n_samples: int = 100,
    n_chunks: int = 256,
    seed: int = 0,
) -> dict[str, Any]:
    """Write rollouts.png, flows.png, spectrum.png, results.md (the table with mode commitment and jerk) and
    figures.json (the summaries and spectra) under `out_dir`."""
    torch.manual_seed(seed)
    if isinstance(bench_dirs, (str, Path)):
        bench_dirs = [bench_dirs]
    bench_dirs, out_dir = [Path(b) for b in bench_dirs], Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Results name checkpoints relative to their bench folder (absolute in results of earlier versions).
    rows = [
        {**row, "checkpoint": b / row["checkpoint"]}
        for b in bench_dirs
        for row in _runs(json.loads((b / "results.json").read_text()), task)
    ]
    if not rows:
        raise ValueError(f"No results for task {task!r} in {[str(b) for b in bench_dirs]}.")
    bench_dir = bench_dirs[0]  # its demonstrations give the observations of the flow and spectrum figures
    # Route labels, mode commitment and jerk are recomputed from the stored paths, so that results written
    # by an earlier version of the metrics are scored as today's.
    spec = get_task(task)
    fps = spec.env_config().fps
    for row in rows:
        row.update(multimodal_summary(spec, row["per_episode"], fps))
    (out_dir / "results.md").write_text(markdown_table(rows) + "\n")
    dataset_root = bench_dir / "data" / task
    figure_rollouts(rows, out_dir / "rollouts.png")

    frames = _observation_indices(dataset_root)
    runs, spectra, expert = [], {}, None
    rng = np.random.default_rng(seed)
    for row in rows:
        policy, preprocessor = load_run(row["checkpoint"], row["num_inference_steps"])
        dataset = _policy_dataset(policy, dataset_root)
        total = dataset.meta.total_frames
        indices = sorted(rng.choice(total, size=min(n_chunks, total), replace=False).tolist())
        batch = preprocessor(_collate(dataset, indices))
        noise = torch.randn(batch["action"].shape, generator=torch.Generator().manual_seed(seed))
        chunks = sampling_path(policy, batch, noise)[-1]
        spectra[row["method"]] = chunk_spectrum(chunks)
        if expert is None:
            expert = chunk_spectrum(batch["action"])
        runs.append((row["method"], policy, preprocessor(_collate(dataset, list(frames)))))
    figure_spectrum(spectra, expert, out_dir / "spectrum.png")
    # Flow panels: one observation pair per method (each method's own observation window).
    flow_runs = [(label, policy) for label, policy, _ in runs]
    figure_flows(flow_runs, [b for _, _, b in runs], out_dir / "flows.png", n_samples, seed)
    summary = {
        "task": task,
        "results": [
            {**{k: v for k, v in row.items() if k not in ("per_episode", "train_flags")}, "checkpoint": str(row["checkpoint"])}
            for row in rows
        ],
        "bench": [str(b) for b in bench_dirs],
        "flow_frames": list(frames),
        "n_chunks": n_chunks,
        "expert_spectrum": expert.tolist(),
        "spectra": {k: v.tolist() for k, v in spectra.items()},
        "high_band_ratio": {k: float(v[8:].sum() / expert[8:].sum()) for k, v in spectra.items()},
    }
    (out_dir / "figures.json").write_text(json.dumps(summary, indent=2))
    return summary


def figure_flows(runs: list[tuple[str, Any]], batches: list[dict[str, Any]], path: Path, n_samples: int, seed: int) -> Path:
    """Rows: methods; columns: the two observations of each method's `batches` entry. Each panel: the
    first action of the chunk along the sampler, for `n_samples` noise samples (the same for every model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = ("start (either route)", "on the left route")
    fig, axes = plt.subplots(len(runs), 2, figsize=(6.0, 2.6 * len(runs)), squeeze=False)
    for r, ((label, policy), batch) in enumerate(zip(runs, batches, strict=True)):
        for c in range(2):
            one = {
                k: (v[c : c + 1].expand(n_samples, *v.shape[1:]) if isinstance(v, Tensor) else v)
                for k, v in batch.items()
            }
            shape = (n_samples, policy.config.horizon, policy.config.action_feature.shape[0])
            noise = torch.randn(shape, generator=torch.Generator().manual_seed(seed))
            states = sampling_path(policy, one, noise)
            # onestep_flow's chunk starts at the current step; diffusion's one step earlier.
            first = 0 if policy.config.type != "diffusion" else policy.config.n_obs_steps - 1
            xy = states[:, :, first, :2].numpy()
            ax = axes[r, c]
            for i in range(n_samples):
                ax.plot(xy[:, i, 0], xy[:, i, 1], color="0.75", lw=0.4)
            ax.scatter(xy[0, :, 0], xy[0, :, 1], s=3, color="0.6")
            ax.scatter(xy[-1, :, 0], xy[-1, :, 1], s=6, color="tab:purple")
            ax.set_title(f"{label}: {titles[c]}", fontsize=8)
            ax.set_xlim(-3, 3)
            ax.set_ylim(-3, 3)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bench", nargs="+", required=True, help="output directories of bench success runs")
    parser.add_argument("--out", required=True, help="where to write the pictures")
    parser.add_argument("--task", default="pointmass-bimodal")
    args = parser.parse_args(argv)
    summary = make_figures(args.bench, args.out, task=args.task)
    print(json.dumps(summary["high_band_ratio"], indent=2))


if __name__ == "__main__":
    main()
