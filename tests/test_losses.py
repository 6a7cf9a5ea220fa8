"""Tests for lerobot_onestep.losses: each loss against its formula on hand-computed cases."""

from __future__ import annotations

import math

import pytest
import scipy.fft
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from lerobot_onestep.losses import (
    RCAFTarget,
    cfm_loss,
    cfm_terms,
    dct_ii,
    dct_matrix,
    dtfc_loss,
    energy_distance,
    flow_matching_loss,
    maniflow_target,
    masked_mean,
    rcaf_loss,
    rcaf_target,
    spectral_relative_error,
)

DTYPE = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _randn(*shape: int, seed: int = 0) -> Tensor:
    return torch.randn(*shape, generator=_gen(seed), dtype=DTYPE)


# ========= DCT ============


@pytest.mark.parametrize("horizon", [1, 2, 3, 5, 16])
def test_dct_ii_matches_scipy_along_horizon(horizon: int) -> None:
    x = _randn(3, horizon, 4)
    expected = scipy.fft.dct(x.numpy(), type=2, norm="ortho", axis=-2)
    torch.testing.assert_close(dct_ii(x, dim=-2), torch.from_numpy(expected), rtol=0, atol=1e-12)


@pytest.mark.parametrize("dim", [0, -1, 2])
def test_dct_ii_matches_scipy_along_other_dims(dim: int) -> None:
    x = _randn(5, 3, 7, seed=1)
    expected = scipy.fft.dct(x.numpy(), type=2, norm="ortho", axis=dim)
    torch.testing.assert_close(dct_ii(x, dim=dim), torch.from_numpy(expected), rtol=0, atol=1e-12)


def test_dct_ii_float32_matches_scipy() -> None:
    x = _randn(2, 16, 3).float()
    expected = scipy.fft.dct(x.double().numpy(), type=2, norm="ortho", axis=-2)
    torch.testing.assert_close(dct_ii(x).double(), torch.from_numpy(expected), rtol=0, atol=1e-5)


@pytest.mark.parametrize("n", [1, 4, 16, 33])
def test_dct_matrix_is_orthonormal_and_inverted_by_transpose(n: int) -> None:
    c = dct_matrix(n, dtype=DTYPE)
    torch.testing.assert_close(c @ c.T, torch.eye(n, dtype=DTYPE), rtol=0, atol=1e-12)
    x = _randn(2, n, 3)
    recovered = torch.einsum("kh,bkd->bhd", c, dct_ii(x, dim=-2))
    torch.testing.assert_close(recovered, x, rtol=0, atol=1e-12)


def test_dct_ii_is_differentiable() -> None:
    x = _randn(2, 5, 3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda inp: dct_ii(inp, dim=-2), (x,))


# ========= masked_mean ============


def test_masked_mean_without_mask_is_per_sample_mean() -> None:
    values = _randn(4, 3, 2)
    torch.testing.assert_close(masked_mean(values), values.mean(dim=(1, 2)))


def test_masked_mean_ignores_padded_steps_and_gives_zero_for_empty_samples() -> None:
    values = torch.tensor(
        [[[1.0, 3.0], [5.0, 7.0], [float("nan"), 100.0]], [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]],
        dtype=DTYPE,
    )
    valid = torch.tensor([[True, True, False], [False, False, False]])
    out = masked_mean(values, valid)
    torch.testing.assert_close(out, torch.tensor([(1 + 3 + 5 + 7) / 4, 0.0], dtype=DTYPE))


# ========= RCAF ============


def _rcaf_reference(teacher, x0, x1, t_start, span, rho, n_steps, gamma):
    """Algorithm 1 written out one sample at a time with Python-float times."""
    v_targets, xis, x_starts = [], [], []
    for b in range(x0.shape[0]):
        ts, dt = float(t_start[b]), float(span[b])
        a0, a1 = x0[b : b + 1], x1[b : b + 1]

        def call(x, t, step):
            return teacher(x, torch.tensor([t], dtype=DTYPE), torch.tensor([step], dtype=DTYPE))

        x_s = (1 - ts) * a0 + ts * a1
        v_true = a1 - a0
        v_long = call(x_s, ts, dt)
        dt_anc = rho * dt
        t1 = ts + dt_anc
        x_curr = x_s + v_true * dt_anc
        dt_s = (ts + dt - t1) / n_steps
        d_rec = torch.zeros_like(x_s)
        for i in range(1, n_steps + 1):
            v_i = call(x_curr, t1 + (i - 1) * dt_s, dt_s)
            d_rec = d_rec + v_i * dt_s
            x_curr = x_curr + v_i * dt_s
        raw = (v_long * dt - d_rec) / dt_anc - v_true
        xi = raw.clamp(-gamma, gamma)
        x_starts.append(x_s)
        v_targets.append(v_long - xi)
        xis.append(xi)
    return torch.cat(x_starts), torch.cat(v_targets), torch.cat(xis)


