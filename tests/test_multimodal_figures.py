"""The multimodal track's measurements: sampler paths of onestep_flow and diffusion, DCT spectra."""

import numpy as np
import pytest
import torch
from conftest import ACTION_DIM, STATE_DIM, TINY_MODEL, make_batch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot_onestep.bench.multimodal import chunk_spectrum, sampling_path
from lerobot_onestep.configuration_onestep_flow import OneStepFlowConfig
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy


@pytest.mark.parametrize("steps", [1, 4])
def test_onestep_path_is_the_euler_integration_of_the_emas_velocity_from_the_noise(state_features, steps):
    cfg = OneStepFlowConfig(
        **TINY_MODEL, **state_features, num_inference_steps=steps, use_ema_for_inference=True, use_rcaf=True
    )
    policy = OneStepFlowPolicy(cfg).eval()
    for p in policy.ema_model.parameters():  # a non-zero head, and weights the student does not share
        torch.nn.init.normal_(p, std=0.05)
    batch = make_batch(batch_size=3, with_image=False)
    noise = torch.randn(3, 16, ACTION_DIM)
    path = sampling_path(policy, batch, noise)
    assert path.shape == (steps + 1, 3, 16, ACTION_DIM)
    assert torch.equal(path[0], noise)
    # By hand: x_{(i+1)/N} = x_{i/N} + (1/N) v_ema(x_{i/N}, t=i/N, span=1/N | obs), the span being the
    # step an RCAF-trained network was taught to jump.
    model = policy.ema_model
    with torch.no_grad():
        cond = model.encode(policy._observation_window(batch))
        x, expected = noise, [noise]
        for i in range(steps):
            t, span = torch.full((3,), i / steps), torch.full((3,), 1 / steps)
            x = x + model.velocity(x, t, span, cond) / steps
            expected.append(x)
    torch.testing.assert_close(path, torch.stack(expected))
    assert not torch.allclose(path[1], path[0])


def test_diffusion_path_records_every_scheduler_step_and_ends_at_its_sample():
    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (STATE_DIM,)),
    }
    cfg = DiffusionConfig(
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        horizon=16,
        n_action_steps=8,
        down_dims=(16, 32),
        noise_scheduler_type="DDIM",
        num_inference_steps=5,
        device="cpu",
    )
    policy = DiffusionPolicy(cfg).eval()
    batch = make_batch(batch_size=2, with_image=False)
    batch["observation.environment_state"] = batch["observation.state"].flip(-1)
    noise = torch.randn(2, 16, ACTION_DIM)
    torch.manual_seed(0)
    path = sampling_path(policy, batch, noise)
    assert path.shape == (6, 2, 16, ACTION_DIM) and torch.equal(path[0], noise)
    window = {k: v for k, v in batch.items() if k.startswith("observation.")}
    global_cond = policy.diffusion._prepare_global_conditioning(window)
    torch.manual_seed(0)
    expected = policy.diffusion.conditional_sample(2, global_cond=global_cond, noise=noise)
    assert torch.allclose(path[-1], expected)
    assert "step" not in vars(policy.diffusion.noise_scheduler)  # the recorder is removed again


def test_chunk_spectrum_separates_smooth_from_chattering_chunks():
    t = torch.arange(16, dtype=torch.float64)
    constant = torch.ones(4, 16, 2)
    spectrum = chunk_spectrum(constant)
    assert spectrum[0] == pytest.approx(4.0) and np.allclose(spectrum[1:], 0, atol=1e-12)  # sqrt(16) * 1
    chatter = ((-1.0) ** t).reshape(1, 16, 1).expand(4, 16, 2)
    assert chunk_spectrum(chatter).argmax() == 15  # alternating signs: the highest DCT-II frequency
