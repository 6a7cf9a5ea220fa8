"""Two-stage distillation: a finished checkpoint as the frozen teacher of the consistency target."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.configuration_onestep_flow import DISTILL_OBJECTIVE
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import TINY_MODEL, make_batch

PLAIN_FM = {"use_rcaf": False, "use_dtfc": False, "use_cfm": False}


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
    config = OneStepFlowConfig(**features, **{**TINY_MODEL, **DISTILL_OBJECTIVE, "teacher_path": str(teacher_dir), **overrides})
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
        ({}, {"rcaf_tail": "span"}, "rcaf_tail='span'"),
        ({}, {"rcaf_form": "residual"}, "rcaf_form='residual'"),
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
    config = OneStepFlowConfig(**state_features, **{**TINY_MODEL, **DISTILL_OBJECTIVE, "teacher_path": str(tmp_path / "fm")})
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


def test_teacher_freeze_step_trains_flow_matching_then_distils_from_the_frozen_ema(state_features, tmp_path):
    """One-run two-stage distillation: flow matching before step K, then the frozen EMA is the teacher and
    the student, started from its weights, acts."""
    from lerobot_onestep.teacher import teacher_state

    torch.manual_seed(0)
    config = OneStepFlowConfig(
        **state_features, **{**TINY_MODEL, "teacher_freeze_step": 3, "consistency_warmup_steps": 4,
                             "ema_decay": 0.5, "ema_warmup": False},
    )
    policy = OneStepFlowPolicy(config).train()
    batch = make_batch(with_image=False)
    optimizer = torch.optim.SGD(policy.model.parameters(), lr=0.05)

    def step():
        loss, info = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        return info

    window = policy._observation_window({"observation.state": batch["observation.state"][:1, -1]})
    noise = torch.randn(1, config.horizon, config.action_feature.shape[0])

    def one_step(model, dt):
        with torch.no_grad():
            return noise + model.velocity(noise, torch.zeros(1), torch.full((1,), dt), model.encode(window))

    with torch.no_grad():  # an EMA whose velocity depends on dt (adaLN-Zero starts blind to t and dt)
        for p in policy.ema_model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert not torch.allclose(one_step(policy.ema_model, 0.0), one_step(policy.ema_model, 1.0))
    for k in range(3):  # before K: flow matching over the whole batch, the EMA follows the student
        assert policy.acts_with_ema() and policy._acting_model() is policy.ema_model and not policy.queries_spans()
        # It samples as flow matching does, at dt = 0: no span has been trained yet.
        with torch.no_grad():
            assert torch.allclose(policy.sample_chunk(window, noise=noise, num_steps=1), one_step(policy.ema_model, 0.0))
        ema_before = policy.ema_model.ditx.head.weight.clone()
        info = step()
        assert "loss_rcaf" not in info and "consistency_target_weight" not in info, k
        assert not torch.equal(policy.ema_model.ditx.head.weight, ema_before), k
    assert not torch.equal(policy.model.ditx.head.weight, policy.ema_model.ditx.head.weight)
    frozen = {k: v.clone() for k, v in policy.ema_model.state_dict().items()}
    # At K the student starts from the EMA, which no longer moves; the consistency part trains, warmed up from K.
    assert not policy.acts_with_ema() and policy._acting_model() is policy.model and policy.queries_spans()
    loss, info = policy.forward(batch)
    for name, value in frozen.items():
        assert torch.equal(policy.model.state_dict()[name], value), name
    assert "loss_rcaf" in info and info["consistency_target_weight"] == 0.0
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    policy.update()
    info = step()
    assert info["consistency_target_weight"] == pytest.approx(0.25)  # (5 - 3) / 4 at the step after
    assert int(policy.optimizer_step) == 5
    for name, value in frozen.items():
        assert torch.equal(policy.ema_model.state_dict()[name], value), name
    assert not torch.equal(policy.model.ditx.head.weight, frozen["ditx.head.weight"])
    # Saved and reloaded past K it still acts with the student; as a teacher checkpoint it serves the student's weights.
    policy.save_pretrained(tmp_path / "run")
    loaded = OneStepFlowPolicy.from_pretrained(tmp_path / "run").eval()
    assert not loaded.acts_with_ema() and loaded._acting_model() is loaded.model
    weights = teacher_state(tmp_path / "run", loaded.config)
    assert torch.equal(weights["ditx.head.weight"], policy.model.ditx.head.weight)
    with torch.no_grad():
        chunk = loaded.sample_chunk(window, noise=noise, num_steps=1)
    assert torch.allclose(chunk, one_step(loaded.model, 1.0), atol=1e-6)  # past K: the student, at dt = 1