def _curved_teacher(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
    t_b, dt_b = t[:, None, None], dt[:, None, None]
    return -x * (1 + t_b) + 0.5 * torch.sin(3 * x) * (1 + dt_b) + 0.2 * dt_b


def test_rcaf_target_matches_appendix_closed_form() -> None:
    # A teacher that depends on dt only gives analytic v_long and D_rec.
    batch, rho, n_steps = 4, 0.2, 3
    a, b = _randn(batch, 5, 2, seed=2), _randn(batch, 5, 2, seed=3)

    def teacher(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
        return a + b * dt[:, None, None]

    x0, x1 = _randn(batch, 5, 2, seed=4), _randn(batch, 5, 2, seed=5)
    t_start = torch.tensor([0.0, 0.1, 0.3, 0.5], dtype=DTYPE)
    span = torch.tensor([1.0, 0.6, 0.4, 0.5], dtype=DTYPE)
    out = rcaf_target(
        teacher, x0, x1, t_start, span, anchor_ratio=rho, recursive_steps=n_steps, residual_clamp=1e6
    )

    dt = span[:, None, None]
    dt_sub = (1 - rho) * dt / n_steps
    v_long = a + b * dt
    d_rec = n_steps * dt_sub * (a + b * dt_sub)
    k = 1 / rho
    expected = (1 - k) * v_long + k * d_rec / dt + (x1 - x0)
    assert isinstance(out, RCAFTarget)
    torch.testing.assert_close(out.v_target, expected, rtol=0, atol=1e-10)
    torch.testing.assert_close(out.xi, v_long - expected, rtol=0, atol=1e-10)
    torch.testing.assert_close(out.x_start, (1 - t_start[:, None, None]) * x0 + t_start[:, None, None] * x1)


def test_rcaf_target_matches_loop_on_curved_teacher_without_clamp() -> None:
    x0, x1 = _randn(3, 4, 2, seed=6), _randn(3, 4, 2, seed=7)
    t_start = torch.tensor([0.05, 0.2, 0.0], dtype=DTYPE)
    span = torch.tensor([0.9, 0.5, 1.0], dtype=DTYPE)
    rho, n_steps, gamma = 0.2, 2, 1e6
    out = rcaf_target(
        _curved_teacher, x0, x1, t_start, span,
        anchor_ratio=rho, recursive_steps=n_steps, residual_clamp=gamma,
    )
    x_s, v_target, xi = _rcaf_reference(_curved_teacher, x0, x1, t_start, span, rho, n_steps, gamma)
    assert xi.abs().max() < gamma  # the clamp does not engage
    torch.testing.assert_close(out.x_start, x_s, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.v_target, v_target, rtol=0, atol=1e-10)
    torch.testing.assert_close(out.xi, xi, rtol=0, atol=1e-10)


def test_rcaf_target_clamp_bounds_xi() -> None:
    x0, x1 = _randn(3, 4, 2, seed=8), _randn(3, 4, 2, seed=9)
    t_start = torch.tensor([0.05, 0.2, 0.0], dtype=DTYPE)
    span = torch.tensor([0.9, 0.5, 1.0], dtype=DTYPE)
    rho, n_steps, gamma = 0.25, 3, 0.05
    out = rcaf_target(
        _curved_teacher, x0, x1, t_start, span,
        anchor_ratio=rho, recursive_steps=n_steps, residual_clamp=gamma,
    )
    _, v_target, xi = _rcaf_reference(_curved_teacher, x0, x1, t_start, span, rho, n_steps, gamma)
    torch.testing.assert_close(out.xi, xi, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.v_target, v_target, rtol=0, atol=1e-12)
    assert out.xi.abs().max() <= gamma
    assert (out.xi == gamma).any() and (out.xi == -gamma).any()
    v_long = _curved_teacher(out.x_start, t_start, span)
    torch.testing.assert_close(out.v_target, v_long - out.xi)


def test_rcaf_target_carries_no_gradient() -> None:
    teacher_net = torch.nn.Linear(2, 2).double()

    def teacher(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
        return teacher_net(x) * (1 + t[:, None, None])

    x0 = _randn(2, 3, 2).requires_grad_(True)
    x1 = _randn(2, 3, 2, seed=1).requires_grad_(True)
    out = rcaf_target(
        teacher, x0, x1, torch.tensor([0.1, 0.2], dtype=DTYPE), torch.tensor([0.5, 0.8], dtype=DTYPE),
        anchor_ratio=0.2, recursive_steps=2, residual_clamp=5.0,
    )
    assert not any(tensor.requires_grad for tensor in out)


def test_rcaf_target_fixed_point_for_ot_consistent_teacher_is_exact() -> None:
    # Dyadic inputs make every step exact in float64, so xi is exactly 0.
    x0 = torch.randint(-4, 5, (3, 4, 2), generator=_gen(10)).to(DTYPE)
    x1 = torch.randint(-4, 5, (3, 4, 2), generator=_gen(11)).to(DTYPE)
    v_true = x1 - x0

    def teacher(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
        return v_true

    t_start = torch.tensor([0.0, 0.25, 0.5], dtype=DTYPE)
    span = torch.tensor([1.0, 0.5, 0.5], dtype=DTYPE)
    out = rcaf_target(
        teacher, x0, x1, t_start, span, anchor_ratio=0.25, recursive_steps=2, residual_clamp=5.0
    )
    assert torch.equal(out.xi, torch.zeros_like(x0))
    assert torch.equal(out.v_target, v_true)


def test_rcaf_target_fixed_point_with_paper_defaults() -> None:
    x0, x1 = _randn(4, 16, 3, seed=12), _randn(4, 16, 3, seed=13)
    v_true = x1 - x0
    t_start = torch.rand(4, generator=_gen(14), dtype=DTYPE) * 0.5
    span = torch.full((4,), 0.5, dtype=DTYPE)
    out = rcaf_target(
        lambda x, t, dt: v_true, x0, x1, t_start, span,
        anchor_ratio=0.2, recursive_steps=2, residual_clamp=5.0,
    )
    torch.testing.assert_close(out.xi, torch.zeros_like(x0), rtol=0, atol=1e-12)
    torch.testing.assert_close(out.v_target, v_true, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"anchor_ratio": 0.0}, "anchor_ratio"),
        ({"anchor_ratio": 1.0}, "anchor_ratio"),
        ({"anchor_ratio": -0.1}, "anchor_ratio"),
        ({"recursive_steps": 0}, "recursive_steps"),
        ({"recursive_steps": 2.0}, "recursive_steps"),
        ({"residual_clamp": 0.0}, "residual_clamp"),
    ],
)
def test_rcaf_target_rejects_bad_hyperparameters(kwargs: dict, name: str) -> None:
    args = {"anchor_ratio": 0.2, "recursive_steps": 2, "residual_clamp": 5.0} | kwargs
    x = _randn(2, 3, 2)
    t = torch.tensor([0.1, 0.2], dtype=DTYPE)
    with pytest.raises(ValueError, match=name):
        rcaf_target(lambda x, t, dt: x, x, x, t, t, **args)


@pytest.mark.parametrize(
    ("t_start", "span", "name"),
    [
        ([0.1, 0.2], [0.5, 0.0], "span"),
        ([0.6, 0.2], [0.5, 0.5], r"t_start \+ span"),
        ([0.1, 0.2, 0.3], [0.5, 0.5, 0.5], "t_start"),
    ],
)
def test_rcaf_target_rejects_bad_times(t_start: list[float], span: list[float], name: str) -> None:
    x = _randn(2, 3, 2)
    with pytest.raises(ValueError, match=name):
        rcaf_target(
            lambda x, t, dt: x, x, x, torch.tensor(t_start, dtype=DTYPE), torch.tensor(span, dtype=DTYPE),
            anchor_ratio=0.2, recursive_steps=2, residual_clamp=5.0,
        )


def test_rcaf_target_rejects_mismatched_shapes() -> None:
    t = torch.tensor([0.1, 0.2], dtype=DTYPE)
    with pytest.raises(ValueError, match="x1"):
        rcaf_target(
            lambda x, t, dt: x, _randn(2, 3, 2), _randn(2, 4, 2), t, t,
            anchor_ratio=0.2, recursive_steps=2, residual_clamp=5.0,
        )


def test_rcaf_and_flow_matching_losses_are_masked_mse() -> None:
    v_pred, v_target = _randn(3, 4, 2), _randn(3, 4, 2, seed=1)
    torch.testing.assert_close(rcaf_loss(v_pred, v_target), F.mse_loss(v_pred, v_target))
    torch.testing.assert_close(flow_matching_loss(v_pred, v_target), F.mse_loss(v_pred, v_target))
    valid = torch.ones(3, 4, dtype=torch.bool)
    valid[:, 3] = False
    expected = F.mse_loss(v_pred[:, :3], v_target[:, :3])
    torch.testing.assert_close(rcaf_loss(v_pred, v_target, valid), expected)
    torch.testing.assert_close(flow_matching_loss(v_pred, v_target, valid), expected)


def test_rcaf_loss_l1_is_the_masked_absolute_error_and_picks_a_mode_where_l2_blends() -> None:
    v_pred, v_target = _randn(3, 4, 2), _randn(3, 4, 2, seed=1)
    torch.testing.assert_close(rcaf_loss(v_pred, v_target, distance="l1"), F.l1_loss(v_pred, v_target))
    valid = torch.ones(3, 4, dtype=torch.bool)
    valid[:, 3] = False
    expected = F.l1_loss(v_pred[:, :3], v_target[:, :3])
    torch.testing.assert_close(rcaf_loss(v_pred, v_target, valid, distance="l1"), expected)
    # One prediction fitted to targets that split 60 / 40 between two modes (+1 / -1), as a student that
    # cannot resolve where a flow map jumps: squared error lands on the blend 0.2, absolute error on +1.
    targets = torch.cat([torch.ones(6, 1, 1), -torch.ones(4, 1, 1)])
    fitted = {}
    for distance in ("l2", "l1"):
        pred = torch.zeros(1, 1, 1, requires_grad=True)
        opt = torch.optim.SGD([pred], lr=0.05)
        for _ in range(400):
            opt.zero_grad()
            rcaf_loss(pred.expand_as(targets), targets, distance=distance).backward()
            opt.step()
        fitted[distance] = pred.item()
    assert fitted["l2"] == pytest.approx(0.2, abs=0.02)
    assert fitted["l1"] == pytest.approx(1.0, abs=0.06)
    with pytest.raises(ValueError, match="distance must be one of"):
        rcaf_loss(v_pred, v_target, distance="huber")


# ========= DTFC ============


def test_dtfc_loss_hand_computed_case() -> None:
    # B=1, H=2, D=1: diff = v_a - v_b = [3, 1].
    v_a = torch.tensor([[[4.0], [2.0]]], dtype=DTYPE)
    v_b = torch.tensor([[[1.0], [1.0]]], dtype=DTYPE)
    t_a, t_b = torch.tensor([0.2], dtype=DTYPE), torch.tensor([0.9], dtype=DTYPE)
    alpha, sigma, eps = 2.0, 0.5, 1e-8
    # Orthonormal DCT-II of [3, 1] with H=2: [(3 + 1) / sqrt 2, (3 - 1) / sqrt 2].
    e0, e1 = 4 / math.sqrt(2), 2 / math.sqrt(2)
    focal0 = (1 + e0 / (e0 + eps)) ** alpha  # ~ 4
    focal1 = (1 + e1 / (e0 + eps)) ** alpha  # ~ 2.25
    # f = [0, 1]; band 0 is closest to t_a = 0.2, band 1 to t_b = 0.9.
    mask0 = max(math.exp(-((0 - 0.2) ** 2) / (2 * sigma**2)), math.exp(-((0 - 0.9) ** 2) / (2 * sigma**2)))
    mask1 = max(math.exp(-((1 - 0.2) ** 2) / (2 * sigma**2)), math.exp(-((1 - 0.9) ** 2) / (2 * sigma**2)))
    assert mask0 == pytest.approx(math.exp(-0.08)) and mask1 == pytest.approx(math.exp(-0.02))
    w0, w1 = focal0 * mask0, focal1 * mask1
    w_mean = (w0 + w1) / 2
    expected = (w0 / w_mean * e0**2 + w1 / w_mean * e1**2) / 2
    loss = dtfc_loss(v_a, v_b, t_a, t_b, focal_alpha=alpha, mask_sigma=sigma, eps=eps)
    assert loss.item() == pytest.approx(expected, rel=1e-12)
    # Same number with eps dropped: (8 w0 + 2 w1) / (w0 + w1) with w0 = 4 e^-0.08, w1 = 2.25 e^-0.02.
    w0_approx, w1_approx = 4 * math.exp(-0.08), 2.25 * math.exp(-0.02)
    assert loss.item() == pytest.approx((8 * w0_approx + 2 * w1_approx) / (w0_approx + w1_approx), rel=1e-6)


def test_dtfc_loss_squares_the_mean_absolute_error_as_in_algorithm_2() -> None:
    # H=1: one band, weight 1, DCT is the identity; diff = [3, -1] over D=2.
    # Algorithm 2 gives (mean |diff|)^2 = 4; the mean of squares of Eq. 10 would give 5.
    v_a = torch.tensor([[[3.0, -1.0]]], dtype=DTYPE)
    t = torch.tensor([0.5], dtype=DTYPE)
    loss = dtfc_loss(v_a, torch.zeros_like(v_a), t, t, focal_alpha=2.0, mask_sigma=0.3)
    assert loss.item() == pytest.approx(4.0, rel=1e-12)


def test_dtfc_loss_is_zero_for_identical_inputs() -> None:
    v = _randn(3, 16, 4).requires_grad_(True)
    t_a, t_b = torch.tensor([0.0, 0.5, 1.0], dtype=DTYPE), torch.tensor([0.3, 0.9, 0.1], dtype=DTYPE)
    loss = dtfc_loss(v, v.detach().clone(), t_a, t_b, focal_alpha=2.0, mask_sigma=0.3)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.isfinite(v.grad).all() and (v.grad == 0).all()


def test_dtfc_loss_is_finite_for_a_tiny_mask_bandwidth() -> None:
    v_a, v_b = _randn(2, 2, 3), _randn(2, 2, 3, seed=1)
    t = torch.tensor([0.5, 0.5], dtype=DTYPE)
    loss = dtfc_loss(v_a, v_b, t, t, focal_alpha=2.0, mask_sigma=1e-3)
    assert torch.isfinite(loss) and loss > 0


def _dtfc_weights_reference(
    v_a: Tensor, v_b: Tensor, t_a: Tensor, t_b: Tensor, alpha: float, sigma: float
) -> Tensor:
    """The normalised DTFC weights of Algorithm 2, written out independently of the module."""
    e_abs = dct_ii(v_a - v_b, dim=-2).abs().mean(-1)
    horizon = v_a.shape[1]
    freq = torch.arange(horizon, dtype=DTYPE) / (horizon - 1)
    focal = (1 + e_abs / (e_abs.amax(1, keepdim=True) + 1e-8)) ** alpha
    mask = torch.maximum(
        torch.exp(-(freq[None] - t_a[:, None]) ** 2 / (2 * sigma**2)),
        torch.exp(-(freq[None] - t_b[:, None]) ** 2 / (2 * sigma**2)),
    )
    w = focal * mask
    return w / w.mean(1, keepdim=True)


def test_dtfc_loss_gradient_treats_weights_as_constants() -> None:
    v_a = _randn(2, 6, 3).requires_grad_(True)
    v_b = _randn(2, 6, 3, seed=1).requires_grad_(True)
    t_a, t_b = torch.tensor([0.1, 0.7], dtype=DTYPE), torch.tensor([0.4, 0.95], dtype=DTYPE)
    alpha, sigma = 2.0, 0.3

    loss = dtfc_loss(v_a, v_b, t_a, t_b, focal_alpha=alpha, mask_sigma=sigma)
    grad_a, grad_b = torch.autograd.grad(loss, (v_a, v_b))

    def reference(weights_constant: bool) -> tuple[Tensor, Tensor]:
        w = _dtfc_weights_reference(v_a, v_b, t_a, t_b, alpha, sigma)
        if weights_constant:
            w = w.detach()
        e_abs = dct_ii(v_a - v_b, dim=-2).abs().mean(-1)
        ref_loss = (w * e_abs.square()).mean()
        torch.testing.assert_close(ref_loss, loss)
        return torch.autograd.grad(ref_loss, (v_a, v_b))

    const_a, const_b = reference(weights_constant=True)
    torch.testing.assert_close(grad_a, const_a)
    torch.testing.assert_close(grad_b, const_b)
    # The check has teeth: letting the gradient through the weights changes it.
    live_a, _ = reference(weights_constant=False)
    assert not torch.allclose(grad_a, live_a)


def test_dtfc_loss_ignores_padded_steps() -> None:
    v_a, v_b = _randn(2, 5, 3), _randn(2, 5, 3, seed=1)
    t_a, t_b = torch.tensor([0.2, 0.6], dtype=DTYPE), torch.tensor([0.8, 0.1], dtype=DTYPE)
    valid = torch.ones(2, 5, dtype=torch.bool)
    valid[0, 3:] = False
    valid[1, 4] = False
    kwargs = {"focal_alpha": 2.0, "mask_sigma": 0.3, "valid": valid}

    perturbed = v_a.clone()
    perturbed[~valid] += 100.0
    perturbed.requires_grad_(True)
    loss = dtfc_loss(v_a, v_b, t_a, t_b, **kwargs)
    loss_perturbed = dtfc_loss(perturbed, v_b, t_a, t_b, **kwargs)
    torch.testing.assert_close(loss_perturbed, loss, rtol=0, atol=1e-12)
    (grad,) = torch.autograd.grad(loss_perturbed, perturbed)
    assert (grad[~valid] == 0).all() and (grad[valid] != 0).any()


@pytest.mark.parametrize(
    ("kwargs", "name"), [({"focal_alpha": -1.0}, "focal_alpha"), ({"mask_sigma": 0.0}, "mask_sigma")]
)
def test_dtfc_loss_rejects_bad_hyperparameters(kwargs: dict, name: str) -> None:
    v = _randn(2, 4, 3)
    t = torch.tensor([0.1, 0.2], dtype=DTYPE)
    with pytest.raises(ValueError, match=name):
        dtfc_loss(v, v, t, t, **({"focal_alpha": 2.0, "mask_sigma": 0.3} | kwargs))


def test_dtfc_loss_rejects_bad_shapes() -> None:
    v = _randn(2, 4, 3)
    t = torch.tensor([0.1, 0.2], dtype=DTYPE)
    with pytest.raises(ValueError, match="v_b"):
        dtfc_loss(v, v[:, :3], t, t, focal_alpha=2.0, mask_sigma=0.3)
    with pytest.raises(ValueError, match="t_b"):
        dtfc_loss(v, v, t, t[:1], focal_alpha=2.0, mask_sigma=0.3)


# ========= spectral diagnostic ============


def test_spectral_relative_error_is_zero_for_a_perfect_prediction() -> None:
    v = _randn(3, 16, 4)
    low, high = spectral_relative_error(v, v.clone())
    assert low.item() == 0.0 and high.item() == 0.0


def test_spectral_relative_error_high_band_reacts_to_high_frequency_noise() -> None:
    v_target = _randn(3, 16, 4)
    steps = torch.arange(16, dtype=DTYPE)
    # DCT-II basis vector of band 13: a fast oscillation confined to the high half of the bands.
    wiggle = 0.3 * torch.cos(math.pi * (2 * steps + 1) * 13 / 32)[None, :, None]
    low, high = spectral_relative_error(v_target + wiggle, v_target)
    assert high > 0.1 and low < 1e-12
    # A slow drift (band 1) moves the low half instead.
    drift = 0.3 * torch.cos(math.pi * (2 * steps + 1) * 1 / 32)[None, :, None]
    low, high = spectral_relative_error(v_target + drift, v_target)
    assert low > 0.1 and high < 1e-12


def test_spectral_relative_error_single_step_horizon_has_empty_high_band() -> None:
    v_pred = _randn(3, 1, 4, seed=1).requires_grad_(True)
    low, high = spectral_relative_error(v_pred, _randn(3, 1, 4))
    assert high.item() == 0.0 and low.item() > 0.0
    assert not low.requires_grad and not high.requires_grad


# ========= CFM ============


def _cfm_hand_case() -> tuple[Tensor, Tensor]:
    # B=3, H=1, D=2.
    v_pred = torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]], [[1.0, 1.0]]], dtype=DTYPE)
    v_target = torch.tensor([[[1.0, 1.0]], [[0.0, 0.0]], [[3.0, 1.0]]], dtype=DTYPE)
    return v_pred, v_target


