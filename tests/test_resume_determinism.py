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
    "--policy.scheduler_decay_steps=1",
    "--wandb.enable=false",
    "--seed=3",
]


def losses_in(log: str) -> dict[int, str]:
    return {int(m.group(1)): m.group(2) for m in re.finditer(r"step:(\d+) .*?loss:([0-9.]+)", log)}


# With teacher_freeze_step=2 the run resumes exactly at the freeze: the copy of the EMA into the student and
# the frozen EMA must come out as in the uninterrupted run.
@pytest.mark.parametrize("extra", [[], ["--policy.teacher_freeze_step=2"]], ids=["one-stage", "freeze-at-resume"])
def test_resumed_run_equals_uninterrupted_run(image_dataset, tmp_path, extra):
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
    if extra:  # frozen from step 2 on: the EMA saved at step 4 is the one saved at step 2
        frozen = load_file(tmp_path / "half" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors")
        ema = [k for k in a if k.startswith("ema_model.")]
        assert ema and all(torch.equal(a[k], frozen[k]) for k in ema)
        assert any(not torch.equal(a[k], frozen[k]) for k in a if k.startswith("model."))
