"""Two-stage distillation: a finished checkpoint as the frozen teacher of the consistency target."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import TINY_MODEL, make_batch

PLAIN_FM = {"objective": "flow_matching"}


def save_teacher(folder, features, seed=0, **overrides):
    """A plain flow-matching checkpoint whose EMA differs from its student (so we can tell which is used)."""
    torch.manual_seed(seed)
    policy = OneStepFlowPolicy(OneStepFlowConfig(**features, **{**TINY_MODEL, **PLAIN_FM, **overrides}))
    with torch.no_grad():
        for p in policy.ema_model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.save_pretrained(folder)
    return policy


def student(features, teacher_dir, seed=1, **overrides):
    torch.manual_seed(seed)
    config = OneStepFlowConfig(**features, **{**TINY_MODEL, "teacher_path": str(teacher_dir), **overrides})
    return OneStepFlowPolicy(config).train()


def test_student_starts_from_the_teachers_ema_and_the_target_comes_from_the_frozen_teacher(state_features, tmp_path):
    teacher = save_teacher(tmp_path / "fm", state_features)
    policy = student(state_features, tmp_path / "fm")
    assert not torch.equal(policy.model.ditx.head.weight, teacher.ema_model.ditx.head.weight)
    batch = make_batch(with_image=False)
    loss, _ = policy.forward(batch)
    for name, value in teacher.ema_model.state_dict().items():
        assert torch.equal(policy.model.state_dict()[name], value), name
        assert torch.equal(policy.ema_model.state_dict()[name], value), name
    loss.backward()
    torch.optim.SGD(policy.model.parameters(), lr=0.1).step()
    policy.update()
    # After a step the student and its EMA moved; the teacher did not, and it builds the target.
    frozen = policy.consistency_teacher(torch.device("cpu"))
    assert frozen is not policy.ema_model
    assert torch.equal(frozen.ditx.head.weight, teacher.ema_model.ditx.head.weight)
    assert not torch.equal(policy.model.ditx.head.weight, teacher.ema_model.ditx.head.weight)
    policy.optimizer_step.fill_(1000)  # past the default objective's 500-step warm-up: the target is the teacher's
    with torch.no_grad():
        loss_0, _ = policy.forward(batch)  # the same training noise each time: the step did not change
        frozen.ditx.head.weight.mul_(2.0)
        loss_a, _ = policy.forward(batch)
        policy.ema_model.ditx.head.weight.mul_(3.0)
        loss_b, _ = policy.forward(batch)
    assert not torch.allclose(loss_0, loss_a)  # a teacher change changes the target
    assert torch.allclose(loss_a, loss_b)  # an EMA change does not
    # The saved student holds no teacher and loads without it.
    policy.save_pretrained(tmp_path / "student")
    keys = load_file(tmp_path / "student" / "model.safetensors").keys()
    assert {k.split(".")[0] for k in keys} <= {"model", "ema_model", "optimizer_step", "noise_seed"}
    (tmp_path / "fm" / "model.safetensors").unlink()
    loaded = OneStepFlowPolicy.from_pretrained(tmp_path / "student")
    assert loaded.config.teacher_path == str(tmp_path / "fm")
    loaded.eval().predict_action_chunk({"observation.state": batch["observation.state"][:, -1]})


def test_a_resumed_student_is_not_reinitialised(state_features, tmp_path):
    save_teacher(tmp_path / "fm", state_features)
    policy = student(state_features, tmp_path / "fm")
    policy.optimizer_step.fill_(5)
    before = policy.model.ditx.head.weight.clone()
    policy.forward(make_batch(with_image=False))
    assert torch.equal(policy.model.ditx.head.weight, before)


@pytest.mark.parametrize(
    ("teacher_overrides", "student_overrides", "message"),
    [
        ({"dim_model": 64, "n_heads": 4}, {}, "dim_model: teacher 64, student 32"),
        ({}, {"objective": "paper"}, "objective='paper' queries them: the residual form's long-span prediction"),
        ({}, {"objective": "maniflow"}, "objective='maniflow' queries them: the 'maniflow' target"),
        ({}, {"horizon": 8, "n_action_steps": 8}, "horizon: teacher 16, student 8"),
    ],
)
def test_a_teacher_that_cannot_serve_the_student_is_refused(state_features, tmp_path, teacher_overrides,
                                                            student_overrides, message):
    save_teacher(tmp_path / "fm", state_features, **teacher_overrides)
    policy = student(state_features, tmp_path / "fm", **student_overrides)
    batch = make_batch(with_image=False, horizon=policy.config.horizon)
    with pytest.raises(ValueError, match=message.replace("(", "\\(").replace(")", "\\)")) as err:
        policy.forward(batch)
    assert str(tmp_path / "fm") in str(err.value)


def test_teacher_path_errors_name_the_path(state_features, tmp_path):
    policy = student(state_features, tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="teacher_path=.*missing.*config.json and model.safetensors"):
        policy.forward(make_batch(with_image=False))
    save_teacher(tmp_path / "act", state_features)
    config = json.loads((tmp_path / "act" / "config.json").read_text())
    (tmp_path / "act" / "config.json").write_text(json.dumps({**config, "type": "act"}))
    with pytest.raises(ValueError, match="is a 'act' checkpoint; the teacher must be an onestep_flow"):
        student(state_features, tmp_path / "act").forward(make_batch(with_image=False))
    with pytest.raises(Exception, match="OneStepFlowConfig.teacher_path="):
        OneStepFlowConfig(**state_features, teacher_path="x", **PLAIN_FM)


def test_a_teacher_trained_on_other_statistics_is_refused(state_features, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    teacher = save_teacher(tmp_path / "fm", state_features)
    stats = {"observation.state": {"min": -torch.ones(4), "max": torch.ones(4)},
             "action": {"min": -torch.ones(2), "max": torch.ones(2)}}
    for processor in make_pre_post_processors(teacher.config, dataset_stats=stats):
        processor.save_pretrained(tmp_path / "fm")
    torch.manual_seed(1)
    config = OneStepFlowConfig(**state_features, **{**TINY_MODEL, "teacher_path": str(tmp_path / "fm")})
    same = OneStepFlowPolicy(config, dataset_stats=stats).train()
    same.forward(make_batch(with_image=False))
    other = {**stats, "action": {"min": -2 * torch.ones(2), "max": torch.ones(2)}}
    with pytest.raises(ValueError, match="other normalisation statistics \\(action min"):
        OneStepFlowPolicy(config, dataset_stats=other).train().forward(make_batch(with_image=False))


def test_teacher_path_may_name_a_step_folder_or_the_teacher_runs_output_dir(state_features, tmp_path):
    """What a lerobot-train user has at hand: the run's --output_dir (its checkpoints/last), a step folder, or
    the pretrained_model folder itself; each resolves to the same checkpoint and initialises the student."""
    from lerobot_onestep.teacher import resolve_checkpoint

    run = tmp_path / "fm_run"
    checkpoint = run / "checkpoints" / "000010" / "pretrained_model"
    teacher = save_teacher(checkpoint, state_features)
    (run / "checkpoints" / "last").symlink_to("000010")  # as lerobot-train links it
    last = run / "checkpoints" / "last" / "pretrained_model"
    assert resolve_checkpoint(checkpoint) == checkpoint
    assert resolve_checkpoint(checkpoint.parent) == checkpoint
    assert resolve_checkpoint(run) == last
    assert resolve_checkpoint(tmp_path / "nowhere") == tmp_path / "nowhere"  # refused by the loader, named
    policy = student(state_features, run)
    policy.forward(make_batch(with_image=False))
    assert policy._frozen_teacher_path == last
    for name, value in teacher.ema_model.state_dict().items():
        assert torch.equal(policy.model.state_dict()[name], value), name
    with pytest.raises(FileNotFoundError, match="teacher_path=.*empty_run.*--output_dir with checkpoints/last"):
        (tmp_path / "empty_run").mkdir()
        student(state_features, tmp_path / "empty_run").forward(make_batch(with_image=False))
