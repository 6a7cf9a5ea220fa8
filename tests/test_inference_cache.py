"""1-NFE acting computes DiTX's (t, dt) conditioning once per weight version: bitwise the uncached actions,
never a stale entry, and N > 1 steps and training keep the full path."""

from __future__ import annotations

import pytest
import torch

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.ditx import DiTX
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import ACTION_DIM, STATE_DIM, TINY_MODEL, make_batch


def make_policy(state_features, seed: int = 0, **overrides) -> OneStepFlowPolicy:
    """A tiny state-only policy whose adaLN and output layers are non-zero in the student and the EMA (an
    untrained DiTX ignores (t, dt): its adaLN-Zero layers are zero), in eval mode."""
    torch.manual_seed(seed)
    policy = OneStepFlowPolicy(OneStepFlowConfig(**state_features, **{**TINY_MODEL, **overrides}))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for model in (policy.model, policy.ema_model):
            for name, p in model.ditx.named_parameters():
                if "adaln" in name or "head" in name:
                    p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return policy.eval()


def frame(batch_size: int = 1, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"observation.state": torch.randn(batch_size, STATE_DIM, generator=g)}


def noise_for(policy: OneStepFlowPolicy, batch_size: int = 1, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch_size, policy.config.horizon, ACTION_DIM, generator=g)


def uncached_chunk(policy: OneStepFlowPolicy, obs: dict, noise: torch.Tensor) -> torch.Tensor:
    """The chunk through the full path, with the policy's cache switched off for this call only."""
    policy.use_inference_cache = False
    try:
        return policy.predict_action_chunk(obs, noise=noise)
    finally:
        del policy.use_inference_cache  # back to the class default


def count_modulations(monkeypatch) -> list[int]:
    """How many times any DiTX computes its (t, dt) conditioning."""
    calls = [0]
    real = DiTX.modulation

    def spy(self, t, dt):
        calls[0] += 1
        return real(self, t, dt)

    monkeypatch.setattr(DiTX, "modulation", spy)
    return calls


def assert_cache_hit_equals_uncached(policy, obs, noise) -> torch.Tensor:
    """Fill the cache, act from it, and check the chunk is bitwise the full path's; returns the chunk."""
    policy.predict_action_chunk(obs, noise=noise)  # fills the cache if it is stale
    entry = policy._modulation_cache
    assert entry is not None
    cached = policy.predict_action_chunk(obs, noise=noise)
    assert policy._modulation_cache is entry  # a hit: not recomputed
    assert torch.equal(cached, uncached_chunk(policy, obs, noise))
    return cached


@pytest.mark.parametrize("use_ema", [True, False])
def test_a_fresh_policy_computes_the_conditioning_once_and_acts_as_uncached(state_features, monkeypatch, use_ema):
    policy = make_policy(state_features, use_ema_for_inference=use_ema)
    calls = count_modulations(monkeypatch)
    obs, noise = frame(2), noise_for(policy, 2)
    chunks = [policy.predict_action_chunk(obs, noise=noise) for _ in range(3)]
    assert calls[0] == 1  # three chunks, one computation of the conditioning
    assert all(torch.equal(chunk, chunks[0]) for chunk in chunks)
    assert torch.equal(chunks[0], uncached_chunk(policy, obs, noise))
    assert calls[0] == 2  # the uncached chunk computed its own


def test_select_action_uses_the_cache_and_matches_the_uncached_policy(state_features):
    cached = make_policy(state_features, n_action_steps=2)
    uncached = make_policy(state_features, n_action_steps=2)
    uncached.use_inference_cache = False
    noise = noise_for(cached)
    for step in range(6):  # three chunks
        a, b = cached.select_action(frame(1, step), noise=noise), uncached.select_action(frame(1, step), noise=noise)
        assert torch.equal(a, b)
    assert cached._modulation_cache is not None and uncached._modulation_cache is None


@pytest.mark.parametrize("use_ema", [True, False])
def test_training_steps_invalidate_the_cache(state_features, use_ema):
    """Student and EMA both change in a step (optimizer step, then `update()`): whichever acts, the next chunk
    is the new weights' uncached chunk."""
    policy = make_policy(state_features, use_ema_for_inference=use_ema)
    obs, noise = frame(1), noise_for(policy)
    before = assert_cache_hit_equals_uncached(policy, obs, noise)
    policy.train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    batch = make_batch(batch_size=8, with_image=False)
    for _ in range(3):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
    policy.eval()
    after = assert_cache_hit_equals_uncached(policy, obs, noise)
    assert not torch.equal(after, before)


def test_the_ema_update_alone_invalidates_the_cache(state_features):
    policy = make_policy(state_features)  # acts with the EMA
    with torch.no_grad():  # a student that differs from its EMA, so the update moves the EMA
        for p in policy.model.ditx.parameters():
            p.add_(0.05 * torch.randn_like(p))
    obs, noise = frame(1), noise_for(policy)
    before = assert_cache_hit_equals_uncached(policy, obs, noise)
    policy.update()  # in eval mode: no train() call to rely on
    after = policy.predict_action_chunk(obs, noise=noise)
    assert torch.equal(after, uncached_chunk(policy, obs, noise)) and not torch.equal(after, before)


def test_load_state_dict_of_other_weights_invalidates_the_cache(state_features):
    policy, other = make_policy(state_features, seed=0), make_policy(state_features, seed=1)
    obs, noise = frame(1), noise_for(policy)
    before = assert_cache_hit_equals_uncached(policy, obs, noise)
    expected = uncached_chunk(other, obs, noise)
    policy.load_state_dict(other.state_dict())
    after = policy.predict_action_chunk(obs, noise=noise)
    assert torch.equal(after, expected) and not torch.equal(after, before)
    assert_cache_hit_equals_uncached(policy, obs, noise)


