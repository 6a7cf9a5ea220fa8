"""Resume and determinism through lerobot-train: 2N steps == N steps resumed for N more."""

from __future__ import annotations

import re

import pytest
import torch
from safetensors.torch import load_file

from conftest import lerobot_cli, run_cli

pytestmark = pytest.mark.slow

# No warm-up, and the default "wsd" schedule has no decay step in runs this short (a tenth of 2 or 4
# steps rounds to 0), so the 2-step and the 4-step run share one constant learning rate; resuming
# rebuilds the plugin's registered scheduler from the saved train_config.json.
COMMON = [
    "--policy.type=onestep_flow",
    "--dataset.repo_id=local/onestep_test",
    "--batch_size=8",
    "--num_workers=0",
    "--log_freq=1",
    "--policy.device=cpu",
    "--policy.n_layers=2",
    "--policy.n_heads=2",
    "--policy.dim_model=32",
    "--policy.freq_warmup_steps=3",
    "--policy.scheduler_warmup_steps=0",
    "--wandb.enable=false",
    "--seed=3",
]


def losses_in(log: str) -> dict[int, str]:
    return {int(m.group(1)): m.group(2) for m in re.finditer(r"step:(\d+) .*?loss:([0-9.]+)", log)}


@pytest.mark.parametrize("extra", [[], ["--policy.crop_shape=[24,24]"]], ids=["one-stage", "random-crops"])
def test_resumed_run_equals_uninterrupted_run(image_dataset, tmp_path, extra):
    # With crop_shape the training step's random crops come from the step's seeded generator too, so a resumed
    # run crops as the uninterrupted one does.
    train = lerobot_cli("lerobot-train")
    data = f"--dataset.root={image_dataset}"
    common = [*COMMON, *extra]
    full = run_cli([train, *common, data, f"--output_dir={tmp_path / 'full'}", "--steps=4", "--save_freq=4"], tmp_path)
    half = run_cli([train, *common, data, f"--output_dir={tmp_path / 'half'}", "--steps=2", "--save_freq=2"], tmp_path)
    config = tmp_path / "half" / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    rest = run_cli([train, f"--config_path={config}", "--resume=true", "--steps=4", "--save_freq=2"], tmp_path)

    full_losses = losses_in(full.stdout + full.stderr)
    resumed_losses = {**losses_in(half.stdout + half.stderr), **losses_in(rest.stdout + rest.stderr)}
    assert sorted(full_losses) == [1, 2, 3, 4]
    # Determinism: the same seed gives the same loss sequence (steps 1-2 of both runs) ...
    # ... and resuming continues the EMA teacher, curriculum and noise stream exactly (steps 3-4).
    assert resumed_losses == full_losses

    a = load_file(tmp_path / "full" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    b = load_file(tmp_path / "half" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert set(a) == set(b)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)
    assert int(b["optimizer_step"]) == 4