def test_cfm_terms_hand_computed_case() -> None:
    v_pred, v_target = _cfm_hand_case()
    l_pos, l_neg = cfm_terms(v_pred, v_target)
    # L_pos_i = mean_d (p_i - q_i)^2.
    torch.testing.assert_close(l_pos, torch.tensor([(0 + 1) / 2, (0 + 4) / 2, (4 + 0) / 2], dtype=DTYPE))
    # roll(1): sample i's negative is the target of sample i-1: q2, q0, q1.
    expected_neg = [((1 - 3) ** 2 + (0 - 1) ** 2) / 2, ((0 - 1) ** 2 + (2 - 1) ** 2) / 2, (1 + 1) / 2]
    torch.testing.assert_close(l_neg, torch.tensor(expected_neg, dtype=DTYPE))


def test_cfm_loss_hand_computed_case() -> None:
    v_pred, v_target = _cfm_hand_case()
    # L_pos = [0.5, 2, 2], L_neg = [2.5, 1, 1]; hinge relu(2 - L_neg) = [0, 1, 1].
    loss = cfm_loss(v_pred, v_target, margin=2.0, weight=0.5)
    assert loss.item() == pytest.approx((0.5 + 0.0 + 2 + 0.5 * 1 + 2 + 0.5 * 1) / 3, rel=1e-12)


