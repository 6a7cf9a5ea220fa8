"""Damaged checkpoint files, loaded the way users load them: each error names the file and the fix."""

import json
import os
import shutil
import subprocess

import pytest

from lerobot_onestep.errors import CheckpointError, OneStepFlowConfigError
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import lerobot_cli, run_cli, save_tiny_checkpoint, write_dataset


@pytest.fixture
def checkpoint(tiny_checkpoint, tmp_path):
    folder = tmp_path / "pretrained_model"
    shutil.copytree(tiny_checkpoint, folder)
    return folder


def edit_config(folder, **values):
    config = json.loads((folder / "config.json").read_text())
    config.update(values)
    (folder / "config.json").write_text(json.dumps(config, indent=4))


def test_invalid_value_in_config_json_names_the_file_and_the_field(checkpoint):
    edit_config(checkpoint, n_heads=3)
    with pytest.raises(OneStepFlowConfigError) as err:
        OneStepFlowPolicy.from_pretrained(checkpoint)
    assert str(err.value) == (
        f"{checkpoint / 'config.json'}: OneStepFlowConfig.n_heads=3 is invalid: expected a positive integer "
        "dividing dim_model=32. Correct the field in that file."
    )
    assert err.value.__cause__ is None and err.value.__suppress_context__  # no 49-line draccus chain


def test_half_written_config_json_names_the_file(checkpoint):
    text = (checkpoint / "config.json").read_text()
    (checkpoint / "config.json").write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointError, match=rf"^{checkpoint / 'config.json'} is not valid JSON \(.* at line \d+ "
                                              r"column \d+\): the file is truncated or was edited by hand\.$"):
        OneStepFlowPolicy.from_pretrained(checkpoint)


def test_wrong_type_names_the_type_field(checkpoint):
    edit_config(checkpoint, type="act")
    with pytest.raises(CheckpointError) as err:
        OneStepFlowPolicy.from_pretrained(checkpoint)
    assert str(err.value) == (
        f'{checkpoint / "config.json"} has "type": "act"; an onestep_flow checkpoint needs "type": "onestep_flow". '
        "If the file was edited, set the field back. It is a 'act' config: load it with that policy's class "
        "(or LeRobot's make_policy)."
    )
    assert "not valid for ACTConfig" not in str(err.value)


def test_a_checkpoint_of_an_earlier_version_names_its_removed_fields(checkpoint):
    # What a checkpoint saved before `objective` chose the objective whole holds.
    edit_config(checkpoint, rcaf_anchor="model", consistency_loss="l1", energy_weight=1.0)
    with pytest.raises(CheckpointError) as err:
        OneStepFlowPolicy.from_pretrained(checkpoint)
    message = str(err.value)
    assert message.startswith(f"{checkpoint / 'config.json'} has fields that this version of onestep_flow does not have: "
                              "['consistency_loss', 'energy_weight', 'rcaf_anchor']")
    assert "commit 12f442f" in message


def test_truncated_weights_name_the_file(checkpoint):
    data = (checkpoint / "model.safetensors").read_bytes()
    (checkpoint / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=rf"^Could not read the onestep_flow checkpoint "
                                              rf"{checkpoint / 'model.safetensors'}: .*\. The file is truncated or corrupt\.$"):
        OneStepFlowPolicy.from_pretrained(checkpoint)


def test_damaged_step_points_at_the_latest_earlier_complete_one(tmp_path):
    run = tmp_path / "run" / "checkpoints"
    for step in ("000002", "000004"):
        save_tiny_checkpoint(run / step / "pretrained_model")
        (run / step / "training_state").mkdir()
        (run / step / "training_state" / "training_step.json").write_text('{"step": %d}' % int(step))
    (run / "000004" / "pretrained_model" / "model.safetensors").write_bytes(b"\0" * 4)
    with pytest.raises(CheckpointError, match=r"The latest earlier complete checkpoint is .*000002: resume from it with "
                                              r"`lerobot-train --config_path=.*000002/pretrained_model/train_config.json "
                                              r"--resume=true`"):
        OneStepFlowPolicy.from_pretrained(run / "000004" / "pretrained_model")
    (run / "000002" / "training_state" / "training_step.json").write_text("{")
    with pytest.raises(CheckpointError, match=r"No earlier complete checkpoint in .*checkpoints: start the run again\."):
        OneStepFlowPolicy.from_pretrained(run / "000004" / "pretrained_model")


# ========= resume through lerobot-train =========


@pytest.fixture(scope="module")
def two_checkpoint_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    dataset = write_dataset(root / "ds", n_episodes=2, length=20, with_image=False)
    out = root / "run"
    run_cli([lerobot_cli("lerobot-train"), "--policy.type=onestep_flow", "--dataset.repo_id=local/onestep_test",
             f"--dataset.root={dataset}", f"--output_dir={out}", "--steps=4", "--save_freq=2", "--batch_size=8",
             "--num_workers=0", "--policy.device=cpu", "--policy.n_layers=1", "--policy.n_heads=2",
             "--policy.dim_model=32", "--wandb.enable=false"], cwd=root)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["optimizer_state.safetensors", "scheduler_state.json"])
def test_resume_with_a_truncated_training_state_file_names_it_and_the_earlier_checkpoint(two_checkpoint_run, name):
    out = two_checkpoint_run
    damaged = out / "checkpoints" / "000004" / "training_state" / name
    original = damaged.read_bytes()
    damaged.write_bytes(original[: len(original) // 2])
    try:
        config = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
        proc = subprocess.run([lerobot_cli("lerobot-train"), f"--config_path={config}", "--resume=true"],
                              cwd=out.parent, env=env, capture_output=True, text=True, timeout=300)
    finally:
        damaged.write_bytes(original)
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    earlier = out / "checkpoints" / "000002"
    assert last.startswith("lerobot_onestep.errors.CheckpointError: ") and str(damaged.name) in last, proc.stderr[-3000:]
    assert f"The latest earlier complete checkpoint is {earlier}: resume from it with `lerobot-train " \
           f"--config_path={earlier / 'pretrained_model' / 'train_config.json'} --resume=true`" in last
