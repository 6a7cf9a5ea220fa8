"""OneStepFlowPolicy: 1-NFE inference, action queue, EMA teacher, objective wiring, save/load."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep import losses
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import ACTION_DIM, IMAGE_SHAPE, STATE_DIM, TINY_MODEL, make_batch

# Plain flow matching, chosen whole or by the paper's three ablation switches.
PLAIN_FM = {"use_rcaf": False, "use_dtfc": False, "use_cfm": False}


def make_policy(features, seed: int = 0, **overrides) -> OneStepFlowPolicy:
    torch.manual_seed(seed)
    cfg = OneStepFlowConfig(**features, **{**TINY_MODEL, **overrides})
    return OneStepFlowPolicy(cfg)


def randomise_heads(policy: OneStepFlowPolicy, seed: int = 0) -> None:
    """Make the zero-initialised output layers non-zero (in student and EMA) so outputs carry signal."""
    g = torch.Generator().manual_seed(seed)
    for model in (policy.model, policy.ema_model):
        with torch.no_grad():
            for name, p in model.ditx.named_parameters():
                if "adaln" in name or "head" in name:
                    p.copy_(torch.randn(p.shape, generator=g) * 0.1)


def count_calls(module: torch.nn.Module) -> list[int]:
    calls = [0]
    module.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


def record_ditx_calls(ditx: torch.nn.Module) -> tuple[list[int], dict]:
    """The batch size of each call of `ditx`, and the inputs x, t, dt, cond and output v of its last call."""
    sizes, io = [], {}
    ditx.register_forward_pre_hook(lambda m, a: sizes.append(a[0].shape[0]))
    ditx.register_forward_hook(lambda m, a, out: io.update(x=a[0], t=a[1], dt=a[2], cond=a[3], v=out))
    return sizes, io


def spy_on_energy_distance(monkeypatch) -> list[tuple]:
    """Each call of `losses.energy_distance`: (samples, reference, valid, value)."""
    calls = []
    real = losses.energy_distance

    def spy(samples, reference, valid=None):
        value = real(samples, reference, valid)
        calls.append((samples, reference, valid, value))
        return value

    monkeypatch.setattr(losses, "energy_distance", spy)
    return calls


def single_frame(batch_size: int = 1, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.randn(batch_size, STATE_DIM, generator=g),
        "observation.images.top": torch.rand(batch_size, *IMAGE_SHAPE, generator=g),
        # keys LeRobot's preprocessor leaves in the batch
        "action": None,
        "task": ["reach"] * batch_size,
        "robot_type": "",
    }


# ========= inference =========


@pytest.mark.parametrize("nfe", [1, 2, 4, 10])
def test_nfe_network_calls_per_chunk(features, nfe):
    policy = make_policy(features, num_inference_steps=nfe).eval()
    ditx_calls = count_calls(policy.ema_model.ditx)  # acting uses the EMA weights by default
    student_calls = count_calls(policy.model.ditx)
    encoder_calls = count_calls(policy.ema_model.encoder)
    chunk = policy.predict_action_chunk(single_frame(2))
    assert chunk.shape == (2, policy.config.n_action_steps, ACTION_DIM)
    assert ditx_calls[0] == nfe and encoder_calls[0] == 1 and student_calls[0] == 0


def test_one_step_is_x0_plus_velocity_at_t0_dt1(features):
    policy = make_policy(features).eval()
    randomise_heads(policy)
    frame = single_frame(3)
    noise = torch.randn(3, policy.config.horizon, ACTION_DIM)
    window = policy._observation_window(frame)
    cond = policy.ema_model.encode(window)
    with torch.no_grad():
        v = policy.ema_model.velocity(noise, torch.zeros(3), torch.ones(3), cond)
    expected = (noise + v)[:, : policy.config.n_action_steps]
    torch.testing.assert_close(policy.predict_action_chunk(frame, noise=noise), expected)


@pytest.mark.parametrize("fields", [{"objective": "flow_matching"}, PLAIN_FM], ids=["objective", "switches"])
@pytest.mark.parametrize("nfe", [1, 4])
def test_plain_flow_matching_samples_with_instantaneous_velocity(features, fields, nfe):
    policy = make_policy(features, num_inference_steps=nfe, **fields).eval()
    randomise_heads(policy)
    seen = []
    policy.ema_model.ditx.register_forward_hook(lambda m, args, out: seen.append((args[1].clone(), args[2].clone())))
    noise = torch.randn(2, policy.config.horizon, ACTION_DIM)
    chunk = policy.sample_chunk(policy._observation_window(single_frame(2)), noise=noise)
    # N Euler steps at t = i / N, each queried at dt = 0: the network never trained a span dt > 0.
    assert [t.tolist() for t, _ in seen] == [[i / nfe] * 2 for i in range(nfe)]
    assert all(torch.equal(dt, torch.zeros(2)) for _, dt in seen)
    model, x = policy.ema_model, noise
    with torch.no_grad():
        cond = model.encode(policy._observation_window(single_frame(2)))
        for i in range(nfe):
            x = x + model.velocity(x, torch.full((2,), i / nfe), torch.zeros(2), cond) / nfe
    torch.testing.assert_close(chunk, x)


def test_a_consistency_objective_samples_n_steps_at_span_one_over_n(features):
    policy = make_policy(features, num_inference_steps=4).eval()
    seen = []
    policy.ema_model.ditx.register_forward_hook(lambda m, args, out: seen.append((args[1].clone(), args[2].clone())))
    policy.predict_action_chunk(single_frame(2))
    assert [t.tolist() for t, _ in seen] == [[i / 4] * 2 for i in range(4)]
    assert all(torch.equal(dt, torch.full((2,), 0.25)) for _, dt in seen)


@pytest.mark.parametrize("objective", ["paper", "maniflow"])
def test_the_consistency_objectives_act_alike(features, objective):
    """The objective is a training choice only: with the same weights and noise the default (with its energy score)
    and the other consistency objectives act identically, with one network call per chunk (the same latency)."""
    default = make_policy(features).eval()
    other = make_policy(features, objective=objective).eval()
    randomise_heads(default)
    other.load_state_dict(default.state_dict())
    calls = count_calls(default.ema_model.ditx)
    frame = single_frame(2)
    noise = torch.randn(2, default.config.horizon, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(
        default.predict_action_chunk(frame, noise=noise), other.predict_action_chunk(frame, noise=noise), rtol=0, atol=0
    )
    assert calls[0] == 1


def test_select_action_queue_calls_network_once_per_chunk(features):
    policy = make_policy(features, n_action_steps=4).eval()
    calls = count_calls(policy.ema_model.ditx)
    actions = [policy.select_action(single_frame(2, seed=k)) for k in range(8)]
    assert all(a.shape == (2, ACTION_DIM) for a in actions)
    assert calls[0] == 2
    policy.reset()
    policy.select_action(single_frame(2))
    assert calls[0] == 3


def test_each_chunk_starts_from_fresh_noise(features):
    policy = make_policy(features).eval()
    randomise_heads(policy)
    frame, steps = single_frame(2), policy.config.n_action_steps
    actions = torch.stack([policy.select_action(frame) for _ in range(2 * steps)], dim=1)
    assert not torch.allclose(actions[:, :steps], actions[:, steps:])  # the same frame, another draw, another chunk


def test_select_action_uses_observation_history(features):
    policy = make_policy(features, n_action_steps=1).eval()
    windows = []
    policy.ema_model.encoder.register_forward_pre_hook(lambda m, a: windows.append(a[0]["observation.state"].clone()))
    f0, f1 = single_frame(1, seed=0), single_frame(1, seed=1)
    policy.select_action(f0)
    policy.select_action(f1)
    # first call: the first frame fills the whole window; second call: [previous, current]
    torch.testing.assert_close(windows[0][:, 0], f0["observation.state"])
    torch.testing.assert_close(windows[0][:, 1], f0["observation.state"])
    torch.testing.assert_close(windows[1][:, 0], f0["observation.state"])
    torch.testing.assert_close(windows[1][:, 1], f1["observation.state"])


def test_select_action_refuses_a_changed_batch_without_reset(features):
    policy = make_policy(features, n_action_steps=1).eval()
    policy.select_action(single_frame(2))
    with pytest.raises(ValueError, match=r"policy.reset\(\)"):
        policy.select_action(single_frame(3))
    policy.reset()
    assert policy.select_action(single_frame(3)).shape == (3, ACTION_DIM)


def test_noise_scale_scales_the_drawn_starting_noise_and_zero_acts_deterministically(features):
    frame = single_frame(2)
    half = make_policy(features, noise_scale=0.5).eval()
    randomise_heads(half)
    torch.manual_seed(3)
    drawn = half.predict_action_chunk(frame)
    torch.manual_seed(3)
    expected = half.predict_action_chunk(frame, noise=0.5 * torch.randn(2, half.config.horizon, ACTION_DIM))
    torch.testing.assert_close(drawn, expected)
    half.config.noise_scale = 0.0
    zero = torch.zeros(2, half.config.horizon, ACTION_DIM)
    torch.testing.assert_close(half.predict_action_chunk(frame), half.predict_action_chunk(frame, noise=zero))
    torch.testing.assert_close(half.select_action(frame), half.predict_action_chunk(frame, noise=zero)[:, 0])


def test_use_ema_for_inference_picks_the_weights_that_act(features):
    policy = make_policy(features).eval()
    randomise_heads(policy)
    with torch.no_grad():  # make the student differ from its EMA
        for p in policy.model.ditx.parameters():
            p.add_(0.05 * torch.randn_like(p))
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    frame = single_frame(1)
    ema_calls, student_calls = count_calls(policy.ema_model.ditx), count_calls(policy.model.ditx)
    with_ema = policy.predict_action_chunk(frame, noise=noise)
    assert (ema_calls[0], student_calls[0]) == (1, 0)
    policy.config.use_ema_for_inference = False
    with_student = policy.predict_action_chunk(frame, noise=noise)
    assert (ema_calls[0], student_calls[0]) == (1, 1)
    assert not torch.allclose(with_ema, with_student)


def test_same_noise_gives_same_actions(features):
    policy = make_policy(features).eval()
    randomise_heads(policy)
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    a = policy.predict_action_chunk(single_frame(1), noise=noise)
    b = policy.predict_action_chunk(single_frame(1), noise=noise)
    assert torch.equal(a, b)


def test_missing_feature_and_bad_shape_and_nan_raise(features):
    policy = make_policy(features).eval()
    frame = single_frame(1)
    del frame["observation.images.top"]
    with pytest.raises(ValueError, match="missing input feature 'observation.images.top'"):
        policy.select_action(frame)
    frame = single_frame(1)
    frame["observation.state"] = torch.randn(1, STATE_DIM + 1)
    with pytest.raises(ValueError, match="'observation.state' has shape"):
        policy.select_action(frame)
    frame = single_frame(1)
    frame["observation.state"][0, 1] = float("nan")
    with pytest.raises(ValueError, match="'observation.state' contains NaN"):
        policy.select_action(frame)


def test_nonfinite_network_output_never_reaches_the_robot(features):
    policy = make_policy(features, n_action_steps=1).eval()
    policy.select_action(single_frame(1))
    with torch.no_grad():
        policy.ema_model.ditx.head.bias.fill_(float("nan"))
    with pytest.raises(RuntimeError, match="non-finite action"):
        policy.select_action(single_frame(1))


def test_nonfinite_output_holds_last_action_when_asked(features):
    policy = make_policy(features, n_action_steps=1, on_nonfinite_action="hold").eval()
    first = policy.select_action(single_frame(1))
    with torch.no_grad():
        policy.ema_model.ditx.head.bias.fill_(float("inf"))
    held = policy.select_action(single_frame(1))
    assert torch.equal(held, first)


# ========= EMA teacher =========


def test_ema_is_owned_frozen_and_left_out_of_the_optimizer(features):
    policy = make_policy(features)
    optim_ids = {id(p) for p in policy.get_optim_params()}
    assert all(not p.requires_grad for p in policy.ema_model.parameters())
    assert not optim_ids & {id(p) for p in policy.ema_model.parameters()}
    assert optim_ids == {id(p) for p in policy.model.parameters()}
    assert any(k.startswith("ema_model.") for k in policy.state_dict())
    policy.train()
    assert not policy.ema_model.training and policy.model.training


def test_ema_update_follows_warmed_up_decay(features):
    policy = make_policy(features, ema_decay=0.9999)
    student = policy.model.ditx.action_in.weight
    ema = policy.ema_model.ditx.action_in.weight
    before = ema.detach().clone()
    with torch.no_grad():
        student.add_(1.0)
    assert policy.current_ema_decay() == pytest.approx(1 / 10)  # (1 + 0) / (10 + 0)
    policy.update()
    torch.testing.assert_close(ema, 0.1 * before + 0.9 * student.detach())
    assert int(policy.optimizer_step) == 1
    assert policy.current_ema_decay() == pytest.approx(2 / 11)
    policy.optimizer_step.fill_(10**7)
    assert policy.current_ema_decay() == pytest.approx(0.9999)


# ========= training =========

# What every training step logs, and what the flow part's DTFC and CFM add.
ALWAYS_LOGGED = {"loss_flow", "spec_rel_err_low", "spec_rel_err_high", "loss_total"}
FLOW_PART_LOGGED = {"loss_dtfc", "dtfc_alpha_curr", "cfm_l_neg_mean", "cfm_hinge_active_frac"}
# What each objective's consistency part logs: the default's direct form has no residual xi and logs how far the
# teacher's velocity is from the sample's, its warm-up weight and its energy score; the paper's residual form logs
# its correction xi.
CONSISTENCY_LOGGED = {
    "default": {"loss_rcaf", "rcaf_target_rms", "rcaf_anchor_gap_rms", "consistency_target_weight", "loss_energy"},
    "paper": {"loss_rcaf", "rcaf_target_rms", "rcaf_xi_max", "rcaf_xi_clamped_frac"},
    "maniflow": {"loss_maniflow"},
}


@pytest.mark.parametrize("objective", ["default", "paper", "maniflow"])
def test_forward_returns_loss_and_the_objectives_diagnostics_and_leaves_batch_unchanged(features, objective):
    policy = make_policy(features, objective=objective).train()
    batch = make_batch()
    snapshot = {k: v.clone() for k, v in batch.items()}
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert set(batch) == set(snapshot) and all(torch.equal(batch[k], snapshot[k]) for k in batch)
    assert set(info) == ALWAYS_LOGGED | FLOW_PART_LOGGED | CONSISTENCY_LOGGED[objective]
    assert all(isinstance(v, float) for v in info.values())
    loss.backward()
    assert all(p.grad is None for p in policy.ema_model.parameters())


@pytest.mark.parametrize("fields", [{"objective": "flow_matching"}, PLAIN_FM], ids=["objective", "switches"])
def test_flow_matching_is_eq_3_over_the_whole_batch(features, fields):
    # objective="flow_matching" leaves the ablation switches at their defaults (on): they do not apply to it.
    policy = make_policy(features, **fields).train()
    randomise_heads(policy)
    sizes, _ = record_ditx_calls(policy.model.ditx)
    teacher = count_calls(policy.ema_model.ditx)
    batch = make_batch()
    loss, info = policy.forward(batch)
    assert set(info) == ALWAYS_LOGGED  # no consistency part, no DTFC, no CFM
    assert sizes == [8] and teacher[0] == 0  # the whole batch in the flow part, no teacher

    # The same computation by hand: Eq. 3 with x_t on the OT path, dt = 0, whole batch.
    x1 = batch["action"]
    cond = policy.model.encode(policy._observation_window(batch))
    gen = policy.training_generator(x1.device)
    x0 = torch.randn(x1.shape, generator=gen)
    t = torch.rand(x1.shape[0], generator=gen)
    x_t = (1 - t)[:, None, None] * x0 + t[:, None, None] * x1
    v = policy.model.velocity(x_t, t, torch.zeros_like(t), cond)
    torch.testing.assert_close(loss, F.mse_loss(v, x1 - x0))


@pytest.mark.parametrize("objective", ["default", "paper", "maniflow"])
def test_objective_sums_its_losses(features, monkeypatch, objective):
    policy = make_policy(features, objective=objective, freq_warmup_steps=0).train()
    parts = {}
    for name in ("cfm_loss", "dtfc_loss", "rcaf_loss", "energy_distance"):
        original = getattr(losses, name)

        def wrapped(*args, _original=original, _name=name, **kwargs):
            parts[_name] = _original(*args, **kwargs)
            return parts[_name]

        monkeypatch.setattr(losses, name, wrapped)
    loss, _ = policy.forward(make_batch())
    cfg = policy.config
    # Eq. 12: L_consistency + L_CFM + lambda_freq * alpha_curr * L_DTFC (alpha_curr = 1 without the curriculum) ...
    expected = parts["rcaf_loss"] + parts["cfm_loss"] + cfg.freq_weight * 1.0 * parts["dtfc_loss"]
    # ... plus, for the default only, its energy score with weight 1.
    assert ("energy_distance" in parts) == (objective == "default")
    if objective == "default":
        expected = expected + 1.0 * parts["energy_distance"]
    torch.testing.assert_close(loss, expected)


@pytest.mark.parametrize(
    ("fields", "teacher_calls"),
    [
        ({}, 1 + 9),  # the default: the anchor's dt = 0 call + its 9-step tail (the direct form has no v_long)
        ({"recursive_steps": 3}, 1 + 3),
        ({"objective": "paper"}, 1 + 2),  # v_long + the paper's N = 2 tail
        ({"objective": "paper", "recursive_steps": 4}, 1 + 4),
        ({"objective": "maniflow"}, 1),  # one jump from x_next
    ],
)
def test_student_calls_are_batched_into_one_ditx_call(features, fields, teacher_calls):
    policy = make_policy(features, **fields).train()
    student = count_calls(policy.model.ditx)
    teacher = count_calls(policy.ema_model.ditx)
    encoder, teacher_encoder = count_calls(policy.model.encoder), count_calls(policy.ema_model.encoder)
    policy.forward(make_batch(batch_size=8))
    assert student[0] == 1 and encoder[0] == 1 and teacher_encoder[0] == 1
    assert teacher[0] == teacher_calls


@pytest.mark.parametrize(
    ("objective", "rows"),
    [
        # 6 flow samples at t_a and t_b (DTFC) + 2 consistency samples + the energy score's 8 one-step draws for
        # each of the 2, one call; without the energy score, the part's 2 only; flow matching: the whole batch.
        ("default", 6 + 6 + 2 + 2 * 8),
        ("paper", 6 + 6 + 2),
        ("maniflow", 6 + 6 + 2),
        ("flow_matching", 8),
    ],
)
def test_batch_split_sizes(features, objective, rows):
    policy = make_policy(features, objective=objective).train()
    sizes, _ = record_ditx_calls(policy.model.ditx)
    policy.forward(make_batch(batch_size=8))
    assert sizes == [rows]


def test_padded_steps_do_not_contribute(features):
    policy = make_policy(features).train()
    # Pointwise velocity fields: no attention across steps, so only the losses' masks can leak padding.
    for model in (policy.model, policy.ema_model):
        model.velocity = lambda x, t, dt, cond: 0.5 * x + t[:, None, None] + cond.mean() * 0
    batch = make_batch(batch_size=8)
    batch["action_is_pad"][::2, 10:] = True
    torch.manual_seed(7)
    loss_a, _ = policy.forward(batch)
    corrupted = dict(batch)
    corrupted["action"] = batch["action"].clone()
    corrupted["action"][batch["action_is_pad"]] = 1e3
    torch.manual_seed(7)
    loss_b, _ = policy.forward(corrupted)
    torch.testing.assert_close(loss_a, loss_b)
    # and the padding mask does matter when steps are real
    batch["action_is_pad"][:] = False
    torch.manual_seed(7)
    loss_c, _ = policy.forward(corrupted)
    assert loss_c > 10 * loss_a


@pytest.mark.parametrize("crop_shape", [None, (24, 24)])
def test_training_noise_is_a_function_of_seed_and_step(features, crop_shape):
    policy = make_policy(features, crop_shape=crop_shape).train()
    batch = make_batch()
    torch.manual_seed(1)
    a, _ = policy.forward(batch)
    torch.manual_seed(2)  # the global RNG (data loader, ...) changes neither the noise nor the random crops
    b, _ = policy.forward(batch)
    assert torch.equal(a, b)
    policy.update()
    c, _ = policy.forward(batch)
    assert not torch.equal(a, c)


@pytest.mark.parametrize("batch_size", [1, 2])
def test_an_epochs_last_tiny_batch_trains_the_flow_part_only(features, batch_size, caplog):
    # lerobot-train keeps partial batches: a dataset of 32k + 1 frames ends each epoch with one sample.
    policy = make_policy(features).train()
    with caplog.at_level("WARNING"):
        loss, info = policy.forward(make_batch(batch_size=batch_size))
    assert torch.isfinite(loss)
    assert "loss_rcaf" not in info and ("cfm_l_neg_mean" in info) == (batch_size >= 2)
    loss.backward()
    assert "too small to split" in caplog.text
    _, info = policy.forward(make_batch(batch_size=3))
    assert "loss_rcaf" in info


def test_forward_rejects_bad_actions(features):
    policy = make_policy(features).train()
    batch = make_batch()
    batch["action"] = batch["action"][:, :5]
    with pytest.raises(ValueError, match="'action' has shape"):
        policy.forward(batch)
    batch = make_batch()
    batch["action"][0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="'action' contains NaN or inf"):
        policy.forward(batch)


def test_curriculum_counts_optimizer_steps(features):
    policy = make_policy(features, freq_warmup_steps=4)
    assert policy.curriculum_alpha() == 0.0
    for _ in range(2):
        policy.update()
    assert policy.curriculum_alpha() == 0.5
    _, info = policy.train().forward(make_batch())
    assert info["dtfc_alpha_curr"] == 0.5
    for _ in range(5):
        policy.update()
    assert policy.curriculum_alpha() == 1.0


def test_training_reduces_the_loss(state_features):
    torch.manual_seed(0)
    cfg = OneStepFlowConfig(**state_features, **TINY_MODEL, freq_warmup_steps=10)
    policy = OneStepFlowPolicy(cfg).train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    batch = make_batch(batch_size=16, with_image=False)
    batch["action"] = batch["observation.state"][:, -1:, :ACTION_DIM].repeat(1, cfg.horizon, 1)
    first = []
    for step in range(60):
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
        first.append(info["loss_flow"])
    assert sum(first[-10:]) / 10 < 0.5 * sum(first[:10]) / 10


# ========= save / load =========


@pytest.mark.parametrize("backbone", ["resnet18", "spatial_softmax"])
def test_save_load_roundtrip_keeps_weights_ema_counter_and_actions(features, tmp_path, backbone):
    policy = make_policy(features, vision_backbone=backbone)
    randomise_heads(policy)
    for _ in range(3):
        policy.update()
    policy.save_pretrained(tmp_path)
    loaded = OneStepFlowPolicy.from_pretrained(tmp_path)
    saved = load_file(tmp_path / "model.safetensors")
    assert set(loaded.state_dict()) == set(policy.state_dict()) == set(saved)
    for key, value in loaded.state_dict().items():
        assert torch.equal(value, saved[key]), key
    assert int(loaded.optimizer_step) == 3 and loaded.curriculum_alpha() == policy.curriculum_alpha()
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    policy.eval()
    torch.testing.assert_close(
        loaded.predict_action_chunk(single_frame(1), noise=noise),
        policy.predict_action_chunk(single_frame(1), noise=noise),
        rtol=0,
        atol=0,
    )


@pytest.mark.slow  # two 180M-parameter copies (the student and its EMA)
def test_paper_size_default_instantiates(state_features):
    policy = OneStepFlowPolicy(OneStepFlowConfig(**state_features, device="cpu"))
    n = sum(p.numel() for p in policy.model.parameters())
    assert len(policy.model.ditx.blocks) == 12 and policy.model.ditx.action_in.out_features == 768
    assert 100e6 < n < 200e6


def test_checkpoint_with_mismatched_shapes_fails_clearly(features, tmp_path):
    import json

    make_policy(features).save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["horizon"] = 8  # the saved weights were made for horizon 16
    config["n_action_steps"] = 8
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"shape mismatches .*ditx.action_pos"):
        OneStepFlowPolicy.from_pretrained(tmp_path)


def test_checkpoint_with_missing_keys_fails_clearly(features, tmp_path):
    from safetensors.torch import save_file

    make_policy(features).save_pretrained(tmp_path)
    state = load_file(tmp_path / "model.safetensors")
    del state["ema_model.ditx.head.weight"]
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(ValueError, match=r"missing 1: ema_model.ditx.head.weight"):
        OneStepFlowPolicy.from_pretrained(tmp_path)


def test_corrupt_checkpoint_fails_clearly(features, tmp_path):
    make_policy(features).save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="Could not read the onestep_flow checkpoint"):
        OneStepFlowPolicy.from_pretrained(tmp_path)


def test_unknown_observation_feature_is_rejected_at_inference(features):
    policy = make_policy(features).eval()
    frame = single_frame(1)
    frame["observation.images.wrist"] = torch.rand(1, *IMAGE_SHAPE)
    with pytest.raises(ValueError, match=r"not trained on: \['observation.images.wrist'\]"):
        policy.select_action(frame)


def test_wrong_image_size_or_channels_raise(features):
    policy = make_policy(features).eval()
    for shape in ((1, 1, 32, 32), (1, 3, 48, 48)):
        frame = single_frame(1)
        frame["observation.images.top"] = torch.rand(*shape)
        with pytest.raises(ValueError, match="'observation.images.top' has shape"):
            policy.select_action(frame)


# ========= point-cloud input (DP3) =========

NUM_POINTS = 48


@pytest.fixture
def cloud_features():
    return {
        "input_features": {
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.point_cloud": PolicyFeature(FeatureType.STATE, (NUM_POINTS, 3)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    }


def make_cloud_policy(cloud_features, **overrides) -> OneStepFlowPolicy:
    return make_policy(cloud_features, point_cloud_num_points=NUM_POINTS, point_cloud_hidden_dims=(16, 32), **overrides)


def cloud_batch(batch_size: int = 8, seed: int = 0) -> dict:
    batch = make_batch(batch_size=batch_size, with_image=False, seed=seed)
    g = torch.Generator().manual_seed(seed)
    batch["observation.point_cloud"] = torch.rand(batch_size, 2, NUM_POINTS, 3, generator=g)
    return batch


def test_forward_and_select_action_with_a_point_cloud(cloud_features):
    policy = make_cloud_policy(cloud_features)
    randomise_heads(policy)  # zero-initialised heads pass no gradient to the conditioning
    loss, info = policy.forward(cloud_batch())
    assert torch.isfinite(loss) and "loss_rcaf" in info
    loss.backward()
    grad = policy.model.encoder.point_cloud_encoder.point_mlp[0].weight.grad
    assert grad is not None and grad.abs().sum() > 0
    policy.eval()
    frame = {"observation.state": torch.randn(2, STATE_DIM), "observation.point_cloud": torch.rand(2, NUM_POINTS, 3)}
    assert policy.select_action(frame).shape == (2, ACTION_DIM)
    # an unbatched cloud (LeRobot's batching step leaves it so) next to a batched state is batch 1
    policy.reset()
    frame = {"observation.state": torch.randn(1, STATE_DIM), "observation.point_cloud": torch.rand(NUM_POINTS, 3)}
    assert policy.select_action(frame).shape == (1, ACTION_DIM)


def test_point_cloud_actions_do_not_depend_on_point_order(cloud_features):
    policy = make_cloud_policy(cloud_features).eval()
    randomise_heads(policy)
    frame = {"observation.state": torch.randn(1, STATE_DIM), "observation.point_cloud": torch.rand(1, NUM_POINTS, 3)}
    shuffled = {**frame, "observation.point_cloud": frame["observation.point_cloud"][:, torch.randperm(NUM_POINTS)]}
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    torch.testing.assert_close(
        policy.predict_action_chunk(shuffled, noise=noise), policy.predict_action_chunk(frame, noise=noise)
    )


def test_wrong_point_count_nan_and_batch_mismatch_raise(cloud_features):
    policy = make_cloud_policy(cloud_features).eval()
    frame = {"observation.state": torch.randn(1, STATE_DIM), "observation.point_cloud": torch.rand(1, 100, 3)}
    expected = rf"'observation.point_cloud' has shape \(1, 100, 3\); expected .*{NUM_POINTS}, 3"
    with pytest.raises(ValueError, match=expected):
        policy.select_action(frame)
    batch = cloud_batch()
    batch["observation.point_cloud"][3, 1, 7, 2] = float("nan")
    with pytest.raises(ValueError, match="'observation.point_cloud' contains NaN"):
        policy.forward(batch)
    frame = {"observation.state": torch.randn(3, STATE_DIM), "observation.point_cloud": torch.rand(NUM_POINTS, 3)}
    with pytest.raises(ValueError, match="different batch sizes"):
        policy.select_action(frame)


def test_point_cloud_policy_save_load_roundtrip(cloud_features, tmp_path):
    policy = make_cloud_policy(cloud_features, point_cloud_center=(0.0, 0.6, 0.25), point_cloud_scale=0.5).eval()
    randomise_heads(policy)
    policy.save_pretrained(tmp_path)
    loaded = OneStepFlowPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config.point_cloud_hidden_dims == (16, 32)
    assert loaded.config.point_cloud_center == (0.0, 0.6, 0.25) and loaded.config.point_cloud_scale == 0.5
    frame = {"observation.state": torch.randn(1, STATE_DIM), "observation.point_cloud": torch.rand(1, NUM_POINTS, 3)}
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    torch.testing.assert_close(
        loaded.predict_action_chunk(frame, noise=noise), policy.predict_action_chunk(frame, noise=noise), rtol=0, atol=0
    )


# ========= what each objective trains =========


def _captured_rcaf_calls(policy, monkeypatch, batch_size: int = 16, batch: dict | None = None) -> dict:
    """The keywords, times and output of the step's `losses.rcaf_target` call, and the step's `info`."""
    captured = {}
    original = losses.rcaf_target

    def spy(teacher, x0, x1, t_start, span, **kwargs):
        out = original(teacher, x0, x1, t_start, span, **kwargs)
        captured.update(t_start=t_start.clone(), span=span.clone(), out=out, **kwargs)
        return out

    with monkeypatch.context() as patch:
        patch.setattr(losses, "rcaf_target", spy)
        _, captured["info"] = policy.forward(make_batch(batch_size=batch_size) if batch is None else batch)
    return captured


@pytest.mark.parametrize(
    ("fields", "expected"),
    [
        ({}, ("model", "direct", "instantaneous", 9)),  # the default: the teacher's 10-step Euler sampler
        ({"recursive_steps": 3}, ("model", "direct", "instantaneous", 3)),
        ({"objective": "paper"}, ("data", "residual", "span", 2)),  # Algorithm 4 as written
        ({"objective": "paper", "recursive_steps": 5}, ("data", "residual", "span", 5)),
    ],
)
def test_the_objective_chooses_the_rcaf_target_and_recursive_steps_overrides_its_n(features, monkeypatch, fields, expected):
    call = _captured_rcaf_calls(make_policy(features, **fields).train(), monkeypatch)
    assert (call["anchor"], call["form"], call["tail"], call["recursive_steps"]) == expected
    assert (call["anchor_ratio"], call["residual_clamp"]) == (0.2, 5.0)


def test_the_default_puts_a_quarter_of_the_consistency_part_at_the_inference_query(state_features, monkeypatch):
    batch = make_batch(batch_size=64, with_image=False)  # a consistency part of 16
    default = _captured_rcaf_calls(make_policy(state_features).train(), monkeypatch, batch=batch)
    t_start, span = default["t_start"], default["span"]
    at_query = span == 1.0
    assert torch.equal(t_start[at_query], torch.zeros(int(at_query.sum())))  # exactly (t_s, dt) = (0, 1)
    assert 0 < int(at_query.sum()) < 16  # a share of the part (each sample with probability 1/4), not all of it
    # The rest keeps dt ~ U[dt_min, 1] and t_s ~ U[0, 1 - dt].
    rest_t, rest_span = t_start[~at_query], span[~at_query]
    assert bool((rest_span >= 0.05).all()) and bool((rest_t >= 0).all()) and bool((rest_t + rest_span <= 1).all())
    # The paper samples every span uniformly: none lands exactly on the query.
    paper = _captured_rcaf_calls(make_policy(state_features, objective="paper").train(), monkeypatch, batch=batch)
    assert not bool((paper["span"] == 1.0).any())


def test_the_paper_logs_its_residual_correction_and_how_often_the_clamp_bounds_it(state_features, monkeypatch):
    for clamp in (5.0, 1e-3):
        policy = make_policy(state_features, objective="paper", residual_clamp=clamp).train()
        randomise_heads(policy)
        call = _captured_rcaf_calls(policy, monkeypatch)
        xi, info = call["out"].xi.abs(), call["info"]
        assert info["rcaf_xi_max"] == pytest.approx(xi.max().item())
        assert info["rcaf_xi_clamped_frac"] == pytest.approx((xi >= clamp).float().mean().item())
        assert info["rcaf_target_rms"] == pytest.approx(call["out"].v_target.square().mean().sqrt().item())
    assert info["rcaf_xi_clamped_frac"] > 0.5 and info["rcaf_xi_max"] == pytest.approx(1e-3)  # a tight clamp bites


def test_the_default_logs_how_far_the_teachers_velocity_is_from_the_samples(state_features, monkeypatch):
    policy = make_policy(state_features).train()
    randomise_heads(policy)
    batch = make_batch(batch_size=16, with_image=False)
    call = _captured_rcaf_calls(policy, monkeypatch, batch=batch)
    x1 = batch["action"][12:]
    x0 = torch.randn(batch["action"].shape, generator=policy.training_generator(torch.device("cpu")))[12:]
    gap = (call["out"].v_anchor - (x1 - x0)).square().mean().sqrt().item()
    assert call["info"]["rcaf_anchor_gap_rms"] == pytest.approx(gap) and gap > 0


@pytest.mark.parametrize("objective", ["default", "paper", "maniflow"])
def test_the_objective_chooses_the_consistency_distance(state_features, monkeypatch, objective):
    """The default regresses the consistency part with absolute error, the paper and ManiFlow with squared error."""
    calls = []
    real = losses.rcaf_loss

    def spy(v_pred, v_target, valid=None, **kw):
        calls.append((v_pred.detach(), v_target, valid, kw))
        return real(v_pred, v_target, valid, **kw)

    monkeypatch.setattr(losses, "rcaf_loss", spy)
    policy = make_policy(state_features, objective=objective).train()
    randomise_heads(policy)
    policy.optimizer_step.fill_(1000)  # past the default's warm-up: the teacher's own target
    _, info = policy.forward(make_batch(with_image=False))
    ((pred, target, valid, kw),) = calls
    distance = "l1" if objective == "default" else "l2"
    assert kw == {"distance": distance} and pred.shape == target.shape == (2, 16, ACTION_DIM)
    error = (pred - target).abs() if distance == "l1" else (pred - target).square()
    key = "loss_maniflow" if objective == "maniflow" else "loss_rcaf"
    assert info[key] == pytest.approx(losses.masked_mean(error, valid).mean().item(), rel=1e-5)


def test_maniflow_regresses_onto_its_target_at_its_time_grid(state_features, monkeypatch):
    policy = make_policy(state_features, objective="maniflow").train()
    randomise_heads(policy)
    calls = []
    original = losses.maniflow_target

    def spy(teacher, x0, x1, t, dt):
        calls.append((t.clone(), dt.clone(), *original(teacher, x0, x1, t, dt)))
        return calls[-1][2:]

    monkeypatch.setattr(losses, "maniflow_target", spy)
    batch = make_batch(batch_size=64, with_image=False)  # a consistency part of 16
    sizes, io = record_ditx_calls(policy.model.ditx)
    _, info = policy.forward(batch)
    ((t, dt, x_t, v_target),) = calls
    # Start times on ManiFlow's grid {0, 0.1, ..., 0.9}, steps dt ~ U[0, 1), and the student queried at (x_t, t, dt).
    grid = torch.tensor([i / 10 for i in range(10)])
    assert bool(torch.isin(t, grid).all()) and bool(((dt >= 0) & (dt < 1)).all())
    part = slice(48 + 48, 48 + 48 + 16)  # after the flow part's t_a and t_b rows
    assert sizes == [48 + 48 + 16]
    assert torch.equal(io["x"][part], x_t) and torch.equal(io["t"][part], t) and torch.equal(io["dt"][part], dt)
    assert info["loss_maniflow"] == pytest.approx(F.mse_loss(io["v"][part], v_target).item(), rel=1e-5)


def test_the_default_warms_its_target_up_from_the_ot_velocity_over_500_steps(state_features, monkeypatch):
    policy = make_policy(state_features).train()
    randomise_heads(policy)
    captured = []
    real = losses.rcaf_loss
    monkeypatch.setattr(
        losses, "rcaf_loss", lambda v_pred, v_target, valid=None, **kw: captured.append(v_target) or real(v_pred, v_target, valid, **kw)
    )
    batch = make_batch(with_image=False)
    weights = iter([0.0, 1.0, 0.25])
    monkeypatch.setattr(policy, "consistency_target_weight", lambda: next(weights))
    for _ in range(3):
        _, info = policy.forward(batch)  # the same step: the same noise, spans and teacher target
    data, teacher, mixed = captured
    assert not torch.allclose(data, teacher)
    torch.testing.assert_close(mixed, 0.75 * data + 0.25 * teacher)
    assert info["consistency_target_weight"] == 0.25
    # At weight 0 the target is the sample's own OT velocity x1 - x0 (the batch's consistency part; the
    # step's noise is the first draw of its training generator).
    x1 = batch["action"]
    x0 = torch.randn(x1.shape, generator=policy.training_generator(torch.device("cpu")))
    n_flow = round(8 * policy.config.flow_batch_ratio)
    torch.testing.assert_close(data, (x1 - x0)[n_flow:])
    # The weight the step logs ramps linearly over the first 500 optimizer steps, then stays at 1.
    monkeypatch.undo()
    for step, expected in ((0, 0.0), (125, 0.25), (250, 0.5), (500, 1.0), (2000, 1.0)):
        policy.optimizer_step.fill_(step)
        assert policy.forward(batch)[1]["consistency_target_weight"] == expected
    # The paper has no warm-up: the teacher's target from the first step.
    paper = make_policy(state_features, objective="paper").train()
    assert paper.consistency_target_weight() == 1.0
    assert "consistency_target_weight" not in paper.forward(batch)[1]


def test_the_default_scores_the_one_step_map_on_the_demonstrated_chunk(state_features, monkeypatch):
    batch = make_batch(batch_size=8, with_image=False)
    batch["action_is_pad"][7, 12:] = True
    calls = spy_on_energy_distance(monkeypatch)
    policy = make_policy(state_features).train()
    randomise_heads(policy)
    policy.optimizer_step.fill_(1000)
    sizes, io = record_ditx_calls(policy.model.ditx)
    teacher_rows, _ = record_ditx_calls(policy.ema_model.ditx)
    _, info = policy.forward(batch)
    ((samples, reference, valid, value),) = calls
    # 8 draws for each of the consistency part's 2 observations join the student's one call; the teacher's calls
    # have the part's 2 rows only (the reference is the data, so the draws cost the teacher nothing).
    assert sizes == [6 + 6 + 2 + 16] and teacher_rows == [2] * 10
    # The student's chunks are its one-step map x0 + v(x0, 0, 1) from the draws, grouped per observation and
    # conditioned on it, against that observation's demonstrated chunk, on its real steps.
    assert samples.shape == (2, 8, policy.config.horizon, ACTION_DIM)
    draws = slice(14, 30)
    assert torch.equal(io["t"][draws], torch.zeros(16)) and torch.equal(io["dt"][draws], torch.ones(16))
    torch.testing.assert_close(samples.detach().reshape(16, *samples.shape[2:]), (io["x"] + io["v"])[draws])
    assert torch.equal(io["cond"][draws], io["cond"][12:14].repeat_interleave(8, dim=0))
    assert not torch.equal(samples[:, 0], samples[:, 1])  # fresh noise per draw
    assert torch.equal(reference, batch["action"][6:, None]) and samples.requires_grad
    assert torch.equal(valid, ~batch["action_is_pad"][6:])
    assert info["loss_energy"] == pytest.approx(value.item())
    # The energy score of one demo: 2 E||X - y|| - E||X - X'|| (RMS distances on the real steps).
    mask = valid[:, :, None].float()
    count = valid.sum(dim=1).float() * ACTION_DIM

    def rms(a, b):
        return (((a - b) * mask).square().sum(dim=(-2, -1)) / count).sqrt()

    pull = torch.stack([rms(samples[:, i], reference[:, 0]) for i in range(8)]).mean(dim=0)
    push = torch.stack([rms(samples[:, i], samples[:, j]) for i in range(8) for j in range(8) if i != j]).mean(dim=0)
    torch.testing.assert_close(value, (2 * pull - push).mean())


@pytest.mark.parametrize(
    "fields",
    [{"objective": "paper"}, {"objective": "maniflow"}, {"objective": "flow_matching"}, {"use_rcaf": False}],
    ids=["paper", "maniflow", "flow_matching", "default-without-rcaf"],
)
def test_only_the_default_with_its_consistency_part_trains_the_energy_score(state_features, monkeypatch, fields):
    calls = spy_on_energy_distance(monkeypatch)
    _, info = make_policy(state_features, **fields).train().forward(make_batch(batch_size=8, with_image=False))
    assert "loss_energy" not in info and not calls


# ========= random crops =========


def find_crop(crop: torch.Tensor, image: torch.Tensor) -> tuple[int, int] | None:
    """The (top, left) at which `crop` (T, 3, h, w) is a window of `image` (T, 3, H, W), if any."""
    h, w = crop.shape[-2:]
    for top in range(image.shape[-2] - h + 1):
        for left in range(image.shape[-1] - w + 1):
            if torch.equal(image[..., top : top + h, left : left + w], crop):
                return top, left
    return None


def test_the_teacher_builds_its_target_from_the_students_random_crop(features, monkeypatch):
    policy = make_policy(features, crop_shape=(24, 24)).train()
    seen = {"student": [], "teacher": []}
    for name, model in (("student", policy.model), ("teacher", policy.ema_model)):

        def spy(batch, cropped=False, _name=name, _forward=model.encoder.forward):
            seen[_name].append((batch["observation.images.top"].clone(), cropped))
            return _forward(batch, cropped=cropped)

        monkeypatch.setattr(model.encoder, "forward", spy)
    batch = make_batch(batch_size=16)
    images = batch["observation.images.top"]
    n_flow = 12
    policy.forward(batch)
    ((student, student_cropped),) = seen["student"]
    ((teacher, teacher_cropped),) = seen["teacher"]
    assert student_cropped and teacher_cropped and student.shape == (16, 2, 3, 24, 24)
    # The consistency part's target is built from the view its prediction is made from ...
    assert torch.equal(teacher, student[n_flow:])
    # ... a random crop of each sample's image (one offset for its two steps), not the centre crop of acting.
    offsets = [find_crop(student[i], images[i]) for i in range(16)]
    assert None not in offsets
    assert any(offsets[i] != (4, 4) for i in range(n_flow, 16))
    assert len(set(offsets)) > 1
    # Outside training (a validation loss) both see the centre crop, as when acting.
    policy.eval()
    for calls in seen.values():
        calls.clear()
    policy.forward(batch)
    ((student, _),), ((teacher, _),) = seen["student"], seen["teacher"]
    assert torch.equal(student, images[..., 4:28, 4:28]) and torch.equal(teacher, images[n_flow:, ..., 4:28, 4:28])


def test_acting_encodes_the_centre_crop(features):
    policy = make_policy(features, crop_shape=(24, 24)).eval()
    randomise_heads(policy)
    frame = single_frame(2)
    noise = torch.randn(2, policy.config.horizon, ACTION_DIM)
    model = policy.ema_model
    with torch.no_grad():
        window = policy._observation_window(frame)
        centre = {**window, "observation.images.top": window["observation.images.top"][..., 4:28, 4:28]}
        expected = noise + model.velocity(noise, torch.zeros(2), torch.ones(2), model.encode(centre, cropped=True))
    torch.testing.assert_close(policy.predict_action_chunk(frame, noise=noise), expected[:, : policy.config.n_action_steps])