def test_cfm_loss_hinge_is_inactive_for_far_negatives() -> None:
    v_target = _randn(4, 3, 2) + 100.0 * torch.arange(4, dtype=DTYPE)[:, None, None]
    v_pred = v_target + 0.1 * _randn(4, 3, 2, seed=1)
    loss = cfm_loss(v_pred, v_target, margin=0.4, weight=0.1)
    torch.testing.assert_close(loss, cfm_terms(v_pred, v_target)[0].mean())
    torch.testing.assert_close(loss, flow_matching_loss(v_pred, v_target))


def test_cfm_loss_rejects_a_batch_of_one() -> None:
    v = _randn(1, 3, 2)
    with pytest.raises(ValueError, match="at least 2|>= 2"):
        cfm_loss(v, v, margin=0.4, weight=0.1)


@pytest.mark.parametrize(("kwargs", "name"), [({"margin": -0.1}, "margin"), ({"weight": -1.0}, "weight")])
def test_cfm_loss_rejects_bad_hyperparameters(kwargs: dict, name: str) -> None:
    v = _randn(2, 3, 2)
    with pytest.raises(ValueError, match=name):
        cfm_loss(v, v, **({"margin": 0.4, "weight": 0.1} | kwargs))


def test_cfm_loss_excludes_padded_steps() -> None:
    v_pred, v_target = _randn(3, 4, 2), _randn(3, 4, 2, seed=1)
    valid = torch.ones(3, 4, dtype=torch.bool)
    valid[1, 2:] = False
    perturbed = v_pred.clone()
    perturbed[~valid] -= 50.0
    kwargs = {"margin": 5.0, "weight": 0.5, "valid": valid}
    torch.testing.assert_close(cfm_loss(perturbed, v_target, **kwargs), cfm_loss(v_pred, v_target, **kwargs))
    l_pos, l_neg = cfm_terms(v_pred, v_target, valid)
    torch.testing.assert_close(l_pos[1], F.mse_loss(v_pred[1, :2], v_target[1, :2]))
    # Sample 2's negative is sample 1, padded from step 2: only steps 0-1 count.
    torch.testing.assert_close(l_neg[2], F.mse_loss(v_pred[2, :2], v_target[1, :2]))
    torch.testing.assert_close(l_neg[0], F.mse_loss(v_pred[0], v_target[2]))


