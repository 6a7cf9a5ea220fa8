"""What a user sees for an invalid `--policy.*` flag of lerobot-train and for a NaN in the training data."""


import json
import os
import subprocess
import sys

import pytest
import torch

from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.errors import OneStepFlowConfigError
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import TINY_MODEL, lerobot_cli, make_batch, write_dataset

register_third_party_plugins()

DRACCUS_GENERIC = "Couldn't instantiate class"

# One invalid value for every field OneStepFlowConfig checks, as a user types it.
INVALID_FLAGS = [
    ("n_obs_steps", "0"), ("horizon", "-4"), ("n_action_steps", "17"), ("vision_backbone", "vit_b_16"),
    ("pretrained_backbone_weights", "imagenet"), ("crop_shape", "[0,10]"),
    ("point_cloud_num_points", "0"), ("point_cloud_hidden_dims", "[]"), ("point_cloud_center", "[0.0,.inf,0.0]"),
    ("point_cloud_scale", "0"), ("dim_model", "0"), ("n_layers", "0"), ("n_heads", "3"), ("mlp_ratio", "0"),
    ("dropout", "1.0"), ("timestep_embed_dim", "127"), ("num_inference_steps", "0"), ("noise_scale", "-1"),
    ("on_nonfinite_action", "ignore"), ("ema_decay", "1.0"), ("objective", "shortcut"),
    ("flow_batch_ratio", "1.0"), ("dt_min", "0"), ("anchor_ratio", "0"), ("recursive_steps", "0"),
    ("residual_clamp", "-1"), ("freq_weight", "-1"), ("freq_warmup_steps", "-1"), ("focal_alpha", "-1"),
    ("mask_sigma", "0"), ("cfm_margin", "-0.4"), ("cfm_weight", "-1"), ("optimizer_lr", "0"),
    ("optimizer_weight_decay", "-1"), ("scheduler_warmup_steps", "-1"),
]


def parse_train_flags(flags: list[str], monkeypatch, capsys) -> tuple[int, str]:
    """Parse `lerobot-train <flags>` with LeRobot's own parser (`parser.wrap`, as lerobot-train does)."""

    @parser.wrap()
    def train(cfg: TrainPipelineConfig):
        return cfg

    monkeypatch.setattr(sys, "argv", ["lerobot-train", "--dataset.repo_id=local/x", *flags])
    with pytest.raises(SystemExit) as exit_info:
        train()
    return exit_info.value.code, capsys.readouterr().err


@pytest.mark.parametrize("field, value", INVALID_FLAGS)
def test_every_invalid_policy_flag_ends_in_the_plugins_message(field, value, monkeypatch, capsys):
    flags = ["--policy.type=onestep_flow", "--policy.dim_model=32", f"--policy.{field}={value}"]
    if field == "dim_model":
        flags = ["--policy.type=onestep_flow", f"--policy.{field}={value}"]
    code, err = parse_train_flags(flags, monkeypatch, capsys)
    last = err.strip().splitlines()[-1].strip()
    assert code == 1
    assert DRACCUS_GENERIC not in err
    assert last.startswith(f"PreTrainedConfig: OneStepFlowConfig.{field}="), err
    assert "is invalid: expected" in last


def test_python_construction_raises_the_same_error():
    with pytest.raises(OneStepFlowConfigError, match=r"OneStepFlowConfig.n_heads=3 is invalid: expected a positive "
                       r"integer dividing dim_model=32\."):
        OneStepFlowConfig(dim_model=32, n_heads=3)


@pytest.mark.slow
@pytest.mark.parametrize(
    "flag, message",
    [
        ("--policy.n_heads=3", "OneStepFlowConfig.n_heads=3 is invalid: expected a positive integer dividing dim_model=32."),
        ("--policy.horizon=-4", "OneStepFlowConfig.horizon=-4 is invalid: expected an integer >= 1."),
        ("--policy.anchor_ratio=0", "OneStepFlowConfig.anchor_ratio=0.0 is invalid: expected a number in (0, 1) (the "
                                    "RCAF target's gain is 1/anchor_ratio; it diverges as anchor_ratio -> 0)."),
    ],
)
def test_lerobot_train_prints_the_plugins_message_last(flag, message, tmp_path):
    args = [lerobot_cli("lerobot-train"), "--policy.type=onestep_flow", "--policy.dim_model=32", flag,
            "--dataset.repo_id=local/x", f"--output_dir={tmp_path / 'run'}"]
    proc = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].strip() == f"PreTrainedConfig: {message}", proc.stderr[-2000:]
    assert DRACCUS_GENERIC not in proc.stderr


