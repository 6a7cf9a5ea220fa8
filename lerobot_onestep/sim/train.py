"""Training through LeRobot's real `lerobot-train` CLI, in a subprocess, with its log kept on disk."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from .. import frame_cache, tabular_cache
from .progress import TrainingProgress

# lerobot-train's own default `--seed`, the training seed of every run unless a benchmark asks for others.
DEFAULT_TRAIN_SEED = 1000
# The CPU-sized DiTX (4 layers, 4 heads, 256 wide), as `OneStepFlowConfig.cpu_preset`.
CPU_MODEL_FLAGS = ("--policy.n_layers=4", "--policy.dim_model=256", "--policy.n_heads=4")


def console_script(name: str) -> str:
    """Path of a console script installed next to this interpreter (or on PATH)."""
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if not found:
        raise FileNotFoundError(f"Console script {name!r} not found next to {sys.executable} or on PATH.")
    return found


def lerobot_train_command(
    dataset_root: str | Path,
    output_dir: str | Path,
    policy_flags: Sequence[str],
    *,
    steps: int,
    batch_size: int,
    seed: int = DEFAULT_TRAIN_SEED,
    num_workers: int = 1,
    log_freq: int | None = None,
    save_freq: int | None = None,
    device: str = "cpu",
) -> list[str]:
    """The lerobot-train command line that trains `policy_flags` (which include `--policy.type`) offline,
    on the torch `device` (`--policy.device`; `check_device` says whether this machine has it).

    A checkpoint is saved every `save_freq` steps (default: only at the end, after `steps`)."""
    dataset_root = Path(dataset_root)
    return [
        console_script("lerobot-train"),
        *policy_flags,
        f"--dataset.repo_id=local/{dataset_root.name}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={save_freq or steps}",
        f"--log_freq={log_freq or max(1, min(200, steps // 10))}",
        f"--seed={seed}",
        f"--num_workers={num_workers}",
        f"--policy.device={device}",
        "--wandb.enable=false",
    ]


def check_device(device: str) -> str:
    """`device` if it names a torch device this machine can train on ("cpu", "cuda" or "cuda:N" with CUDA
    available and N below its device count); otherwise a ValueError that says which part is wrong."""
    import torch

    if device == "cpu":
        return device
    match = re.fullmatch(r"cuda(?::(\d+))?", device)
    if match is None:
        raise ValueError(f"device={device!r} is invalid: expected 'cpu', 'cuda' or 'cuda:N'.")
    if not torch.cuda.is_available():
        raise ValueError(f"device={device!r} was asked for, but CUDA is not available on this machine "
                         "(torch.cuda.is_available() is False); use device='cpu'.")
    index = int(match.group(1) or 0)
    if index >= torch.cuda.device_count():
        raise ValueError(f"device={device!r} is invalid: this machine has {torch.cuda.device_count()} CUDA device(s).")
    return device


def lerobot_resume_command(output_dir: str | Path, num_workers: int | None = None) -> list[str]:
    """The lerobot-train command line that continues the run at `output_dir` from its last checkpoint
    (with `num_workers` data loader workers instead of the saved run's, when given: the data order does
    not depend on them)."""
    config = Path(output_dir) / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    workers = [] if num_workers is None else [f"--num_workers={num_workers}"]
    return [console_script("lerobot-train"), f"--config_path={config}", "--resume=true", *workers]


def last_checkpoint_step(output_dir: str | Path) -> int | None:
    """The step of the run's last complete checkpoint (lerobot-train moves `checkpoints/last` to a
    checkpoint once it is fully written), or None when it has none."""
    last = Path(output_dir) / "checkpoints" / "last"
    if not last.is_symlink() and not last.exists():
        return None
    name = last.resolve().name
    return int(name) if name.isdigit() else None


def step_checkpoint(output_dir: str | Path, step: int, total_steps: int) -> Path:
    """The `pretrained_model` directory lerobot-train writes after `step` of a `total_steps` run."""
    from lerobot.common.train_utils import get_step_checkpoint_dir

    return get_step_checkpoint_dir(Path(output_dir), total_steps, step) / "pretrained_model"


def train_policy(
    dataset_root: str | Path,
    output_dir: str | Path,
    policy_flags: Sequence[str],
    *,
    steps: int,
    batch_size: int,
    seed: int = DEFAULT_TRAIN_SEED,
    num_workers: int | None = None,
    echo: bool = True,
    log_freq: int | None = None,
    save_freq: int | None = None,
    stop_at: int | None = None,
    resume: bool = False,
    device: str = "cpu",
) -> Path:
    """Run lerobot-train and return the `pretrained_model` directory of its checkpoint at `stop_at`.

    `output_dir` must not exist (lerobot-train refuses to overwrite a run) unless `resume` is set; the
    full log goes to `<output_dir>.log`; with `echo` its path is printed and a live progress bar
    (`TrainingProgress`: steps, rate, ETA, loss) follows LeRobot's "step:" lines, logged every
    `log_freq` steps (default: a tenth of the run, at most 200). The run is scheduled for `steps` steps (its learning-rate schedule and DTFC curriculum
    follow `steps`) and saves a checkpoint every `save_freq` steps. With `stop_at` (a multiple of
    `save_freq`, at most `steps`; default `steps`) lerobot-train is stopped as soon as the checkpoint
    of that step is complete: a learning curve evaluates it, then calls again with `resume` to go on.
    With `resume`, a run at `output_dir` continues from its last checkpoint (`lerobot-train
    --resume=true`), and a run that already has the checkpoint of `stop_at` is not trained at all.
    `device` is the torch device a new run trains on (`--policy.device`, default "cpu"); a resumed run
    continues on the device its saved config names.

    `num_workers` defaults to 0 for a dataset without cameras, whose items the tabular cache serves in
    the training process (`lerobot_onestep.tabular_cache`: 0.14 ms an item instead of LeRobot's 5 ms,
    so a worker process would only add a copy), and for a camera dataset whose decoded frames the frame
    cache holds (`lerobot_onestep.frame_cache`, docs/so101.md), and to 1 otherwise. Unless OMP_NUM_THREADS is set, torch
    gets the cores the data loader workers leave free: on 2 cores with a worker, one compute thread.
    Loading a batch of 64 LeRobotDataset items through LeRobot takes about as long as a CPU-sized
    training step, and two compute threads on cores shared with a worker (or anything else) slow each
    step down several times.
    """
    output_dir = Path(output_dir)
    if num_workers is None:
        cached = (os.environ.get(tabular_cache.ENV_VAR, "1") == "1" and tabular_cache.is_tabular(dataset_root)) or (
            os.environ.get(frame_cache.ENV_VAR, "1") == "1" and frame_cache.is_cached(dataset_root)
        )
        num_workers = 0 if cached else 1
    stop_at = steps if stop_at is None else stop_at
    if not 1 <= stop_at <= steps:
        raise ValueError(f"stop_at={stop_at} is invalid: expected a step in [1, steps={steps}].")
    if stop_at != steps and stop_at % (save_freq or steps) != 0:
        raise ValueError(f"stop_at={stop_at} is not a checkpoint step of save_freq={save_freq or steps}.")
    checkpoint = step_checkpoint(output_dir, stop_at, steps)
    log_path = output_dir.with_name(output_dir.name + ".log")
    done = last_checkpoint_step(output_dir) if resume else None
    if done is not None and done >= stop_at and (checkpoint / "config.json").exists():
        return checkpoint
    if done is not None:
        command = lerobot_resume_command(output_dir, num_workers)
    elif output_dir.exists():
        raise FileExistsError(f"Training output_dir {output_dir} already exists; lerobot-train would refuse it.")
    else:
        command = lerobot_train_command(
            dataset_root, output_dir, policy_flags, steps=steps, batch_size=batch_size, seed=seed,
            num_workers=num_workers, save_freq=save_freq, log_freq=log_freq, device=device,
        )
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "TOKENIZERS_PARALLELISM": "false",
        "PYTHONUNBUFFERED": "1",  # stream LeRobot's log lines as they are written
    }
    # State-only items from in-memory tensors instead of one `datasets` query per key (same items).
    env.setdefault(tabular_cache.ENV_VAR, "1")
    # Camera items from decoded frames held in memory instead of a PNG or video decode per step (same items).
    env.setdefault(frame_cache.ENV_VAR, "1")
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 2) - num_workers)))
    # A resumed run appends to the log, whose first line stays the command that started the run.
    with open(log_path, "a" if done is not None else "w") as log:
        log.write((f"# resumed from step {done}: " if done is not None else "") + " ".join(command) + "\n")
        log.flush()
        if echo:
            print(f"  lerobot-train's full output: {log_path}", flush=True)
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        assert process.stdout is not None
        stopped = threading.Event()
        if stop_at < steps:
            def stop_when_saved() -> None:
                while process.poll() is None:
                    step = last_checkpoint_step(output_dir)
                    if step is not None and step >= stop_at:
                        stopped.set()
                        process.terminate()
                        return
                    stopped.wait(0.2)

            threading.Thread(target=stop_when_saved, daemon=True).start()
        logged_every = next((int(arg.split("=", 1)[1]) for arg in command if arg.startswith("--log_freq=")), None)
        progress = TrainingProgress(stop_at, logged_every, initial_step=done or 0) if echo else None
        for line in process.stdout:
            log.write(line)
            if progress is not None:
                progress.feed(line)
        returncode = process.wait()
        if progress is not None:
            progress.close()
        if stopped.is_set():
            log.write(f"# stopped after the checkpoint of step {stop_at}\n")
    if returncode != 0 and not stopped.is_set():
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-40:])
        raise RuntimeError(f"lerobot-train exited with status {returncode}; log {log_path} ends with:\n{tail}")
    if not (checkpoint / "config.json").exists():
        raise RuntimeError(f"lerobot-train finished but wrote no checkpoint at {checkpoint}; see {log_path}.")
    return checkpoint