# ========= ManiFlow baseline ============


def test_maniflow_target_matches_hand_formula() -> None:
    def teacher(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
        return 2.0 * x * t[:, None, None] - dt[:, None, None]

    x0, x1 = _randn(3, 4, 2), _randn(3, 4, 2, seed=1)
    t = torch.tensor([0.0, 0.4, 0.9], dtype=DTYPE)
    dt = torch.tensor([0.1, 0.25, 0.5], dtype=DTYPE)
    x_t, v_target = maniflow_target(teacher, x0, x1, t, dt)
    for b, (tb, dtb) in enumerate(zip(t.tolist(), dt.tolist(), strict=True)):
        t_next = min(tb + dtb, 1.0)
        xt = (1 - tb) * x0[b] + tb * x1[b]
        x_next = (1 - t_next) * x0[b] + t_next * x1[b]
        v_next = 2.0 * x_next * t_next - dtb
        torch.testing.assert_close(x_t[b], xt)
        torch.testing.assert_close(v_target[b], (x_next + (1 - t_next) * v_next - xt) / (1 - tb))
    # t + dt past 1 is clamped to the data endpoint, giving the OT velocity exactly.
    torch.testing.assert_close(v_target[2], x1[2] - x0[2])


def test_maniflow_target_carries_no_gradient_and_validates_times() -> None:
    x0 = _randn(2, 3, 2).requires_grad_(True)
    x1 = _randn(2, 3, 2, seed=1)
    dt = torch.tensor([0.1, 0.1], dtype=DTYPE)
    out = maniflow_target(lambda x, t, dt: x, x0, x1, torch.tensor([0.0, 0.5], dtype=DTYPE), dt)
    assert not any(tensor.requires_grad for tensor in out)
    with pytest.raises(ValueError, match="t must be < 1"):
        maniflow_target(lambda x, t, dt: x, x0, x1, torch.tensor([0.0, 1.0], dtype=DTYPE), dt)
    with pytest.raises(ValueError, match="dt"):
        maniflow_target(lambda x, t, dt: x, x0, x1, torch.tensor([0.0, 0.5], dtype=DTYPE), -dt)


# ========= RCAF target variants (beyond the paper) ============


def _counting(teacher):
    calls = []

    def wrapped(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
        calls.append(dt.clone())
        return teacher(x, t, dt)

    return wrapped, calls


def _variant_case():
    x0, x1 = _randn(3, 4, 2, seed=20), _randn(3, 4, 2, seed=21)
    t_start = torch.tensor([0.0, 0.2, 0.1], dtype=DTYPE)
    span = torch.tensor([1.0, 0.5, 0.7], dtype=DTYPE)
    return x0, x1, t_start, span


def _reference_variant(teacher, x0, x1, t_start, span, rho, n_steps, v_anchor, form, gamma=1e6):
    """Algorithm 1 written out per sample with a given anchor velocity."""
    out = []
    for i in range(x0.shape[0]):
        ts, dt = float(t_start[i]), float(span[i])
        xs = (1 - ts) * x0[i : i + 1] + ts * x1[i : i + 1]
        x = xs + rho * dt * v_anchor[i : i + 1]
        t, h, d_rec = ts + rho * dt, (1 - rho) * dt / n_steps, torch.zeros_like(xs)
        for _ in range(n_steps):
            step = teacher(x, torch.tensor([t], dtype=DTYPE), torch.tensor([h], dtype=DTYPE)) * h
            d_rec, x, t = d_rec + step, x + step, t + h
        if form == "direct":
            out.append(rho * v_anchor[i : i + 1] + d_rec / dt)
        else:
            v_long = teacher(xs, torch.tensor([ts], dtype=DTYPE), torch.tensor([dt], dtype=DTYPE))
            xi = torch.clamp((v_long * dt - d_rec) / (rho * dt) - v_anchor[i : i + 1], -gamma, gamma)
            out.append(v_long - xi)
    return torch.cat(out)


def test_rcaf_defaults_are_the_papers_data_anchor_and_residual_form() -> None:
    x0, x1, t_start, span = _variant_case()
    args = {"anchor_ratio": 0.2, "recursive_steps": 2, "residual_clamp": 5.0}
    default = rcaf_target(_curved_teacher, x0, x1, t_start, span, **args)
    explicit = rcaf_target(_curved_teacher, x0, x1, t_start, span, anchor="data", form="residual", **args)
    for a, b in zip(default, explicit, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(default.v_anchor, x1 - x0)


@pytest.mark.parametrize("form", ["residual", "direct"])
def test_rcaf_model_anchor_follows_the_teachers_instantaneous_velocity(form: str) -> None:
    x0, x1, t_start, span = _variant_case()
    rho, n_steps = 0.25, 3
    teacher, calls = _counting(_curved_teacher)
    out = rcaf_target(
        teacher, x0, x1, t_start, span,
        anchor_ratio=rho, recursive_steps=n_steps, residual_clamp=1e6, anchor="model", form=form,
    )
    x_s = (1 - t_start[:, None, None]) * x0 + t_start[:, None, None] * x1
    v_model = _curved_teacher(x_s, t_start, torch.zeros_like(span))
    torch.testing.assert_close(out.v_anchor, v_model, rtol=0, atol=1e-12)
    expected = _reference_variant(_curved_teacher, x0, x1, t_start, span, rho, n_steps, v_model, form)
    torch.testing.assert_close(out.v_target, expected, rtol=0, atol=1e-10)
    # One dt = 0 call for the anchor, N tail calls, and v_long in the residual form only.
    assert sum(bool((dt == 0).all()) for dt in calls) == 1
    assert len(calls) == 1 + n_steps + (form == "residual")
    assert (out.xi is None) == (form == "direct")


def test_rcaf_direct_form_with_the_data_anchor_needs_no_long_span_call() -> None:
    x0, x1, t_start, span = _variant_case()
    teacher, calls = _counting(_curved_teacher)
    out = rcaf_target(
        teacher, x0, x1, t_start, span, anchor_ratio=0.2, recursive_steps=2, residual_clamp=5.0, form="direct"
    )
    assert len(calls) == 2
    expected = _reference_variant(_curved_teacher, x0, x1, t_start, span, 0.2, 2, x1 - x0, "direct")
    torch.testing.assert_close(out.v_target, expected, rtol=0, atol=1e-10)


def test_rcaf_direct_and_unclamped_residual_forms_share_the_fixed_point() -> None:
    # For a teacher that is self-consistent (v_long dt = rho dt v_anchor + D_rec), both forms return v_long.
    x0, x1, t_start, span = _variant_case()
    c = _randn(3, 4, 2, seed=22)

    def constant(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
        return c.expand_as(x) if x.shape[0] == c.shape[0] else c[: x.shape[0]]

    for form in ("residual", "direct"):
        out = rcaf_target(
            constant, x0, x1, t_start, span,
            anchor_ratio=0.2, recursive_steps=2, residual_clamp=1e6, anchor="model", form=form,
        )
        torch.testing.assert_close(out.v_target, c, rtol=0, atol=1e-12)


def test_rcaf_instantaneous_tail_distills_the_teachers_euler_sampler() -> None:
    # With the model anchor, the direct form and an instantaneous tail, v_target * span is N + 1 Euler
    # steps (rho * span, then N of (1 - rho) * span / N) of the teacher's dt = 0 velocity field.
    x0, x1, t_start, span = _variant_case()
    rho, n_steps = 0.2, 4
    teacher, calls = _counting(_curved_teacher)
    out = rcaf_target(
        teacher, x0, x1, t_start, span, anchor_ratio=rho, recursive_steps=n_steps, residual_clamp=5.0,
        anchor="model", form="direct", tail="instantaneous",
    )
    assert len(calls) == 1 + n_steps and all(bool((dt == 0).all()) for dt in calls)
    b = lambda v: v[:, None, None]  # noqa: E731
    x = (1 - b(t_start)) * x0 + b(t_start) * x1
    x_start, t = x.clone(), t_start.clone()
    for h in [rho * span] + [(1 - rho) * span / n_steps] * n_steps:
        x, t = x + _curved_teacher(x, t, torch.zeros_like(span)) * b(h), t + h
    torch.testing.assert_close(out.v_target * b(span), x - x_start, rtol=0, atol=1e-10)
    # The span tail (the paper's) conditions the same calls on the sub-step instead.
    span_tail = rcaf_target(
        _curved_teacher, x0, x1, t_start, span, anchor_ratio=rho, recursive_steps=n_steps, residual_clamp=5.0,
        anchor="model", form="direct",
    )
    assert not torch.allclose(span_tail.v_target, out.v_target)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"anchor": "teacher"}, "anchor"),
        ({"form": "closed"}, "form"),
        ({"anchor": "scheduled"}, "anchor"),
        ({"tail": "long"}, "tail"),
    ],
)
def test_rcaf_target_rejects_unknown_variants(kwargs: dict, name: str) -> None:
    x = _randn(2, 3, 2)
    t = torch.tensor([0.1, 0.2], dtype=DTYPE)
    with pytest.raises(ValueError, match=name):
        rcaf_target(
            lambda x, t, dt: x, x, x, t, t, anchor_ratio=0.2, recursive_steps=2, residual_clamp=5.0, **kwargs
        )


