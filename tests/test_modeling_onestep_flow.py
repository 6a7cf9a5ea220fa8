"""OneStepFlowPolicy: 1-NFE inference, action queue, EMA teacher, objective wiring, save/load."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.configuration_onestep_flow import DISTILL_OBJECTIVE, MEANFLOW_OBJECTIVE, PAPER_OBJECTIVE
from lerobot_onestep import losses
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import ACTION_DIM, IMAGE_SHAPE, STATE_DIM, TINY_MODEL, make_batch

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
    """The batch size of each call of `ditx`, and the inputs x, t, dt and output v of its last call."""
    sizes, io = [], {}
    ditx.register_forward_pre_hook(lambda m, a: sizes.append(a[0].shape[0]))
    ditx.register_forward_hook(lambda m, a, out: io.update(x=a[0], t=a[1], dt=a[2], v=out))
    return sizes, io


def spy_on_energy_distance(monkeypatch) -> list[tuple]:
    """Each call of `losses.energy_distance`: (samples, reference, valid, value, power)."""
    calls = []
    real = losses.energy_distance

    def spy(samples, reference, valid=None, *, power=1.0):
        value = real(samples, reference, valid, power=power)
        calls.append((samples, reference, valid, value, power))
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


def test_plain_flow_matching_samples_with_instantaneous_velocity(features):
    policy = make_policy(features, **PLAIN_FM).eval()
    seen = []
    policy.ema_model.ditx.register_forward_hook(lambda m, args, out: seen.append(args[2].clone()))
    policy.predict_action_chunk(single_frame(1))
    assert torch.equal(seen[0], torch.zeros(1))  # never trained with dt > 0


def test_energy_term_leaves_acting_unchanged(features):
    """The energy score is a training term only: with the same weights and noise, a policy trained with it and one
    without act identically, with one network call per chunk (so the per-chunk latency is unchanged)."""
    with_term = make_policy(features).eval()
    without = make_policy(features, energy_weight=0.0).eval()
    randomise_heads(with_term)
    without.load_state_dict(with_term.state_dict())
    calls = count_calls(with_term.ema_model.ditx)
    frame = single_frame(2)
    noise = torch.randn(2, with_term.config.horizon, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    assert with_term.config.uses_energy and not without.config.uses_energy
    torch.testing.assert_close(
        with_term.predict_action_chunk(frame, noise=noise), without.predict_action_chunk(frame, noise=noise)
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


def test_ema_without_warmup_uses_constant_decay(features):
    policy = make_policy(features, ema_decay=0.5, ema_warmup=False)
    assert policy.current_ema_decay() == 0.5


# ========= training =========



@pytest.mark.parametrize("objective", ["distill", "paper"])
def test_forward_returns_loss_and_diagnostics_and_leaves_batch_unchanged(features, objective):
    policy = make_policy(features, **(PAPER_OBJECTIVE if objective == "paper" else DISTILL_OBJECTIVE)).train()
    batch = make_batch()
    snapshot = {k: v.clone() for k, v in batch.items()}
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert set(batch) == set(snapshot) and all(torch.equal(batch[k], snapshot[k]) for k in batch)
    expected = {
        "loss_flow", "loss_dtfc", "dtfc_alpha_curr", "loss_rcaf", "cfm_l_neg_mean", "cfm_hinge_active_frac",
        "spec_rel_err_low", "spec_rel_err_high", "loss_total", "rcaf_target_rms",
    }
    # The paper's residual form logs its correction xi; the distillation recipe's direct form has none, and
    # logs how far the teacher's velocity is from the sample's instead.
    recipe = {"rcaf_xi_max", "rcaf_xi_clamped_frac"} if objective == "paper" else {"rcaf_anchor_gap_rms"}
    assert expected | recipe <= set(info) and all(isinstance(v, float) for v in info.values())
    loss.backward()
    assert all(p.grad is None for p in policy.ema_model.parameters())


def test_all_switches_off_is_plain_flow_matching(features):
    policy = make_policy(features, **PLAIN_FM).train()
    randomise_heads(policy)
    batch = make_batch()
    loss, info = policy.forward(batch)
    assert set(info) == {"loss_flow", "spec_rel_err_low", "spec_rel_err_high", "loss_total"}

    # The same computation by hand: Eq. 3 with x_t on the OT path, dt = 0, whole batch.
    x1 = batch["action"]
    cond = policy.model.encode(policy._observation_window(batch))
    gen = policy.training_generator(x1.device)
    x0 = torch.randn(x1.shape, generator=gen)
    t = torch.rand(x1.shape[0], generator=gen)
    x_t = (1 - t)[:, None, None] * x0 + t[:, None, None] * x1
    v = policy.model.velocity(x_t, t, torch.zeros_like(t), cond)
    torch.testing.assert_close(loss, F.mse_loss(v, x1 - x0))


def test_objective_sums_the_three_losses(features, monkeypatch):
    policy = make_policy(features, freq_warmup_steps=0).train()
    parts = {}
    for name in ("cfm_loss", "dtfc_loss", "rcaf_loss", "energy_distance"):
        original = getattr(losses, name)

        def wrapped(*args, _original=original, _name=name, **kwargs):
            parts[_name] = _original(*args, **kwargs)
            return parts[_name]

        monkeypatch.setattr(losses, name, wrapped)
    loss, _ = policy.forward(make_batch())
    cfg = policy.config
    expected = parts["rcaf_loss"] + parts["cfm_loss"] + cfg.freq_weight * 1.0 * parts["dtfc_loss"]
    # The default adds the energy score of the one-step map (DEFAULT_OBJECTIVE) with its weight.
    expected = expected + cfg.energy_weight * parts["energy_distance"]
    torch.testing.assert_close(loss, expected)


def test_student_calls_are_batched_into_one_ditx_call(features):
    policy = make_policy(features).train()
    student = count_calls(policy.model.ditx)
    teacher = count_calls(policy.ema_model.ditx)
    encoder = count_calls(policy.model.encoder)
    policy.forward(make_batch(batch_size=8))
    assert student[0] == 1 and encoder[0] == 1
    assert teacher[0] == 1 + policy.config.recursive_steps  # v_long + the N-step tail


def test_batch_split_sizes(features):
    policy = make_policy(features).train()
    sizes = []
    policy.model.ditx.register_forward_pre_hook(lambda m, a: sizes.append(a[0].shape[0]))
    policy.forward(make_batch(batch_size=8))
    # 6 flow samples at t_a and t_b (DTFC) + 2 consistency samples + the energy term's 8 one-step draws for each
    # of the 2, one call; without the term, the part's 2 only.
    assert sizes == [6 + 6 + 2 + 2 * 8]
    policy = make_policy(features, energy_weight=0.0).train()
    sizes.clear()
    policy.model.ditx.register_forward_pre_hook(lambda m, a: sizes.append(a[0].shape[0]))
    policy.forward(make_batch(batch_size=8))
    assert sizes == [6 + 6 + 2]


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


def test_maniflow_target_option(features):
    policy = make_policy(features, consistency_target="maniflow").train()
    loss, info = policy.forward(make_batch())
    assert torch.isfinite(loss) and "loss_maniflow" in info and "rcaf_xi_max" not in info


@pytest.mark.parametrize("velocity", ["data", "model"])
def test_meanflow_target_trains_the_student_through_a_detached_target(features, monkeypatch, velocity):
    policy = make_policy(features, **{**MEANFLOW_OBJECTIVE, "meanflow_velocity": velocity, "rcaf_query_fraction": 1.0})
    randomise_heads(policy)
    calls, targets = [], []
    original_target, original_loss = losses.meanflow_target, losses.meanflow_loss

    def spy_target(network, x0, x1, t_start, span, **kwargs):
        calls.append({"t_start": t_start.clone(), "span": span.clone(), **kwargs})
        return original_target(network, x0, x1, t_start, span, **kwargs)

    def spy_loss(v_pred, v_target, valid=None, **kwargs):
        targets.append((v_target, kwargs))
        return original_loss(v_pred, v_target, valid, **kwargs)

    monkeypatch.setattr(losses, "meanflow_target", spy_target)
    monkeypatch.setattr(losses, "meanflow_loss", spy_loss)
    loss, info = policy.train().forward(make_batch(batch_size=16))
    assert torch.isfinite(loss) and {"loss_meanflow", "meanflow_target_rms"} <= set(info)
    assert "rcaf_xi_max" not in info and "rcaf_target_rms" not in info
    (call,) = calls
    assert call["velocity"] == velocity
    # rcaf_query_fraction has the same meaning: the whole part at the 1-NFE query (t, dt) = (0, 1).
    assert torch.equal(call["t_start"], torch.zeros_like(call["t_start"]))
    assert torch.equal(call["span"], torch.ones_like(call["span"]))
    ((v_target, loss_kwargs),) = targets
    assert not v_target.requires_grad and info["meanflow_target_rms"] > 0
    assert loss_kwargs == {"power": policy.config.meanflow_loss_power}
    loss.backward()
    assert all(p.grad is None for p in policy.ema_model.parameters())
    assert policy.model.ditx.head.weight.grad.abs().sum() > 0


def test_training_noise_is_a_function_of_seed_and_step(features):
    policy = make_policy(features).train()
    batch = make_batch()
    torch.manual_seed(1)
    a, _ = policy.forward(batch)
    torch.manual_seed(2)  # the global RNG (data loader, crops) does not change the training noise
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


def test_save_load_roundtrip_keeps_weights_ema_counter_and_actions(features, tmp_path):
    policy = make_policy(features)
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


def _captured_rcaf_calls(policy, monkeypatch, batch_size: int = 16) -> dict:
    captured = {}
    original = losses.rcaf_target

    def spy(teacher, x0, x1, t_start, span, **kwargs):
        captured.update(t_start=t_start.clone(), span=span.clone(), **kwargs)
        return original(teacher, x0, x1, t_start, span, **kwargs)

    monkeypatch.setattr(losses, "rcaf_target", spy)
    _, info = policy.forward(make_batch(batch_size=batch_size))
    captured["info"] = info
    return captured


def test_query_fraction_puts_the_consistency_part_at_the_inference_query(features, monkeypatch):
    at_query = _captured_rcaf_calls(make_policy(features, rcaf_query_fraction=1.0), monkeypatch)
    assert torch.equal(at_query["t_start"], torch.zeros_like(at_query["t_start"]))
    assert torch.equal(at_query["span"], torch.ones_like(at_query["span"]))
    paper = _captured_rcaf_calls(make_policy(features, **PAPER_OBJECTIVE), monkeypatch)
    assert not bool((paper["span"] == 1.0).any())


def test_flowmap_recipe_reaches_the_target_and_logs_its_diagnostics(features, monkeypatch):
    policy = make_policy(features, rcaf_anchor="model", rcaf_form="direct")
    call = _captured_rcaf_calls(policy, monkeypatch)
    assert (call["anchor"], call["form"], call["anchor_weight"]) == ("model", "direct", 1.0)
    info = call["info"]
    assert {"rcaf_anchor_gap_rms", "rcaf_target_rms", "loss_rcaf"} <= set(info)
    assert "rcaf_xi_max" not in info  # the direct form has no residual
    paper = _captured_rcaf_calls(make_policy(features, **PAPER_OBJECTIVE), monkeypatch)["info"]
    assert {"rcaf_xi_max", "rcaf_xi_clamped_frac"} <= set(paper) and "rcaf_anchor_gap_rms" not in paper


def test_instantaneous_tail_reaches_the_target(features, monkeypatch):
    call = _captured_rcaf_calls(make_policy(features, rcaf_anchor="model", rcaf_tail="instantaneous"), monkeypatch)
    assert call["tail"] == "instantaneous"
    assert _captured_rcaf_calls(make_policy(features, **PAPER_OBJECTIVE), monkeypatch)["tail"] == "span"
    distill = _captured_rcaf_calls(make_policy(features, **DISTILL_OBJECTIVE), monkeypatch)
    assert (distill["tail"], distill["anchor"], distill["form"], distill["recursive_steps"]) == (
        "instantaneous", "model", "direct", 9
    )


def test_scheduled_anchor_weight_follows_the_optimizer_step(features, monkeypatch):
    policy = make_policy(features, rcaf_anchor="scheduled", rcaf_anchor_warmup_steps=4)
    assert policy.anchor_weight() == 0.0
    policy.optimizer_step.fill_(2)
    assert _captured_rcaf_calls(policy, monkeypatch)["anchor_weight"] == 0.5
    policy.optimizer_step.fill_(10)
    assert policy.anchor_weight() == 1.0


def test_shared_noise_cfm_engages_its_hinge(features):
    policy = make_policy(features, cfm_negatives="shared_noise", cfm_margin=10.0)
    _, info = policy.forward(make_batch(batch_size=16))
    assert info["cfm_hinge_active_frac"] == 1.0


def test_consistency_warmup_moves_the_target_from_the_ot_velocity_to_the_teachers(state_features, monkeypatch):
    policy = make_policy(state_features, **{**PAPER_OBJECTIVE, "consistency_warmup_steps": 100}).train()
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
    # The schedule itself: linear over consistency_warmup_steps optimizer steps, then 1.
    monkeypatch.undo()
    for step, expected in ((0, 0.0), (25, 0.25), (100, 1.0), (400, 1.0)):
        policy.optimizer_step.fill_(step)
        assert policy.consistency_target_weight() == expected
    assert make_policy(state_features, **PAPER_OBJECTIVE).consistency_target_weight() == 1.0  # off in the paper
    # The default warms up over 500 steps (DEFAULT_OBJECTIVE): the OT velocity alone at step 0.
    default = make_policy(state_features)
    assert default.config.consistency_warmup_steps == 500 and default.consistency_target_weight() == 0.0
    default.optimizer_step.fill_(250)
    assert default.consistency_target_weight() == 0.5


def test_consistency_loss_l1_regresses_the_consistency_part_with_absolute_error(state_features, monkeypatch):
    calls = []
    real = losses.rcaf_loss

    def spy(v_pred, v_target, valid=None, **kw):
        calls.append((v_pred.detach(), v_target, valid, kw))
        return real(v_pred, v_target, valid, **kw)

    monkeypatch.setattr(losses, "rcaf_loss", spy)
    batch = make_batch(with_image=False)
    infos = {}
    for distance in ("l2", "l1"):
        policy = make_policy(state_features, consistency_loss=distance).train()
        randomise_heads(policy)
        _, infos[distance] = policy.forward(batch)
    (p2, t2, m2, kw2), (p1, t1, m1, kw1) = calls
    assert kw2 == {"distance": "l2"} and kw1 == {"distance": "l1"}
    # The same step, targets and predictions (same seed and weights): only the distance differs.
    torch.testing.assert_close(t1, t2)
    torch.testing.assert_close(p1, p2)
    assert infos["l1"]["loss_rcaf"] == pytest.approx(losses.masked_mean((p1 - t1).abs(), m1).mean().item(), rel=1e-5)
    assert infos["l2"]["loss_rcaf"] == pytest.approx(losses.masked_mean((p2 - t2).square(), m2).mean().item(), rel=1e-5)
    assert infos["l1"]["loss_rcaf"] != pytest.approx(infos["l2"]["loss_rcaf"])


def test_energy_term_compares_the_one_step_map_with_the_teachers_chunks_per_observation(state_features, monkeypatch):
    batch = make_batch(batch_size=8, with_image=False)
    calls = spy_on_energy_distance(monkeypatch)
    runs = {}
    for weight in (0.0, 2.0):
        policy = make_policy(
            state_features, energy_weight=weight, energy_draws=3, energy_power=1.5, energy_reference="teacher"
        ).train()
        randomise_heads(policy)
        policy.optimizer_step.fill_(1000)  # past the warm-up: the teacher's own target
        sizes, io = record_ditx_calls(policy.model.ditx)
        teacher = count_calls(policy.ema_model.ditx)
        runs[weight] = (*policy.forward(batch), sizes, io, teacher[0])
    (loss0, info0, sizes0, _, teacher0), (loss2, info2, sizes2, io, teacher2) = runs[0.0], runs[2.0]
    assert len(calls) == 1 and "loss_energy" not in info0
    samples, reference, valid, value, power = calls[0]
    assert power == 1.5  # the config's exponent reaches the term
    # 6 flow samples at t_a and t_b + the 2-sample consistency part + 3 draws for each of its 2 observations,
    # still one student call; the draws join the teacher's target calls instead of adding calls.
    assert sizes0 == [6 + 6 + 2] and sizes2 == [6 + 6 + 2 + 6]
    assert teacher0 == teacher2
    # The rest of the step is unchanged (the draws come last), and the term is added with its weight.
    assert info2["loss_rcaf"] == pytest.approx(info0["loss_rcaf"], rel=1e-6)
    for diagnostic in ("rcaf_target_rms", "rcaf_anchor_gap_rms"):  # the part's own draws, not the energy draws
        assert info2[diagnostic] == pytest.approx(info0[diagnostic], rel=1e-6)
    torch.testing.assert_close(loss2, loss0 + 2.0 * value)
    assert info2["loss_energy"] == pytest.approx(value.item())
    # The student's chunks are its one-step map x0 + v(x0, 0, 1) from the draws, grouped per observation,
    # the teacher's carry no gradient, and the groups' masks are their observations' real steps.
    assert samples.shape == reference.shape == (2, 3, policy.config.horizon, ACTION_DIM)
    draws = slice(14, 20)
    assert torch.equal(io["t"][draws], torch.zeros(6)) and torch.equal(io["dt"][draws], torch.ones(6))
    torch.testing.assert_close(samples.detach().reshape(6, *samples.shape[2:]), (io["x"] + io["v"])[draws])
    assert samples.requires_grad and not reference.requires_grad
    assert not torch.equal(reference[:, 0], reference[:, 1])  # fresh noise per draw
    assert torch.equal(valid, ~batch["action_is_pad"][6:])


def test_energy_term_against_the_data_scores_the_one_step_map_on_the_demonstrated_chunk(state_features, monkeypatch):
    batch = make_batch(batch_size=8, with_image=False)
    calls = spy_on_energy_distance(monkeypatch)
    runs = {}
    for reference_kind in ("teacher", "data"):
        policy = make_policy(state_features, energy_weight=2.0, energy_draws=3, energy_reference=reference_kind)
        policy.train()
        randomise_heads(policy)
        policy.optimizer_step.fill_(1000)
        sizes, io = record_ditx_calls(policy.model.ditx)
        teacher_rows, _ = record_ditx_calls(policy.ema_model.ditx)
        runs[reference_kind] = (*policy.forward(batch), sizes, io, teacher_rows)
    (_, info_t, sizes_t, _, rows_t), (_, info_d, sizes_d, io, rows_d) = runs["teacher"], runs["data"]
    samples, reference, valid, value, _ = calls[1]
    # The same student rows (the part's 2 + 3 draws for each of its 2 observations), but the draws stay out of
    # the teacher's target calls: each call has the part's 2 rows only.
    assert sizes_t == sizes_d == [6 + 6 + 2 + 6]
    assert all(rows == 2 for rows in rows_d) and sum(rows_t) == sum(rows_d) + 6 * len(rows_t)
    # The rest of the step is the teacher reference's own (same draws), and the term is added with its weight.
    assert info_d["loss_rcaf"] == pytest.approx(info_t["loss_rcaf"], rel=1e-6)
    assert info_d["loss_energy"] == pytest.approx(value.item()) and info_d["loss_energy"] != info_t["loss_energy"]
    # The student's one-step chunks from the draws, against each observation's demonstrated chunk (one sample).
    assert samples.shape == (2, 3, policy.config.horizon, ACTION_DIM)
    draws = slice(14, 20)
    assert torch.equal(io["t"][draws], torch.zeros(6)) and torch.equal(io["dt"][draws], torch.ones(6))
    torch.testing.assert_close(samples.detach().reshape(6, *samples.shape[2:]), (io["x"] + io["v"])[draws])
    assert torch.equal(reference, batch["action"][6:, None]) and samples.requires_grad
    assert torch.equal(valid, ~batch["action_is_pad"][6:])
    # The energy score of one demo: 2 E||X - y|| - E||X - X'|| (RMS distances on the real steps).
    mask = valid[:, None, :, None].float()
    count = valid.sum(dim=1).float() * ACTION_DIM

    def rms(a, b):
        return (((a - b) * mask[:, 0]).square().sum(dim=(-2, -1)) / count).sqrt()

    pull = torch.stack([rms(samples[:, i], reference[:, 0]) for i in range(3)]).mean(dim=0)
    push = torch.stack([rms(samples[:, i], samples[:, j]) for i in range(3) for j in range(3) if i != j]).mean(dim=0)
    torch.testing.assert_close(value, (2 * pull - push).mean())


def test_energy_term_trains_with_the_rcaf_target_only(state_features):
    batch = make_batch(batch_size=8, with_image=False)
    # The default's weight 1 on plain flow matching and on ManiFlow's target: no draws, no term, no error.
    for fields in ({"use_rcaf": False, "use_dtfc": False, "use_cfm": False}, {"consistency_target": "maniflow"}):
        policy = make_policy(state_features, **fields).train()
        assert policy.config.energy_weight == 1.0 and not policy.energy_active()
        _, info = policy.forward(batch)
        assert "loss_energy" not in info
    _, info = make_policy(state_features).train().forward(batch)
    assert "loss_energy" in info  # the default trains it


def test_energy_term_starts_at_energy_start_step(state_features):
    batch = make_batch(batch_size=8, with_image=False)
    off = make_policy(state_features, energy_weight=0.0).train()
    late = make_policy(state_features, energy_weight=1.0, energy_draws=2, energy_start_step=1200).train()
    randomise_heads(off)
    late.load_state_dict(off.state_dict())
    for policy in (off, late):
        policy.optimizer_step.fill_(1000)
    # Before the start the step is the default's own: same loss, no draws in the student's call.
    sizes = []
    hook = late.model.ditx.register_forward_pre_hook(lambda m, a: sizes.append(a[0].shape[0]))
    (loss_off, info_off), (loss_late, info_late) = off.forward(batch), late.forward(batch)
    assert not late.energy_active() and "loss_energy" not in info_late and sizes == [14]
    torch.testing.assert_close(loss_late, loss_off)
    late.optimizer_step.fill_(1200)
    _, info_on = late.forward(batch)
    assert late.energy_active() and "loss_energy" in info_on and sizes[-1] == 14 + 4
    hook.remove()


def test_episode_noise_starts_every_chunk_of_an_episode_from_the_same_noise(features):
    frame = single_frame(2)

    def two_chunks(policy):
        steps = policy.config.n_action_steps
        actions = torch.stack([policy.select_action(frame) for _ in range(2 * steps)], dim=1)
        return actions[:, :steps], actions[:, steps:]

    fresh = make_policy(features).eval()
    randomise_heads(fresh)
    first, second = two_chunks(fresh)
    assert not torch.allclose(first, second)  # a new draw per chunk: the same frame, another chunk

    kept = make_policy(features, episode_noise=True, noise_scale=0.5).eval()
    kept.load_state_dict(fresh.state_dict())
    torch.manual_seed(5)
    first, second = two_chunks(kept)
    torch.testing.assert_close(first, second)  # the same frame and the same x0: the same chunk
    torch.manual_seed(5)
    expected = kept.predict_action_chunk(frame, noise=0.5 * torch.randn(2, kept.config.horizon, ACTION_DIM))
    torch.testing.assert_close(first, expected)  # noise_scale applies to the episode's draw
    kept.reset()
    after_reset, _ = two_chunks(kept)
    assert not torch.allclose(after_reset, first)  # the next episode draws its own
