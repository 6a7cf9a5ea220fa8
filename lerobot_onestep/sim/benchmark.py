"""The pipelines behind `lerobot-onestep`: the reach-v3 demo and the success-rate comparison of methods.

Both run the same three stages: scripted-expert demonstrations (`generate_demos`), training
with the real `lerobot-train` CLI (`train_policy`), and closed-loop evaluation on seeds disjoint from the
demonstrations (`evaluate_policy`).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from .configs import has_cameras
from .demos import generate_demos, read_demo_info
from .evaluate import DEFAULT_EVAL_SEED_START, evaluate_policy
from .methods import observation_flags, resolve_method, short_run_flags
from .report import markdown_table, write_report
from .train import (
    DEFAULT_TRAIN_SEED,
    check_device,
    last_checkpoint_step,
    lerobot_train_command,
    step_checkpoint,
    train_policy,
)


def prepare_demos(
    task: str, root: Path, n_episodes: int, obs_type: str = "state", image_size: int = 96, num_points: int = 512
) -> Path:
    """Demonstrations of `task` at `root`, reusing the ones already there if they match."""
    try:
        info = read_demo_info(root)
        same_images = not has_cameras(obs_type) or info["image_size"] == image_size
        # Clouds recorded before the point count was written to the demo record had 512 points.
        same_points = obs_type != "pointcloud_state" or info.get("num_points", 512) == num_points
        same_obs = info["obs_type"] == obs_type and same_images and same_points
        if info["task"] == task and len(info["seeds"]) == n_episodes and same_obs:
            print(f"Reusing {n_episodes} {task} demonstrations in {root}")
            return root
    except (FileNotFoundError, KeyError, ValueError):
        pass
    points = num_points if obs_type == "pointcloud_state" else None
    return generate_demos(
        task, n_episodes, root, obs_type=obs_type, image_size=image_size, num_points=points, overwrite=True
    )


def _same_run(
    run_dir: Path, data_root: Path, flags: Sequence[str], steps: int, batch_size: int, save_freq: int,
    seed: int = DEFAULT_TRAIN_SEED,
    device: str = "cpu",
) -> bool:
    """Whether the lerobot-train run at `run_dir` (finished or not) was started with exactly the command
    line `train_policy` would use now (the first line of its log), the number of data loader workers
    aside: it does not change what is trained (`train_policy` picks it from the dataset). The device is
    part of the command: a run started on another device is not continued here."""
    log = run_dir.with_name(run_dir.name + ".log")
    if not run_dir.exists() or not log.exists():
        return False
    command = lerobot_train_command(
        data_root, run_dir, flags, steps=steps, batch_size=batch_size, save_freq=save_freq, seed=seed, device=device
    )

    # The log holds the command joined by spaces, and some flags contain spaces themselves (a
    # normalization_mapping), so the workers flag is removed from the joined line, not from a token list.
    def training(line: str) -> str:
        return re.sub(r" --num_workers=\S+", "", line)

    return training(log.read_text().splitlines()[0]) == training(" ".join(command))


def _replace_run(run_dir: Path, keep: bool) -> None:
    """Make room at `run_dir` for a run trained from step 0: with `keep` (a resumed benchmark, where a run
    found there was started with another command line) the previous run is moved aside and the new place
    printed, otherwise it is deleted."""
    kept = _fresh_dir(run_dir, keep=keep)
    if keep and kept is not None:
        print(
            f"{run_dir} was started with another lerobot-train command line, so it is trained anew; the "
            f"previous run is kept at {kept} (and its .log).",
            flush=True,
        )


def _fresh_dir(path: Path, keep: bool = False) -> Path | None:
    """Make room at `path` for a new lerobot-train run (which refuses an existing output_dir).

    By default a previous run there and its log are deleted, and `path` is returned. With `keep`, they
    are moved aside to `<path>.<YYYYmmdd-HHMMSS>` (and `.log`), and that new location is returned (None
    when there was nothing to move).
    """
    log = path.with_name(path.name + ".log")
    if not keep:
        if path.exists():
            shutil.rmtree(path)
        log.unlink(missing_ok=True)
        return path
    if not path.exists() and not log.exists():
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime((path if path.exists() else log).stat().st_mtime))
    kept = path.with_name(f"{path.name}.{stamp}")
    n = 1
    while kept.exists() or kept.with_name(kept.name + ".log").exists():
        n += 1
        kept = path.with_name(f"{path.name}.{stamp}-{n}")
    if path.exists():
        path.rename(kept)
    if log.exists():
        log.rename(kept.with_name(kept.name + ".log"))
    return kept


def relative_to(path: str | Path, out: str | Path) -> str:
    """`path` relative to the run's `out` folder when it lies inside it (results JSON name no machine's
    absolute paths), else unchanged."""
    try:
        return str(Path(path).absolute().relative_to(Path(out).absolute()))
    except ValueError:
        return str(path)


def relative_flag(flag: str, out: str | Path) -> str:
    """A lerobot-train flag with a path value (`--policy.teacher_path=...`) given relative to `out`."""
    key, eq, value = flag.partition("=")
    return f"{key}={relative_to(value, out)}" if eq and key == "--policy.teacher_path" else flag


def run_demo(
    out: str | Path,
    *,
    steps: int,
    episodes_train: int,
    episodes_eval: int,
    batch_size: int = 32,
    episode_length: int = 200,
    nfe: Sequence[int] = (1, 10),
    task: str = "reach-v3",
    policy_args: Sequence[str] = (),
    seed_start: int = DEFAULT_EVAL_SEED_START,
    eval_threads: int = 1,
    retrain: bool = False,
) -> dict[str, Any]:
    """Demonstrations -> lerobot-train onestep_flow at the benchmark's bench size -> evaluation at each NFE -> report.

    Writes `out`/data/<task> (the LeRobotDataset), `out`/train/onestep_flow (the lerobot-train run and
    its .log), and `out`/results.json, results.md, success.png. Returns the results dict. Evaluation
    runs on `eval_threads` torch threads: a batch-1 chunk gains nothing from more, and two threads on
    two busy cores slow it down many times.

    A rerun never deletes a training run. It reuses the demonstrations and the finished training run
    when they match (same task and episodes; the same lerobot-train command on demos no newer than the
    checkpoint) unless `retrain`; otherwise the previous run is moved aside to
    `out`/train/onestep_flow.<timestamp> (see `_fresh_dir`). The report files are rewritten.
    """
    out = Path(out)
    torch.set_num_threads(eval_threads)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    data_root = prepare_demos(task, out / "data" / task, episodes_train)
    timings["demos_s"] = time.perf_counter() - start

    method = resolve_method("onestep_flow")
    flags = (*method.train_flags, *short_run_flags(method, steps), *policy_args)
    t = time.perf_counter()
    from .demos import DEMO_INFO_FILE

    # Reuse a run that finished with this very command on these demonstrations (not regenerated since).
    run_dir = out / "train" / "onestep_flow"
    checkpoint = run_dir / "checkpoints" / "last" / "pretrained_model"
    log = run_dir.with_name(run_dir.name + ".log")
    log_freq = max(1, steps // 100)  # a progress-bar update every 1% of the run
    command = " ".join(
        lerobot_train_command(data_root, run_dir, flags, steps=steps, batch_size=batch_size, log_freq=log_freq)
    )
    reuse = (
        not retrain
        and (checkpoint / "config.json").exists()
        and log.exists()
        and log.read_text().splitlines()[:1] == [command]
        and (data_root / DEMO_INFO_FILE).stat().st_mtime <= (checkpoint / "config.json").stat().st_mtime
    )
    if reuse:
        print(f"Reusing the finished training run {run_dir} (same demos and lerobot-train command; "
              "--retrain trains anew and keeps it).", flush=True)
    else:
        kept = _fresh_dir(run_dir, keep=True)
        if kept is not None:
            print(f"Kept the previous training run: moved it to {kept} (and its .log).", flush=True)
        print(f"Training onestep_flow with lerobot-train for {steps} steps (batch {batch_size}) ...", flush=True)
        checkpoint = train_policy(data_root, run_dir, flags, steps=steps, batch_size=batch_size, log_freq=log_freq)
    timings["train_s"] = time.perf_counter() - t

    rows = []
    for n in nfe:
        last_seed = seed_start + episodes_eval - 1
        print(f"Evaluating at {n} NFE on {episodes_eval} episodes (seeds {seed_start}..{last_seed}) ...", flush=True)
        t = time.perf_counter()
        result = evaluate_policy(
            checkpoint, task, episodes_eval, seed_start, num_inference_steps=n, episode_length=episode_length
        )
        timings[f"eval_{n}nfe_s"] = time.perf_counter() - t
        rows.append({"method": f"onestep_flow@{n}", **result, "checkpoint": relative_to(checkpoint, out)})
    timings["total_s"] = time.perf_counter() - start

    print("\n" + markdown_table(rows) + "\n")
    meta = {
        "task": task,
        "steps": steps,
        "batch_size": batch_size,
        "episodes_train": episodes_train,
        "demo_seeds": read_demo_info(data_root)["seeds"],
        "episode_length": episode_length,
        "train_flags": list(flags),
        "checkpoint": relative_to(checkpoint, out),
        "timings": timings,
    }
    title = f"onestep_flow on {task} ({steps} steps, {episodes_train} demos)"
    paths = write_report(rows, out, meta, title=title, latency=True)
    print(f"Wrote {paths['json']}, {paths['markdown']} and {paths['plot']} ({timings['total_s'] / 60:.1f} min in all).")
    return {**meta, "results": rows}


def run_success_benchmark(
    tasks: Sequence[str],
    methods: Sequence[str],
    out: str | Path,
    *,
    steps: int,
    episodes: int,
    demos: int,
    batch_size: int = 32,
    episode_length: int | None = None,
    seed_start: int = DEFAULT_EVAL_SEED_START,
    eval_threads: int = 1,
    size: str = "bench",
    obs_type: str = "state",
    image_size: int = 84,
    num_points: int = 512,
    extra_flags: Sequence[str] = (),
    resume: bool = False,
    eval_batch_size: int = 10,
    eval_at: Sequence[int] | None = None,
    final_only: Sequence[str] = (),
    seeds: Sequence[int] = (DEFAULT_TRAIN_SEED,),
    device: str = "cpu",
) -> list[dict[str, Any]]:
    """Train every method on the same demonstrations and steps, evaluate each on the same seeds.

    Per task: `out`/data/<task>, then one lerobot-train run per distinct `Method.run` under
    `out`/train/<task>/<run>. The report (results.json, results.md, success.png in `out`) is rewritten
    after every evaluation so that an interrupted benchmark keeps what it measured. Evaluation runs on
    `eval_threads` torch threads, as in `run_demo`. `size` is the model size of every method
    (`methods.SIZES`); `obs_type="pixels_state"` adds a camera of `image_size` pixels to the demos and
    the policies (the image track), "pointcloud_state" a cloud of `num_points` points (Meta-World only;
    the policies get `--policy.point_cloud_num_points` to match);
    `extra_flags` go to every lerobot-train run; `episode_length` is each task's horizon unless given.

    `eval_at` makes learning curves: each run is trained once for `steps` steps (its schedule is that
    of a `steps`-step run), saving a checkpoint every gcd(`eval_at`) steps, and every method is
    evaluated at each step of `eval_at` (each at most `steps`); lerobot-train is paused while a
    checkpoint is evaluated and then resumed, and every run reaches a step before any goes on to the
    next. Every row records its `step`. Default: `steps` only. The methods named in `final_only` (a
    costly sampler such as diffusion_win_ddpm100 beside its run's cheap one) are evaluated at the last
    step of `eval_at` only.

    With `resume`, the evaluations already in `out`/results.json are kept and not rerun, and a run whose
    lerobot-train was started with the same command line continues from its last checkpoint (or is
    not trained at all when it has the checkpoint an evaluation needs); a run there that was started with
    another command line (other flags, steps, batch size, or `eval_at` and so the checkpoint interval) is
    trained anew, and the previous one is moved aside to `<run>.<timestamp>` (see `_fresh_dir`), never
    deleted. Without `resume` every run starts afresh in its place. `seeds` are lerobot-train's training
    seeds (its `--seed`: initial weights, data order and training noise): every method is trained once per
    seed on the same demonstrations and evaluated on the same episodes; each row records its `seed`, and
    the run of a seed other than DEFAULT_TRAIN_SEED lives in `<run>-seed<S>` (the default seed's keeps the
    plain name, so results written before seeds existed resume). `eval_batch_size` episodes
    run side by side (a vector env, one batched policy call per step): the rates are those of batch 1,
    the chunk latencies are of a batch (the latency benchmark measures batch 1). `device` ("cpu", "cuda" or
    "cuda:N") is where every run trains and every evaluation runs its policy (the simulators stay on the
    CPU); it is checked before any demonstration is made, and a run started on another device is trained
    anew (`_same_run`).
    """
    out = Path(out)
    device = check_device(device)
    torch.set_num_threads(eval_threads)
    resolved = [resolve_method(m, size) for m in methods]
    eval_steps = sorted(set(eval_at)) if eval_at else [steps]
    if eval_steps[0] < 1 or eval_steps[-1] > steps:
        raise ValueError(f"eval_at={list(eval_at or [])} is invalid: expected steps in [1, steps={steps}].")
    save_freq = math.gcd(*eval_steps)
    seeds = list(dict.fromkeys(seeds))
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"seeds={list(seeds)} is invalid: expected one or more integers >= 0.")
    unknown = sorted(set(final_only) - {m.name for m in resolved})
    if unknown:
        raise ValueError(f"final_only names {unknown}, which are not among the methods {[m.name for m in resolved]}.")
    rows: list[dict[str, Any]] = []
    if resume and (out / "results.json").exists():
        rows = json.loads((out / "results.json").read_text())["results"]
        print(f"Resuming: keeping {len(rows)} evaluations from {out / 'results.json'}")
    meta = {
        "tasks": list(tasks),
        "methods": [m.name for m in resolved],
        "steps": steps,
        "eval_at": eval_steps,
        "final_only": list(final_only),
        "size": size,
        "obs_type": obs_type,
        "image_size": image_size if obs_type != "state" else None,
        "num_points": num_points if obs_type == "pointcloud_state" else None,
        "extra_flags": list(extra_flags),
        "batch_size": batch_size,
        "demos": demos,
        "episodes": episodes,
        "episode_length": episode_length,
        "seed_start": seed_start,
        "eval_batch_size": eval_batch_size,
        "seeds": seeds,
        "device": device,
        "train_s": {},
    }
    for task in tasks:
        data_root = prepare_demos(task, out / "data" / task, demos, obs_type, image_size, num_points)
        runs = {}
        # A two-stage method's teacher run is trained (to the last step) even when none of its methods is
        # evaluated; teachers come first so that their checkpoints exist before their students start.
        teachers = {m.teacher: resolve_method(m.teacher, size) for m in resolved if m.teacher is not None}
        by_run = {t.run: [t] for t in teachers.values()}
        by_run.update({run: [m for m in resolved if m.run == run] for run in dict.fromkeys(m.run for m in resolved)})
        for seed in seeds:
            for run, run_methods in by_run.items():
                run_dir = out / "train" / task / (run if seed == DEFAULT_TRAIN_SEED else f"{run}-seed{seed}")
                teacher_run = teachers[run_methods[0].teacher].run if run_methods[0].teacher else None
                teacher_flags = ()
                if teacher_run is not None:
                    teacher_dir = runs[(teacher_run, seed)]["dir"]
                    teacher_flags = (f"--policy.teacher_path={step_checkpoint(teacher_dir, steps, steps)}",)
                flags = (
                    *run_methods[0].train_flags,
                    *short_run_flags(run_methods[0], steps),
                    *observation_flags(run_methods[0], obs_type, num_points),
                    *teacher_flags,
                    *extra_flags,
                )
                # A run stopped before its first checkpoint has nothing to continue from: it starts afresh.
                continuing = (
                    resume
                    and _same_run(run_dir, data_root, flags, steps, batch_size, save_freq, seed, device)
                    and last_checkpoint_step(run_dir) is not None
                )
                runs[(run, seed)] = {
                    "methods": [m for m in run_methods if m in resolved], "flags": flags, "dir": run_dir,
                    "continuing": continuing, "seed": seed, "teacher": teacher_run,
                }
        # Budget-major: every run (of every seed) reaches a step of the curve before any run goes on to the
        # next one, so that each budget's comparison is complete as early as possible.
        for step in eval_steps:
            for (run, seed), spec in runs.items():
                # Rows written before learning curves (or seeds) existed were evaluated at the run's last
                # step (with the default seed).
                done = {(r["task"], r["method"], r.get("step", steps), r.get("seed", DEFAULT_TRAIN_SEED)) for r in rows}
                pending = [
                    m for m in spec["methods"]
                    if (task, m.name, step, seed) not in done
                    and (m.name not in final_only or step == eval_steps[-1])
                ]
                if not pending:
                    continue
                names = ", ".join(m.name for m in pending)
                teacher = runs[(spec["teacher"], seed)] if spec["teacher"] is not None else None
                if teacher is not None and (last_checkpoint_step(teacher["dir"]) or 0) < steps:
                    if not teacher["continuing"]:
                        _replace_run(teacher["dir"], keep=resume)
                    print(f"[{task}] training the teacher {teacher['dir'].name} to step {steps} ...", flush=True)
                    train_policy(
                        data_root, teacher["dir"], teacher["flags"], steps=steps, batch_size=batch_size,
                        save_freq=save_freq, stop_at=steps, resume=teacher["continuing"], seed=seed, device=device,
                    )
                    teacher["continuing"] = True
                if not spec["continuing"]:
                    _replace_run(spec["dir"], keep=resume)
                print(f"[{task}] training {spec['dir'].name} ({names}) to step {step} of {steps} ...", flush=True)
                from_step = (last_checkpoint_step(spec["dir"]) or 0) if spec["continuing"] else 0
                t = time.perf_counter()
                checkpoint = train_policy(
                    data_root, spec["dir"], spec["flags"], steps=steps, batch_size=batch_size,
                    save_freq=save_freq, stop_at=step, resume=spec["continuing"], seed=seed, device=device,
                )
                key = f"{task}/{spec['dir'].name}"
                segment_s = time.perf_counter() - t
                meta["train_s"][key] = meta["train_s"].get(key, 0.0) + segment_s
                # The training speed of the segment that led to this step (lerobot-train's start-up included).
                speed = {"train_steps": step - from_step, "train_segment_s": round(segment_s, 1)}
                speed["train_steps_per_s"] = round(speed["train_steps"] / segment_s, 3) if step > from_step else None
                print(
                    f"[{task}] {spec['dir'].name}: steps {from_step}-{step} trained in {segment_s:.0f} s"
                    + (f" ({speed['train_steps_per_s']:.2f} steps/s)" if speed["train_steps_per_s"] else ""),
                    flush=True,
                )
                spec["continuing"] = True
                for method in pending:
                    result = evaluate_policy(
                        checkpoint,
                        task,
                        episodes,
                        seed_start,
                        num_inference_steps=method.num_inference_steps,
                        episode_length=episode_length,
                        batch_size=eval_batch_size,
                        config_overrides=dict(method.eval_config),
                        device=device,
                    )
                    rows.append({
                        "method": method.name, "step": step, "seed": seed,
                        "train_flags": [relative_flag(flag, out) for flag in spec["flags"]], **speed,
                        **result, "checkpoint": relative_to(checkpoint, out),
                    })
                    write_report(rows, out, meta, title=f"Success rates ({steps} steps, {demos} demos)")
                    print(markdown_table(rows[-1:]).splitlines()[-1], flush=True)
    print("\n" + markdown_table(rows) + "\n")
    return rows