# ========= energy distance =========


def _energy_by_loops(samples, reference, valid):
    """The energy distance of one group, by explicit loops over its pairs (RMS distance on real steps)."""
    real = valid.bool()

    def dist(a, b):
        return (a[real] - b[real]).square().mean().sqrt()

    m, n = len(samples), len(reference)
    cross = sum(dist(x, y) for x in samples for y in reference) / (m * n)
    within_x = sum(dist(samples[i], samples[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    within_y = sum(dist(reference[i], reference[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    return 2 * cross - within_x - within_y


def test_energy_distance_matches_its_formula_per_group_on_the_real_steps() -> None:
    g = torch.Generator().manual_seed(0)
    samples = torch.randn(3, 4, 5, 2, generator=g)
    reference = torch.randn(3, 3, 5, 2, generator=g) + 0.5
    valid = torch.ones(3, 5, dtype=torch.bool)
    valid[1, 3:] = False
    # Padded steps hold values that would dominate every distance if they counted.
    samples[1, :, 3:] = 1e6
    reference[1, :, 3:] = -1e6
    expected = torch.stack([_energy_by_loops(samples[i], reference[i], valid[i]) for i in range(3)]).mean()
    torch.testing.assert_close(energy_distance(samples, reference, valid), expected)
    # A hand case: one step, one dimension, samples {0, 2} against {1, 3}: 2 * 1.5 - 2 - 2.
    hand = energy_distance(torch.tensor([0.0, 2.0]).view(1, 2, 1, 1), torch.tensor([1.0, 3.0]).view(1, 2, 1, 1))
    torch.testing.assert_close(hand, torch.tensor(-1.0), atol=1e-5, rtol=0)


def test_energy_distance_charges_a_dropped_mode_and_a_blend_but_not_the_modes_shares() -> None:
    # The teacher's chunks for one observation: a quarter on route -1 (the minority), the rest on +1.
    g = torch.Generator().manual_seed(1)
    n = 400
    reference = torch.where(torch.arange(n) < n // 4, -1.0, 1.0).view(1, n, 1, 1) + 0.05 * torch.randn(1, n, 8, 2, generator=g)
    def route_set(share_left: float) -> Tensor:
        left = int(share_left * n)
        return torch.where(torch.arange(n) < left, -1.0, 1.0).view(1, n, 1, 1) + 0.05 * torch.randn(1, n, 8, 2, generator=g)

    matching, thinned, dropped = route_set(0.25), route_set(0.08), route_set(0.0)
    blended = 0.5 + 0.05 * torch.randn(1, n, 8, 2, generator=g)  # the routes' mean
    d = {name: energy_distance(x, reference).item() for name, x in
         {"matching": matching, "thinned": thinned, "dropped": dropped, "blended": blended}.items()}
    assert abs(d["matching"]) < 0.02
    assert d["matching"] < d["thinned"] < d["dropped"]
    assert d["blended"] > d["thinned"]


def test_energy_distance_gradient_moves_a_collapsed_set_onto_the_missing_mode() -> None:
    # Free chunks, all started on the majority route, follow the term's gradient alone.
    g = torch.Generator().manual_seed(2)
    reference = torch.tensor([-1.0, 1.0, 1.0, 1.0]).view(1, 4, 1, 1).expand(1, 4, 4, 1).clone()
    samples = (1.0 + 0.01 * torch.randn(1, 8, 4, 1, generator=g)).requires_grad_(True)
    optimiser = torch.optim.SGD([samples], lr=0.5)
    for _ in range(300):
        optimiser.zero_grad()
        energy_distance(samples, reference).backward()
        optimiser.step()
    route = samples.detach().mean(dim=(2, 3)).flatten()
    assert int((route < -0.5).sum()) == 2  # a quarter of 8, as in the reference
    assert int((route > 0.5).sum()) == 6


def test_energy_distance_force_keeps_its_size_however_close_the_sets_are() -> None:
    # Two sets that agree in distribution but not sample by sample, shrunk together by c: the value is
    # homogeneous of degree 1, so each sample's gradient does not fade as the sets draw together.
    g = torch.Generator().manual_seed(3)
    samples, reference = torch.randn(4, 2, 6, 2, generator=g), torch.randn(4, 2, 6, 2, generator=g)

    def value_and_force(scale: float) -> tuple[float, float]:
        x = (scale * samples).requires_grad_(True)
        value = energy_distance(x, scale * reference)
        value.backward()
        return value.item(), x.grad.norm().item()

    (value_far, force_far), (value_near, force_near) = value_and_force(1.0), value_and_force(0.01)
    assert value_near == pytest.approx(0.01 * value_far, rel=1e-3)
    assert force_near == pytest.approx(force_far, rel=1e-3)


def test_energy_distance_gradient_is_finite_and_bad_shapes_are_refused() -> None:
    samples = torch.randn(2, 3, 4, 2, requires_grad=True)
    reference = torch.randn(2, 2, 4, 2, requires_grad=True)
    energy_distance(samples, reference).backward()
    assert samples.grad is not None and torch.isfinite(samples.grad).all()
    # Only the constant term is computed without gradient; the cross term does carry one to the reference,
    # which the policy passes detached.
    coincident = torch.zeros(1, 2, 4, 2, requires_grad=True)
    energy_distance(coincident, torch.ones(1, 1, 4, 2)).backward()
    assert torch.isfinite(coincident.grad).all()
    with pytest.raises(ValueError, match="M >= 2"):
        energy_distance(torch.randn(2, 1, 4, 2), reference.detach())
    with pytest.raises(ValueError, match="share G, H and D"):
        energy_distance(torch.randn(3, 2, 4, 2), reference.detach())
    with pytest.raises(ValueError, match=r"\(G, M, H, D\)"):
        energy_distance(torch.randn(2, 4, 2), reference.detach())
    with pytest.raises(ValueError, match="valid must have shape"):
        energy_distance(samples.detach(), reference.detach(), valid=torch.ones(2, 3, dtype=torch.bool))