# ========= NaN in the training data =========


def test_nan_in_a_training_action_names_the_dataset_index_episode_and_frame(state_features):
    policy = OneStepFlowPolicy(OneStepFlowConfig(**state_features, **TINY_MODEL))
    batch = make_batch(batch_size=4, with_image=False)
    batch["index"] = torch.tensor([10, 40, 41, 70])
    batch["episode_index"] = torch.tensor([0, 1, 1, 2])
    batch["frame_index"] = torch.tensor([10, 16, 17, 22])
    # Frame 20 of episode 1 (dataset index 44) is bad: the chunks of samples 1 and 2 both hold it.
    batch["action"][1, 4, 1] = float("nan")
    batch["action"][2, 3, 1] = float("nan")
    with pytest.raises(ValueError) as err:
        policy.forward(batch)
    assert str(err.value) == (
        "'action' contains NaN or inf values at dataset index 44 (episode 1, frame 20). "
        "Fix or drop those frames in the dataset."
    )


def test_nan_in_a_training_observation_names_its_frame(state_features):
    policy = OneStepFlowPolicy(OneStepFlowConfig(**state_features, **TINY_MODEL))
    batch = make_batch(batch_size=3, with_image=False)
    batch.update(index=torch.tensor([5, 6, 7]), episode_index=torch.tensor([0, 0, 0]), frame_index=torch.tensor([5, 6, 7]))
    batch["observation.state"][2, 0, 0] = float("inf")  # step 0 of the window is the previous frame
    with pytest.raises(ValueError, match=r"'observation.state' contains NaN or inf values at dataset index 6 "
                                         r"\(episode 0, frame 6\)\. Fix or drop"):
        policy.forward(batch)


def test_nan_at_inference_keeps_the_short_message(state_features):
    policy = OneStepFlowPolicy(OneStepFlowConfig(**state_features, **TINY_MODEL))
    batch = make_batch(batch_size=2, with_image=False)
    batch["action"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"^'action' contains NaN or inf values\.$"):
        policy.forward(batch)


@pytest.mark.slow
def test_lerobot_train_names_the_frame_with_nan(tmp_path):
    """A dataset whose statistics are finite (computed before a frame was damaged) but one action is NaN."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = write_dataset(tmp_path / "ds", n_episodes=2, length=20, with_image=False)
    data_file = next((root / "data").rglob("*.parquet"))
    table = pq.read_table(data_file)
    episode, frame = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
    row = int(np.flatnonzero((episode == 1) & (frame == 6))[0])
    actions = table["action"].to_pylist()
    actions[row][1] = float("nan")
    table = table.set_column(table.schema.get_field_index("action"), "action",
                             pa.array(actions, type=table.schema.field("action").type))
    pq.write_table(table, data_file)
    index = int(table["index"].to_numpy()[row])
    args = [lerobot_cli("lerobot-train"), "--policy.type=onestep_flow", "--dataset.repo_id=local/onestep_test",
            f"--dataset.root={root}", f"--output_dir={tmp_path / 'run'}", "--steps=1", "--batch_size=40",
            "--num_workers=0", "--policy.device=cpu", "--policy.n_layers=1", "--policy.n_heads=2",
            "--policy.dim_model=32", "--wandb.enable=false"]
    proc = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"})
    assert proc.returncode != 0
    # (tqdm's progress bar is written after the traceback: the error is the last line that is not it)
    last = [line for line in proc.stderr.splitlines() if line.strip() and "Training:" not in line][-1]
    # lerobot-train's batches carry `index` and `episode_index` but no `frame_index`
    assert last == (f"ValueError: 'action' contains NaN or inf values at dataset index {index} (episode 1). "
                    "Fix or drop those frames in the dataset."), proc.stderr[-3000:]
    # the statistics were computed before the frame was damaged: the processors' statistics check passed
    assert all(np.isfinite(json.loads((root / "meta" / "stats.json").read_text())["action"]["max"]))
