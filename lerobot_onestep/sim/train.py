"""Training through LeRobot's real `lerobot-train` CLI, in a subprocess, with its log kept on disk."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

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
    seed: int = 1000,
    num_workers: int = 1,
    log_freq: int | None = None,
) -> list[str]:
    """The lerobot-train command line that trains `policy_flags` (which include `--policy.type`) offline."""
    dataset_root = Path(dataset_root)
    return [
        console_script("lerobot-train"),
        *policy_flags,
        f"--dataset.repo_id=local/{dataset_root.name}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={log_freq or max(1, min(200, steps // 10))}",
        f"--seed={seed}",
        f"--num_workers={num_workers}",
        "--policy.device=cpu",
        "--wandb.enable=false",
    ]


def train_policy(
    dataset_root: str | Path,
    output_dir: str | Path,
    policy_flags: Sequence[str],
    *,
    steps: int,
    batch_size: int,
    seed: int = 1000,
    num_workers: int = 1,
    echo: bool = True,
) -> Path:
    """Run lerobot-train to completion and return the final checkpoint's `pretrained_model` directory.

    `output_dir` must not exist (lerobot-train refuses to overwrite a run); the full log goes to
    `<output_dir>.log`, and LeRobot's periodic "step:" lines are echoed when `echo` is set.

    Unless OMP_NUM_THREADS is set, torch gets the cores the data loader workers leave free: on 2 cores,
    one compute thread and one worker. Loading a batch of 64 LeRobotDataset items takes about as long as
    a CPU-sized training step, and two compute threads on cores shared with a worker (or anything else)
    slow each step down several times.
    """
    output_dir = Path(output_dir)
    if output_dir.exists():
        raise FileExistsError(f"Training output_dir {output_dir} already exists; lerobot-train would refuse it.")
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    log_path = output_dir.with_name(output_dir.name + ".log")
    command = lerobot_train_command(
        dataset_root, output_dir, policy_flags, steps=steps, batch_size=batch_size, seed=seed, num_workers=num_workers
    )
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "TOKENIZERS_PARALLELISM": "false",
        "PYTHONUNBUFFERED": "1",  # stream LeRobot's log lines as they are written
    }
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 2) - num_workers)))
    with open(log_path, "w") as log:
        log.write(" ".join(command) + "\n")
        log.flush()
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        assert process.stdout is not None
        for line in process.stdout:
            log.write(line)
            if echo and " step:" in line:
                print("  step:" + line.split(" step:", 1)[1].strip()[:160], flush=True)
        returncode = process.wait()
    if returncode != 0:
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-40:])
        raise RuntimeError(f"lerobot-train exited with status {returncode}; log {log_path} ends with:\n{tail}")
    checkpoint = output_dir / "checkpoints" / "last" / "pretrained_model"
    if not (checkpoint / "config.json").exists():
        raise RuntimeError(f"lerobot-train finished but wrote no checkpoint at {checkpoint}; see {log_path}.")
    return checkpoint