def test_replaced_parameters_invalidate_the_cache(state_features):
    """`load_state_dict(assign=True)` swaps the Parameter objects; an in-place write changes only `_version`."""
    policy, other = make_policy(state_features, seed=0), make_policy(state_features, seed=1)
    obs, noise = frame(1), noise_for(policy)
    assert_cache_hit_equals_uncached(policy, obs, noise)
    policy.load_state_dict({k: v.clone() for k, v in other.state_dict().items()}, assign=True)
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise), uncached_chunk(other, obs, noise))
    before = policy.predict_action_chunk(obs, noise=noise)
    with torch.no_grad():
        policy.ema_model.ditx.blocks[0].adaln[-1].bias.add_(0.5)
    after = policy.predict_action_chunk(obs, noise=noise)
    assert torch.equal(after, uncached_chunk(policy, obs, noise)) and not torch.equal(after, before)


def test_save_and_from_pretrained_act_as_the_uncached_original(state_features, tmp_path):
    policy = make_policy(state_features)
    obs, noise = frame(1), noise_for(policy)
    original = assert_cache_hit_equals_uncached(policy, obs, noise)
    policy.save_pretrained(tmp_path)
    loaded = OneStepFlowPolicy.from_pretrained(tmp_path).eval()
    assert torch.equal(assert_cache_hit_equals_uncached(loaded, obs, noise), original)


def test_switching_the_acting_weights_misses_the_cache(state_features):
    policy = make_policy(state_features)
    with torch.no_grad():
        for p in policy.model.ditx.parameters():
            p.add_(0.05 * torch.randn_like(p))
    obs, noise = frame(1), noise_for(policy)
    with_ema = assert_cache_hit_equals_uncached(policy, obs, noise)
    policy.config.use_ema_for_inference = False
    with_student = assert_cache_hit_equals_uncached(policy, obs, noise)
    assert not torch.equal(with_ema, with_student)


def test_batch_size_autocast_and_dtype_moves_miss_the_cache(state_features):
    policy = make_policy(state_features)
    for batch_size in (1, 3, 1):
        assert_cache_hit_equals_uncached(policy, frame(batch_size), noise_for(policy, batch_size))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        in_bf16 = assert_cache_hit_equals_uncached(policy, frame(1), noise_for(policy))
    assert not torch.equal(in_bf16, policy.predict_action_chunk(frame(1), noise=noise_for(policy)))
    # A dtype round trip replaces every weight tensor (and rounds it): the new tensors have new addresses
    # (the entry holds the old ones) though their version counters did not move.
    before = policy.predict_action_chunk(frame(1), noise=noise_for(policy))
    cached_at = {ptr for _, ptr in policy._modulation_cache.versions}
    policy.to(torch.bfloat16).to(torch.float32)
    ditx = policy.ema_model.ditx
    assert cached_at.isdisjoint(p.data_ptr() for m in ditx.conditioning_modules() for p in m.parameters())
    after = assert_cache_hit_equals_uncached(policy, frame(1), noise_for(policy))
    assert not torch.equal(after, before)


def test_a_model_trained_without_spans_caches_its_query_at_dt_zero(state_features, monkeypatch):
    policy = make_policy(state_features, objective="flow_matching")
    seen = []
    real = DiTX.modulation
    monkeypatch.setattr(DiTX, "modulation", lambda self, t, dt: seen.append((t.clone(), dt.clone())) or real(self, t, dt))
    assert_cache_hit_equals_uncached(policy, frame(2), noise_for(policy, 2))
    t, dt = seen[0]
    assert torch.equal(t, torch.zeros(2)) and torch.equal(dt, torch.zeros(2))


def test_several_steps_and_training_mode_never_use_the_cache(state_features, monkeypatch):
    policy = make_policy(state_features, num_inference_steps=10)
    calls = count_modulations(monkeypatch)
    obs, noise = frame(1), noise_for(policy)
    first = policy.predict_action_chunk(obs, noise=noise)
    assert calls[0] == 10 and policy._modulation_cache is None  # one conditioning per Euler step, none kept
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise), first) and calls[0] == 20
    policy.config.num_inference_steps = 1
    policy.train()
    policy.predict_action_chunk(obs, noise=noise)
    assert policy._modulation_cache is None  # train mode: the weights may change at any call
    policy.eval()
    with torch.enable_grad():
        policy.sample_chunk(policy._observation_window(obs), noise=noise)
    assert policy._modulation_cache is None  # autograd: the full path


def test_clear_inference_cache_covers_writes_through_data(state_features):
    """`param.data` writes bypass the version counter: the one case the key cannot see."""
    policy = make_policy(state_features)
    obs, noise = frame(1), noise_for(policy)
    assert_cache_hit_equals_uncached(policy, obs, noise)
    policy.ema_model.ditx.adaln_out[-1].bias.data.add_(0.5)
    policy.clear_inference_cache()
    assert_cache_hit_equals_uncached(policy, obs, noise)


def test_select_action_checks_each_observation_once(state_features, monkeypatch):
    policy = make_policy(state_features)
    checks = []
    real = policy._observation_window

    def spy(batch, reject_unknown=False, check_finite=True):
        checks.append(check_finite)
        return real(batch, reject_unknown=reject_unknown, check_finite=check_finite)

    monkeypatch.setattr(policy, "_observation_window", spy)
    policy.select_action(frame(1))  # runs the network: the frame on entry, not the window again
    assert checks == [True, False]
    bad = frame(1)
    bad["observation.state"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="'observation.state' contains NaN"):
        policy.select_action(bad)  # a queued (not acting) call still checks its frame
