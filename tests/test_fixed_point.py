"""The fixed-point analysis: the exact Gaussian-mixture teacher, and where each one-step target converges."""

from __future__ import annotations

import pytest
import torch

from lerobot_onestep.bench import fixed_point
from lerobot_onestep.bench.fixed_point import GaussianMixture, bimodal_chunks, fixed_point_prediction


def _finite_difference_velocity(data: GaussianMixture, x: torch.Tensor, t: float, n: int = 200_000) -> torch.Tensor:
    """E[x1 - x0 | x_t = x] by Monte Carlo, for one point x of shape (H, D): weight samples of x1 by the
    density of x0 = (x - t x1) / (1 - t) under N(0, I)."""
    gen = torch.Generator().manual_seed(0)
    x1 = data.sample(n, gen)
    x0 = (x - t * x1) / (1 - t)
    log_w = -0.5 * x0.square().sum(dim=(1, 2))
    w = torch.softmax(log_w, dim=0)[:, None, None]
    return (w * (x1 - x0)).sum(dim=0)


def test_closed_form_marginal_velocity_matches_monte_carlo() -> None:
    data = GaussianMixture(
        means=torch.tensor([[[1.0]], [[-0.5]]], dtype=torch.float64),
        weights=torch.tensor([0.3, 0.7], dtype=torch.float64),
        sigma=0.4,
    )
    for t, x in [(0.3, 0.2), (0.6, -0.4), (0.8, 0.7)]:
        point = torch.tensor([[x]], dtype=torch.float64)
        closed = data.velocity(point[None], torch.tensor([t], dtype=torch.float64))[0]
        torch.testing.assert_close(closed, _finite_difference_velocity(data, point, t), rtol=0, atol=2e-2)


def test_exact_flow_map_pushes_noise_onto_the_modes() -> None:
    data = bimodal_chunks()
    gen = torch.Generator().manual_seed(1)
    x0 = torch.randn((64, *data.means.shape[1:]), generator=gen, dtype=torch.float64)
    end = data.flow(x0, torch.zeros(64, dtype=x0.dtype), torch.ones(64, dtype=x0.dtype), steps=100)
    assert (data.nearest_mode_distance(end) < 3 * data.sigma).all()
    # Both modes are reached, about equally often.
    side = (end[:, :, 1].mean(dim=1) > 0).double().mean().item()
    assert 0.3 < side < 0.7


def test_model_anchor_direct_form_lands_on_the_flow_map_and_the_paper_does_not() -> None:
    data = bimodal_chunks()
    gen = torch.Generator().manual_seed(2)
    n = 24
    x0 = torch.randn((n, *data.means.shape[1:]), generator=gen, dtype=torch.float64)
    exact = data.flow(x0, torch.zeros(n, dtype=x0.dtype), torch.ones(n, dtype=x0.dtype), steps=100)
    teacher = data.teacher(steps=100)

    def rms_to_exact(**kwargs) -> float:
        pred = fixed_point_prediction(data, x0, "rcaf", n_data=64, generator=gen, teacher=teacher, **kwargs)
        return (pred - exact).square().mean(dim=(1, 2)).sqrt().max().item()

    # The model anchor's only error is the Euler error of one anchor step of rho = 0.2 (the tail is exact).
    assert rms_to_exact(anchor_ratio=0.2, anchor="model", form="direct") < 0.02
    assert rms_to_exact(anchor_ratio=0.2, anchor="model", form="residual") < 0.02
    # The paper's data anchor averages the tail's endpoints over x1: a blend, far from the flow map.
    assert rms_to_exact(anchor_ratio=0.2) > 0.1
    # With an instantaneous tail the target is 10 Euler steps of the marginal velocity: near the flow map
    # (its Euler error), far nearer than the paper's blend.
    euler = rms_to_exact(anchor_ratio=0.2, anchor="model", form="direct", tail="instantaneous", recursive_steps=9)
    assert 0.0 < euler < 0.06


def test_analysis_reports_the_blend_of_the_paper_and_maniflow() -> None:
    result = fixed_point.analyse(n_noise=24, n_data=48, seed=0, flow_steps=60)
    rows = {r["target"]: r for r in result["rows"]}
    assert rows["exact flow map"]["mode_commitment"] == 1.0
    assert rows["model anchor, direct form (rho=0.2)"]["mode_commitment"] == 1.0
    assert rows["instantaneous tail, N=9 (rho=0.2)"]["mode_commitment"] == 1.0
    assert rows["ManiFlow"]["mode_commitment"] == 0.0
    paper = rows["the paper's fixed point (data anchor, rho=0.2)"]["mode_commitment"]
    assert paper < 0.95
    # A smaller anchor step carries less of x1 into the tail: commitment grows as rho shrinks.
    assert rows["the paper's fixed point (data anchor, rho=0.05)"]["mode_commitment"] >= paper
    # The flow map is no fixed point of the paper's residual target: one step moves it off the modes.
    assert rows["the paper's residual target, one step from the flow map (rho=0.2)"]["rms_to_flow_map"] > 0.1
    assert "| ManiFlow | 0.00 | 1.00 |" in fixed_point.markdown(result)


def test_an_unknown_target_kind_is_refused_by_name() -> None:
    data = bimodal_chunks()
    x0 = torch.zeros((2, *data.means.shape[1:]), dtype=torch.float64)
    with pytest.raises(ValueError, match="'meanflow'.*expected 'rcaf' or 'maniflow'"):
        fixed_point_prediction(data, x0, "meanflow", n_data=2, generator=torch.Generator().manual_seed(0))
