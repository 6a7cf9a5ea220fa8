"""Two-process training through `accelerate launch` on the CPU (gloo)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot.policies.factory import get_policy_class
from lerobot.utils.import_utils import register_third_party_plugins

from conftest import ACTION_DIM, lerobot_cli, run_cli

pytestmark = pytest.mark.slow
register_third_party_plugins()


def test_two_processes_train_identical_replicas(image_dataset, tmp_path, monkeypatch):
    probe = tmp_path / "probe"
    probe.mkdir()
    monkeypatch.setenv("ONESTEP_PROBE_DIR", str(probe))
    out = tmp_path / "run"
    # `--multi_gpu` selects accelerate's torch.distributed launcher; without CUDA each process
    # runs on the CPU and the processes talk over gloo. (`--cpu` alone would start one process.)
    args = [
        lerobot_cli("accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1",
        "--mixed_precision=no", "--dynamo_backend=no",
        str(Path(__file__).with_name("accelerate_probe.py")),
        "--policy.type=onestep_flow", "--dataset.repo_id=local/onestep_test", f"--dataset.root={image_dataset}",
        f"--output_dir={out}", "--steps=3", "--save_freq=3", "--batch_size=4", "--num_workers=0",
        "--log_freq=1", "--policy.device=cpu", "--policy.n_layers=2", "--policy.n_heads=2",
        "--policy.dim_model=32", "--wandb.enable=false",
    ]
    env_path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    monkeypatch.setenv("PATH", env_path)
    proc = run_cli(args, cwd=tmp_path)
    assert "Effective batch size: 4 x 2 = 8" in proc.stdout + proc.stderr

    rank0, rank1 = torch.load(probe / "rank0.pt"), torch.load(probe / "rank1.pt")
    assert int(rank0["optimizer_step"]) == int(rank1["optimizer_step"]) == 3
    for key in rank0:  # student and EMA teacher alike
        assert torch.equal(rank0[key], rank1[key]), key
    # the EMA teacher moved away from the student's initial copy on the unwrapped model
    assert not torch.equal(rank0["ema_model.ditx.head.weight"], torch.zeros_like(rank0["ema_model.ditx.head.weight"]))

    # only the main process wrote checkpoints
    assert set((probe / "saves.txt").read_text().split()) == {"0"}
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    saved = load_file(ckpt / "model.safetensors")
    for key in rank0:
        assert torch.equal(saved[key], rank0[key]), key

    # the checkpoint loads and acts like a single-process one
    policy = get_policy_class("onestep_flow").from_pretrained(ckpt)
    frame = {"observation.state": torch.zeros(1, 4), "observation.images.top": torch.zeros(1, 3, 32, 32)}
    assert policy.select_action(frame).shape == (1, ACTION_DIM)
