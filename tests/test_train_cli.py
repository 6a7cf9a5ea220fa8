"""End to end through LeRobot's own `lerobot-train` CLI: train, resume, load the checkpoint."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.import_utils import register_third_party_plugins

from conftest import ACTION_DIM, lerobot_cli, run_cli

pytestmark = pytest.mark.slow

# What LeRobot's CLIs do at start-up: import every installed `lerobot_policy_*` distribution.
register_third_party_plugins()

# The default objective's (its direct form has no residual xi: the paper's rcaf_xi_* are tested in
# test_modeling_onestep_flow.py; the warm-up's weight is logged while it lasts, all 4 steps here).
DIAGNOSTICS = (
    "loss_flow", "loss_dtfc", "dtfc_alpha_curr", "loss_rcaf", "rcaf_anchor_gap_rms", "rcaf_target_rms",
    "consistency_target_weight", "cfm_l_neg_mean", "cfm_hinge_active_frac", "spec_rel_err_low", "spec_rel_err_high",
)


@pytest.fixture(scope="module")
def trained(image_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    args = [
        lerobot_cli("lerobot-train"),
        "--policy.type=onestep_flow",
        "--dataset.repo_id=local/onestep_test",
        f"--dataset.root={image_dataset}",
        f"--output_dir={out}",
        "--steps=4",
        "--save_freq=2",
        "--log_freq=1",
        "--batch_size=8",
        "--num_workers=0",
        "--policy.device=cpu",
        "--policy.n_layers=2",
        "--policy.n_heads=2",
        "--policy.dim_model=32",
        "--policy.freq_warmup_steps=4",
        "--wandb.enable=false",
    ]
    proc = run_cli(args, cwd=out.parent)
    return out, proc.stdout + proc.stderr


def test_train_writes_checkpoint_and_logs_diagnostics(trained):
    out, log = trained
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (ckpt / name).exists(), name
    assert json.loads((ckpt / "config.json").read_text())["type"] == "onestep_flow"
    for key in DIAGNOSTICS:
        assert f"{key}:" in log, f"diagnostic {key} missing from the lerobot-train log"
    # the curriculum counter in the checkpoint equals the optimizer steps taken
    assert int(load_file(ckpt / "model.safetensors")["optimizer_step"]) == 4


def test_checkpoint_loads_exactly_and_acts(trained):
    out, _ = trained
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = get_policy_class("onestep_flow").from_pretrained(ckpt)
    saved = load_file(ckpt / "model.safetensors")
    assert set(policy.state_dict()) == set(saved)
    for key, value in policy.state_dict().items():
        assert torch.equal(value, saved[key]), key
    again = get_policy_class("onestep_flow").from_pretrained(ckpt)

    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    frame = {
        "observation.state": torch.zeros(4),
        "observation.images.top": torch.full((3, 32, 32), 0.5),
        "task": "reach",
    }
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    chunks = [post(p.predict_action_chunk(pre(dict(frame)), noise=noise)) for p in (policy, again)]
    assert chunks[0].shape == (1, policy.config.n_action_steps, ACTION_DIM)
    assert torch.equal(chunks[0], chunks[1]) and torch.isfinite(chunks[0]).all()
    policy.reset()
    action = post(policy.select_action(pre(dict(frame))))
    assert action.shape == (1, ACTION_DIM)


def test_resume_from_train_config(trained):
    out, _ = trained
    config_path = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    proc = run_cli(
        [lerobot_cli("lerobot-train"), f"--config_path={config_path}", "--resume=true", "--steps=6"], cwd=out.parent
    )
    log = proc.stdout + proc.stderr
    assert "step:5" in log and "step:6" in log and "step:1 " not in log
    resumed = out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"
    # EMA teacher and curriculum continue from the checkpoint rather than restarting
    assert int(load_file(resumed)["optimizer_step"]) == 6
    assert "dtfc_alpha_curr:1.000" in log


def test_train_policy_pauses_at_a_checkpoint_and_resumes_to_the_end(tmp_path):
    """Learning curves: lerobot-train stopped once the checkpoint of `stop_at` is complete, then continued."""
    from conftest import write_dataset

    from lerobot_onestep.sim.train import last_checkpoint_step, train_policy

    data = write_dataset(tmp_path / "state_ds", with_image=False)
    flags = [
        "--policy.type=onestep_flow", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.dim_model=32",
        "--policy.freq_warmup_steps=4",
    ]
    run = tmp_path / "run"
    args = {"steps": 6, "batch_size": 8, "num_workers": 0, "save_freq": 2, "echo": False}
    first = train_policy(data, run, flags, stop_at=2, **args)
    assert first == run / "checkpoints" / "000002" / "pretrained_model"
    # lerobot-train is stopped once the checkpoint is complete; a tiny model may have run on a little.
    paused_at = last_checkpoint_step(run)
    assert paused_at is not None and paused_at >= 2
    assert int(load_file(first / "model.safetensors")["optimizer_step"]) == 2
    with pytest.raises(FileExistsError):
        train_policy(data, run, flags, stop_at=4, **args)  # without resume the run is not overwritten

    final = train_policy(data, run, flags, stop_at=6, resume=True, **args)
    assert final == run / "checkpoints" / "000006" / "pretrained_model"
    assert int(load_file(final / "model.safetensors")["optimizer_step"]) == 6
    log = run.with_name("run.log").read_text().splitlines()
    assert "--save_freq=2" in log[0]
    if paused_at < 6:
        assert any(line.startswith(f"# resumed from step {paused_at}:") for line in log)
    # A checkpoint that exists already is returned without training again.
    size = len(log)
    assert train_policy(data, run, flags, stop_at=4, resume=True, **args) == run / "checkpoints" / "000004" / "pretrained_model"
    assert len(run.with_name("run.log").read_text().splitlines()) == size
    with pytest.raises(ValueError, match="stop_at"):
        train_policy(data, run, flags, stop_at=3, resume=True, **args)


def test_two_stage_distillation_through_lerobot_train(tmp_path):
    """The two commands of the README's two-stage recipe: plain flow matching, then the default objective with
    --policy.teacher_path naming that run's --output_dir. The student starts from the teacher's weights (at a
    learning rate too small to move them they are still the teacher's after its steps) and its checkpoint acts
    without the teacher."""
    from conftest import write_dataset

    data = write_dataset(tmp_path / "state_ds", with_image=False)
    common = [
        lerobot_cli("lerobot-train"), "--policy.type=onestep_flow", "--dataset.repo_id=local/onestep_test",
        f"--dataset.root={data}", "--batch_size=8", "--num_workers=0", "--policy.device=cpu", "--log_freq=1",
        "--policy.n_layers=2", "--policy.n_heads=2", "--policy.dim_model=32", "--policy.freq_warmup_steps=4",
        "--wandb.enable=false",
    ]
    fm, distilled = tmp_path / "fm", tmp_path / "onestep"
    run_cli([*common, f"--output_dir={fm}", "--steps=4", "--save_freq=4", "--policy.use_rcaf=false",
             "--policy.use_dtfc=false", "--policy.use_cfm=false", "--policy.num_inference_steps=10"], cwd=tmp_path)
    proc = run_cli([*common, f"--output_dir={distilled}", "--steps=2", "--save_freq=2", f"--policy.teacher_path={fm}",
                    "--policy.optimizer_lr=1e-12"], cwd=tmp_path)
    log = proc.stdout + proc.stderr
    teacher_dir = fm / "checkpoints" / "last" / "pretrained_model"
    assert f"student initialised from the teacher {teacher_dir}" in log
    assert "loss_rcaf:" in log

    student_dir = distilled / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((student_dir / "config.json").read_text())
    assert config["teacher_path"] == str(fm) and config["num_inference_steps"] == 1
    teacher, saved = load_file(teacher_dir / "model.safetensors"), load_file(student_dir / "model.safetensors")
    assert not any("teacher" in key for key in saved)
    weights = [k for k in teacher if k.startswith("ema_model.") and teacher[k].is_floating_point()]
    assert weights
    for key in weights:
        for mine in (key.replace("ema_model.", "model.", 1), key):
            assert torch.allclose(saved[mine], teacher[key], atol=1e-6), mine

    policy = get_policy_class("onestep_flow").from_pretrained(student_dir)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(student_dir))
    policy.reset()
    action = post(policy.select_action(pre({"observation.state": torch.zeros(4), "task": "reach"})))
    assert action.shape == (1, ACTION_DIM) and torch.isfinite(action).all()
