"""DiTX backbone: shapes, adaLN-Zero initialisation, conditioning on t, dt and observation tokens."""

from __future__ import annotations

import pytest
import torch

from lerobot_onestep.ditx import DiTX, sinusoidal_embedding


def make(**kw) -> DiTX:
    args = dict(action_dim=3, horizon=8, dim_model=32, n_layers=2, n_heads=4, timestep_embed_dim=16)
    args.update(kw)
    return DiTX(**args)


def randomise(model: DiTX, seed: int = 0) -> DiTX:
    """Give the zero-initialised adaLN and output layers random weights (as after training)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return model


def inputs(b: int = 5, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, 8, 3, generator=g),
        torch.rand(b, generator=g),
        torch.rand(b, generator=g),
        torch.randn(b, 6, 32, generator=g),
    )


def test_output_shape_and_zero_init():
    x, t, dt, cond = inputs()
    v = make()(x, t, dt, cond)
    assert v.shape == x.shape
    # adaLN-Zero + zero head: an untrained DiTX predicts zero velocity.
    assert torch.count_nonzero(v) == 0


def test_adaln_modulation_and_head_are_zero_initialised():
    model = make()
    for block in model.blocks:
        assert torch.count_nonzero(block.adaln[-1].weight) == 0
        assert torch.count_nonzero(block.adaln[-1].bias) == 0
        assert block.adaln[-1].out_features == 9 * 32  # shift/scale/gate x (self-attn, cross-attn, MLP)
    assert torch.count_nonzero(model.head.weight) == 0


def test_every_parameter_gets_gradient_after_a_few_steps():
    torch.manual_seed(0)
    model = make()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(3):
        x, t, dt, cond = inputs()
        loss = (model(x, t, dt, cond) - 1.0).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(p.grad is not None and torch.count_nonzero(p.grad) > 0 for p in model.parameters())


@pytest.mark.parametrize("which", ["t", "dt", "cond"])
def test_output_depends_on_each_condition(which):
    model = randomise(make())
    x, t, dt, cond = inputs()
    base = model(x, t, dt, cond)
    if which == "t":
        other = model(x, t + 0.3, dt, cond)
    elif which == "dt":
        other = model(x, t, torch.zeros_like(dt), cond)  # dt = 0: instantaneous velocity
    else:
        other = model(x, t, dt, cond + 1.0)
    assert not torch.allclose(base, other)


def test_samples_are_independent_in_a_batch():
    model = randomise(make())
    x, t, dt, cond = inputs()
    full = model(x, t, dt, cond)
    single = model(x[2:3], t[2:3], dt[2:3], cond[2:3])
    torch.testing.assert_close(full[2:3], single, rtol=1e-5, atol=1e-6)


def test_bad_shapes_raise():
    model = make()
    x, t, dt, cond = inputs()
    with pytest.raises(ValueError, match="action chunk of shape"):
        model(x[:, :5], t, dt, cond)
    with pytest.raises(ValueError, match="t and dt"):
        model(x, t[:2], dt, cond)
    with pytest.raises(ValueError, match="observation tokens"):
        model(x, t, dt, cond[0])


def test_sinusoidal_embedding_distinguishes_small_time_steps():
    e = sinusoidal_embedding(torch.tensor([0.0, 0.001, 1.0]), 128)
    assert e.shape == (3, 128)
    assert (e[0] - e[1]).abs().max() > 1e-2


def test_a_precomputed_modulation_gives_the_same_velocity_bit_for_bit():
    model = randomise(make()).eval()
    x, t, dt, cond = inputs()
    modulation = model.modulation(t, dt)
    assert len(modulation.blocks) == 2 and all(len(m) == 9 for m in modulation.blocks) and len(modulation.out) == 2
    assert torch.equal(model(x, t, dt, cond, modulation=modulation), model(x, t, dt, cond))
    with pytest.raises(ValueError, match="modulation for 2 blocks and batch 2"):
        model(x, t, dt, cond, modulation=model.modulation(t[:2], dt[:2]))


def test_conditioning_modules_hold_every_parameter_the_modulation_reads():
    model = randomise(make())
    x, t, dt, cond = inputs()
    read = {id(p) for m in model.conditioning_modules() for p in m.parameters()}
    before = model.modulation(t, dt)
    with torch.no_grad():
        for p in model.parameters():
            if id(p) not in read:
                p.add_(1.0)
    after = model.modulation(t, dt)
    for a, b in zip((*before.blocks, before.out), (*after.blocks, after.out), strict=True):
        assert all(torch.equal(u, v) for u, v in zip(a, b, strict=True))
