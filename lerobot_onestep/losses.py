"""Training targets and losses of the one-step policy, as pure functions of tensors.

Each function implements one equation or algorithm of the paper (equations numbered in the
order of their ``\\begin{equation}`` blocks: Eq. 2 ``eq:ot_path``, Eq. 3 ``eq:fm_loss``,
Eq. 5 ``eq:xi_combined``, Eq. 6 ``eq:loss_rcaf_final``, Eq. 7 ``eq:v_freq``, Eq. 8 the per-band
error ``E_abs``, Eq. 9 ``eq:w_time``, Eq. 10 ``eq:loss_dtfc``, Eq. 11 ``eq:loss_cfm``, Eq. 14 the
appendix closed form of the RCAF target).

Conventions:
    * Action chunks, velocities and noise have shape ``(B, H, D)`` (batch, horizon, action dim).
    * Flow times ``t``, spans ``dt`` have shape ``(B,)``.
    * OT path (Eq. 2): ``x_t = (1 - t) x0 + t x1``; ``t = 0`` is noise, ``t = 1`` is data, and the
      path velocity is ``v_true = x1 - x0``.
    * ``valid`` masks have shape ``(B, H)`` and are True (or 1.0) on real horizon steps and False on
      padded ones, i.e. the negation of LeRobot's ``action_is_pad``.
    * Squared distances are means over elements (the ``F.mse_loss`` convention), not sums.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

VelocityField = Callable[[Tensor, Tensor, Tensor], Tensor]
"""A velocity field ``v(x, t, dt)`` with ``x`` of shape (B, H, D) and ``t``, ``dt`` of shape (B,)."""

# Slack for `t_start + span <= 1`: spans and starts are sampled in floating point.
_TIME_TOLERANCE = 1e-6


# ========= shared helpers ============


def _per_sample(t: Tensor, like: Tensor) -> Tensor:
    """Reshape a (B,) tensor so that it broadcasts against ``like`` of shape (B, ...)."""
    return t.reshape(-1, *([1] * (like.dim() - 1)))


def _check_action_pair(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    """Raise ValueError unless ``a`` and ``b`` are (B, H, D) tensors of the same shape."""
    if a.dim() != 3:
        raise ValueError(f"{name_a} must have shape (B, H, D), got shape {tuple(a.shape)}")
    if a.shape != b.shape:
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}"
        )


def _check_times(name: str, t: Tensor, batch_size: int) -> None:
    """Raise ValueError unless ``t`` has shape (batch_size,)."""
    if t.shape != (batch_size,):
        raise ValueError(f"{name} must have shape ({batch_size},), got shape {tuple(t.shape)}")


def _check_valid(valid: Tensor | None, values: Tensor) -> None:
    """Raise ValueError unless ``valid`` is None or a (B, H) mask matching ``values`` (B, H, D)."""
    if valid is not None and valid.shape != values.shape[:2]:
        raise ValueError(
            f"valid must have shape (B, H) = {tuple(values.shape[:2])}, got shape {tuple(valid.shape)}"
        )


def _check_spans(x0: Tensor, x1: Tensor, t_start: Tensor, span: Tensor, *, allow_zero_span: bool) -> None:
    """Raise ValueError unless x0, x1 are matching (B, H, D) chunks and [t_start, t_start + span] lies in
    [0, 1] with span > 0 (or >= 0 with `allow_zero_span`), elementwise."""
    _check_action_pair("x0", x0, "x1", x1)
    _check_times("t_start", t_start, x0.shape[0])
    _check_times("span", span, x0.shape[0])
    if bool((span < 0).any()) or (not allow_zero_span and bool((span == 0).any())):
        bound = ">= 0" if allow_zero_span else "> 0"
        raise ValueError(f"span must be {bound} elementwise, got min {span.min().item()}")
    if bool((t_start < 0).any()):
        raise ValueError(f"t_start must be >= 0 elementwise, got min {t_start.min().item()}")
    if bool((t_start + span > 1.0 + _TIME_TOLERANCE).any()):
        raise ValueError(
            f"t_start + span must be <= 1 elementwise, got max {(t_start + span).max().item()}"
        )


def _apply_valid(values: Tensor, valid: Tensor | None) -> Tensor:
    """Zero the padded horizon steps of a (B, H, D) tensor (no-op when ``valid`` is None); ``valid`` of shape
    (B, 1, H) does the same for each of a (B, M, H, D) tensor's M chunks."""
    if valid is None:
        return values
    mask = valid.to(values.dtype).unsqueeze(-1)
    # `where` rather than a bare product, so that a non-finite padded value cannot leak a NaN.
    return torch.where(mask > 0, values * mask, torch.zeros_like(values))


# ========= spectral transform ============


def dct_matrix(
    n: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> Tensor:
    """Orthonormal DCT-II matrix ``C`` (n, n), the DCT operator of Eq. 7 (eq:v_freq), ``X = C @ x``.

    ``C[k, j] = s_k cos(pi (2j + 1) k / (2n))`` with ``s_0 = sqrt(1/n)`` and ``s_k = sqrt(2/n)``,
    so ``C @ C.T = I`` and the inverse transform (DCT-III) is ``C.T``. It is rebuilt on every call
    (n is the action horizon, a few dozen at most) rather than cached, which keeps it free of
    global state, traceable by ``torch.compile``, and safe to create under ``torch.inference_mode``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    # Build in float64 when asked for it, otherwise in float32 (also for half types, then cast).
    work_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    k = torch.arange(n, device=device).unsqueeze(1)
    j = torch.arange(n, device=device).unsqueeze(0)
    # Reduce the phase (2j + 1) k modulo the period 4n in exact integer arithmetic, so the cosine
    # argument stays in [0, 2 pi) and keeps full precision for any n.
    phase = ((2 * j + 1) * k) % (4 * n)
    matrix = torch.cos(phase.to(work_dtype) * (math.pi / (2 * n)))
    scale = torch.full((n, 1), math.sqrt(2.0 / n), dtype=work_dtype, device=device)
    scale[0, 0] = math.sqrt(1.0 / n)
    return (matrix * scale).to(dtype)


def dct_ii(x: Tensor, dim: int = -2) -> Tensor:
    """Orthonormal DCT-II of ``x`` along ``dim``, the DCT operator of Eq. 7 (eq:v_freq).

    Equals ``scipy.fft.dct(x, type=2, norm="ortho", axis=dim)``. Implemented as a matmul with
    ``dct_matrix`` so it is differentiable and linear: ``dct_ii(a) - dct_ii(b) == dct_ii(a - b)``.
    The default ``dim=-2`` is the horizon axis of a (B, H, D) action chunk.
    """
    n = x.shape[dim]
    matrix = dct_matrix(n, dtype=x.dtype, device=x.device)
    moved = x.movedim(dim, -1)
    return (moved @ matrix.transpose(0, 1)).movedim(-1, dim)


# ========= reductions ============


def masked_mean(values: Tensor, valid: Tensor | None = None) -> Tensor:
    """Per-sample mean of a (B, H, D) tensor over its real horizon steps, the expectation in Eq. 3, 6, 11.

    Args:
        values: (B, H, D) per-element values (e.g. squared errors).
        valid: optional (B, H) bool or float mask, True / 1.0 on real (non-padded) horizon steps.
            A float mask acts as per-step weights. None means every step is real.

    Returns:
        (B,) mean over all non-batch elements of the real steps. A sample with no real step gives
        0 rather than NaN.
    """
    if values.dim() != 3:
        raise ValueError(f"values must have shape (B, H, D), got shape {tuple(values.shape)}")
    if valid is None:
        return values.mean(dim=(1, 2))
    _check_valid(valid, values)
    weights = valid.to(values.dtype)
    total = _apply_valid(values, valid).sum(dim=(1, 2))
    count = weights.sum(dim=1) * values.shape[2]
    return total / count.clamp_min(torch.finfo(values.dtype).tiny)


# ========= Flow Matching baseline ============


def flow_matching_loss(v_pred: Tensor, v_target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Plain Flow Matching regression loss, Eq. 3 (eq:fm_loss): the baseline objective.

    ``mean_b masked_mean((v_pred - v_target)^2)`` with ``v_target = x1 - x0`` supplied by the
    caller. Returns a scalar.
    """
    _check_action_pair("v_pred", v_pred, "v_target", v_target)
    return masked_mean((v_pred - v_target).square(), valid).mean()


# ========= RCAF: Recursive Consistent Action Flow ============


RCAF_ANCHORS = ("data", "model")
"""Anchor velocities of `rcaf_target`: the paper's ``v_true`` or the teacher's ``teacher(x_s, t_s, 0)``."""
RCAF_FORMS = ("residual", "direct")
"""Forms of `rcaf_target`: the paper's ``v_long - clamp(xi)`` or the unit-gain ``rho v_anchor + D_rec / span``."""
RCAF_TAILS = ("span", "instantaneous")
"""Velocities of `rcaf_target`'s recursive tail: the paper's span-conditioned ``teacher(x, t, dt_sub)`` or
the teacher's instantaneous ``teacher(x, t, 0)``."""


class RCAFTarget(NamedTuple):
    """Output of `rcaf_target` (Algorithm 1), all detached.

    Attributes:
        x_start: (B, H, D) OT-path state ``x_s`` at ``t_start`` (Eq. 2), the student's input.
        v_target: (B, H, D) velocity target (``sg(v_long - xi)`` in the paper's residual form).
        xi: (B, H, D) clamped directional residual correction of Eq. 5, logged as a diagnostic; None in
            the direct form, which has no residual.
        v_anchor: (B, H, D) the velocity the anchor step followed (``v_true`` for the paper's anchor).
    """

    x_start: Tensor
    v_target: Tensor
    xi: Tensor | None
    v_anchor: Tensor


def rcaf_target(
    teacher: VelocityField,
    x0: Tensor,
    x1: Tensor,
    t_start: Tensor,
    span: Tensor,
    *,
    anchor_ratio: float,
    recursive_steps: int,
    residual_clamp: float,
    anchor: str = "data",
    form: str = "residual",
    tail: str = "span",
) -> RCAFTarget:
    """Build the RCAF velocity target of Algorithm 1, with ``xi`` from Eq. 5 (eq:xi_combined).

    The defaults (``anchor="data"``, ``form="residual"``) are the paper's target. Without the clamp it
    is the appendix closed form (Eq. 14), with ``k = 1 / anchor_ratio``:
    ``v_target = (1 - k) v_long + k D_rec / span + v_true``.

    Its fixed point (student = teacher, no clamp) is ``v_long span = rho span v_anchor + D_rec``. With the
    paper's anchor ``v_anchor = v_true = x1 - x0`` the tail starts from a point that carries part of that
    particular ``x1``, so at the inference query (t_s = 0, span = 1) the regression converges to the
    average over ``x1`` of the tail's endpoints: a blend of the modes of a multimodal chunk distribution
    (see ``lerobot_onestep.bench.fixed_point`` and docs/method.md). Variants (not in the paper):

    * ``anchor="model"``: the anchor step follows the teacher's instantaneous velocity
      ``teacher(x_s, t_s, 0)``, the marginal velocity the flow part trains. The tail then starts from a
      point that depends on ``x_s`` only, and the fixed point is the flow map itself (up to the
      anchor step's Euler error).
    * ``form="direct"``: ``v_target = rho v_anchor + D_rec / span``, the same fixed point with unit gain
      and no ``v_long`` call (the residual form's ``(1 - k) v_long`` term has gain ``k - 1`` on the
      teacher's own long-span error).
    * ``tail="instantaneous"``: each tail step follows ``teacher(x, t, 0)`` instead of the span-conditioned
      ``teacher(x, t, dt_sub)``. With ``anchor="model"`` and the direct form, ``v_target * span`` is then
      ``recursive_steps + 1`` Euler steps of the flow part's own velocity field: the one-step student
      distills the flow part's multi-step sampler, which is grounded in the data from the first step
      (the flow loss trains ``v(x, t, 0)`` directly), instead of bootstrapping on long spans the teacher
      has not learnt yet. Its fixed point is that Euler map, not the exact flow map.

    Args:
        teacher: EMA teacher velocity field ``v(x, t, dt)``; only called under ``torch.no_grad``.
        x0: (B, H, D) noise.
        x1: (B, H, D) expert action chunk.
        t_start: (B,) start time ``t_s``.
        span: (B,) span ``Delta t`` with ``span > 0`` and ``t_start + span <= 1``.
        anchor_ratio: rho in (0, 1): the fraction of the span covered by the anchor step.
        recursive_steps: N >= 1: teacher sub-steps over the rest of the span.
        residual_clamp: gamma > 0: elementwise bound on ``|xi|`` (residual form only).
        anchor: one of `RCAF_ANCHORS` (default "data", the paper).
        form: one of `RCAF_FORMS` (default "residual", the paper).
        tail: one of `RCAF_TAILS` (default "span", the paper).

    Returns:
        RCAFTarget(x_start, v_target, xi, v_anchor), all detached.
    """
    if not 0.0 < anchor_ratio < 1.0:
        raise ValueError(f"anchor_ratio must be in (0, 1) (exclusive), got {anchor_ratio}")
    if isinstance(recursive_steps, bool) or not isinstance(recursive_steps, int) or recursive_steps < 1:
        raise ValueError(f"recursive_steps must be an int >= 1, got {recursive_steps!r}")
    if not residual_clamp > 0.0:
        raise ValueError(f"residual_clamp must be > 0, got {residual_clamp}")
    if anchor not in RCAF_ANCHORS:
        raise ValueError(f"anchor must be one of {RCAF_ANCHORS}, got {anchor!r}")
    if form not in RCAF_FORMS:
        raise ValueError(f"form must be one of {RCAF_FORMS}, got {form!r}")
    if tail not in RCAF_TAILS:
        raise ValueError(f"tail must be one of {RCAF_TAILS}, got {tail!r}")
    _check_spans(x0, x1, t_start, span, allow_zero_span=False)

    with torch.no_grad():
        t_s = _per_sample(t_start, x0)
        dt = _per_sample(span, x0)
        x_start = (1.0 - t_s) * x0 + t_s * x1
        v_true = x1 - x0
        t_end = t_start + span

        # 1. Teacher long-term prediction over the whole span (the residual form only).
        v_long = teacher(x_start, t_start, span) if form == "residual" else None

        # 2. Anchor step: follow the anchor velocity (the paper: the OT velocity) for rho * span.
        if anchor == "data":
            v_anchor = v_true
        else:
            v_anchor = teacher(x_start, t_start, torch.zeros_like(span))
        dt_anchor = anchor_ratio * span
        t_1 = t_start + dt_anchor
        x_curr = x_start + v_anchor * _per_sample(dt_anchor, x0)

        # 3. Teacher N-step recursive tail over [t_1, t_end].
        dt_sub = (t_end - t_1) / recursive_steps
        dt_sub_b = _per_sample(dt_sub, x0)
        tail_span = dt_sub if tail == "span" else torch.zeros_like(dt_sub)
        d_rec = torch.zeros_like(x_start)
        for i in range(1, recursive_steps + 1):
            t_c = t_1 + (i - 1) * dt_sub
            step = teacher(x_curr, t_c, tail_span) * dt_sub_b
            d_rec = d_rec + step
            x_curr = x_curr + step

        # 4. The target: the paper's residual correction xi (Eq. 5), or the direct unit-gain form.
        if form == "residual":
            v_est = (v_long * dt - d_rec) / _per_sample(dt_anchor, x0)
            xi = torch.clamp(v_est - v_anchor, -residual_clamp, residual_clamp)
            v_target = v_long - xi
        else:
            xi = None
            v_target = anchor_ratio * v_anchor + d_rec / dt

    return RCAFTarget(
        x_start.detach(), v_target.detach(), None if xi is None else xi.detach(), v_anchor.detach()
    )


CONSISTENCY_DISTANCES = ("l2", "l1")
"""Distances of `rcaf_loss`: the paper's squared error, or the absolute error (not in the paper)."""


def rcaf_loss(v_pred: Tensor, v_target: Tensor, valid: Tensor | None = None, *, distance: str = "l2") -> Tensor:
    """RCAF regression loss, Eq. 6 (eq:loss_rcaf_final): student velocity vs the RCAF target.

    ``mean_b masked_mean((v_pred - v_target)^2)`` with ``v_target`` from `rcaf_target` (already
    detached), for ``distance="l2"`` (the paper). ``distance="l1"`` (not in the paper) takes
    ``|v_pred - v_target|`` instead: where the student cannot resolve a target that jumps between modes
    across noise space (the flow map of multimodal demonstrations), squared error settles on the modes'
    mean, a blend, while absolute error settles on a median, one of the modes per element (ACT's loss).
    Returns a scalar.
    """
    if distance not in CONSISTENCY_DISTANCES:
        raise ValueError(f"distance must be one of {CONSISTENCY_DISTANCES}, got {distance!r}")
    _check_action_pair("v_pred", v_pred, "v_target", v_target)
    error = v_pred - v_target
    return masked_mean(error.square() if distance == "l2" else error.abs(), valid).mean()


# ========= Energy distance: the one-step map's chunks against a reference set, per observation ==========


def energy_distance(
    samples: Tensor, reference: Tensor, valid: Tensor | None = None
) -> Tensor:
    """Energy distance between two sets of action chunks drawn for each observation (not in the paper).

    For each group g (one observation), ``samples[g]`` holds M chunks of one distribution (the student's
    one-step map from M noise draws) and ``reference[g]`` N chunks of another (the teacher's; or, N = 1, the
    observation's demonstrated chunk, where the value is the energy score, a proper scoring rule), and

        D^2 = 2 E||X - Y|| - E||X - X'|| - E||Y - Y'||       (Szekely and Rizzo's energy distance)

    with each expectation over the group's pairs, E||X - X'|| and E||Y - Y'|| over distinct pairs only (the
    unbiased U-statistic, so a single estimate can be slightly negative). ||.|| is the RMS distance over the
    chunk's real elements, a scaled Euclidean norm, so D^2 >= 0 in expectation with equality only when the two
    distributions are the same. Unlike a paired regression onto each noise draw's teacher target, it is not
    won by sending noise the student cannot place to the majority's mode: a set that drops a mode of the
    reference pays for it through the first term, a set that blends the modes through the second. Only
    ``samples`` should carry gradient; the last term is a constant that makes the value an estimate of D^2.

    Each sample's pull and push keep their size however close the two sets already are (the value is
    homogeneous of degree 1 in the chunks).

    Args:
        samples: (G, M, H, D) chunks, M >= 2 per group.
        reference: (G, N, H, D) chunks, N >= 1 per group (N >= 2 for the last term; it is 0 for N = 1).
        valid: optional (G, H) mask of the group's real horizon steps (the observation's, shared by its chunks).

    Returns:
        A scalar, the mean of the per-group estimates.
    """
    if samples.dim() != 4 or reference.dim() != 4:
        raise ValueError(
            f"samples and reference must have shape (G, M, H, D), got {tuple(samples.shape)} and "
            f"{tuple(reference.shape)}"
        )
    if samples.shape[0] != reference.shape[0] or samples.shape[2:] != reference.shape[2:]:
        raise ValueError(
            f"samples and reference must share G, H and D, got {tuple(samples.shape)} and {tuple(reference.shape)}"
        )
    if samples.shape[1] < 2:
        raise ValueError(f"samples needs M >= 2 chunks per group for E||X - X'||, got shape {tuple(samples.shape)}")
    groups, _, horizon, dim = samples.shape
    if valid is None:
        weights = samples.new_ones(groups, horizon)
    else:
        if valid.shape != (groups, horizon):
            raise ValueError(f"valid must have shape (G, H) = {(groups, horizon)}, got shape {tuple(valid.shape)}")
        weights = valid.to(samples.dtype)
    # A group's chunks share its mask, so zeroing the padded steps of each set once (the (G, 1, H) mask
    # broadcasts over the chunks) leaves only the real steps in every pairwise difference.
    samples, reference = _apply_valid(samples, weights[:, None]), _apply_valid(reference, weights[:, None])
    # Per group: the mean over its real elements of a squared difference, as an RMS distance.
    count = (weights.sum(dim=1) * dim).clamp_min(1.0)[:, None, None]

    def rms_distances(a: Tensor, b: Tensor) -> Tensor:
        """||a_i - b_j|| for every pair, ||.|| the RMS distance."""
        diff = a[:, :, None] - b[:, None, :]
        # The small constant keeps the gradient finite where two chunks coincide.
        return (diff.square().sum(dim=(-2, -1)) / count + 1e-12).sqrt()

    def mean_distinct(pairwise: Tensor) -> Tensor:
        n = pairwise.shape[1]
        if n < 2:
            return pairwise.new_zeros(groups)
        off_diagonal = ~torch.eye(n, dtype=torch.bool, device=pairwise.device)
        return pairwise[:, off_diagonal].mean(dim=1)

    cross = rms_distances(samples, reference).mean(dim=(1, 2))
    within_samples = mean_distinct(rms_distances(samples, samples))
    with torch.no_grad():
        within_reference = mean_distinct(rms_distances(reference, reference))
    return (2 * cross - within_samples - within_reference).mean()


# ========= DTFC: Dual-Timestep Frequency Consistency ============


def dtfc_loss(
    v_a: Tensor,
    v_b: Tensor,
    t_a: Tensor,
    t_b: Tensor,
    *,
    focal_alpha: float,
    mask_sigma: float,
    eps: float = 1e-8,
    valid: Tensor | None = None,
) -> Tensor:
    """Spectral consistency loss between velocities at two flow times, Algorithm 2 / Eq. 10 (eq:loss_dtfc).

    Steps, per sample, over the DCT bands ``k = 0..H-1`` of the horizon axis:
        1. ``diff_hat = DCT(v_a - v_b)`` (Eq. 7, by linearity of the DCT); with ``valid`` the
           padded steps of ``v_a - v_b`` are zeroed first, so they carry no loss and no gradient.
        2. ``E_abs[k] = mean_d |diff_hat[k, d]|`` (Eq. 8).
        3. Focal weight ``(1 + E_abs[k] / (max_j E_abs[j] + eps)) ** focal_alpha``.
        4. Dual-timestep mask (Eq. 9): ``max_{t in {t_a, t_b}} exp(-(f_k - t)^2 / (2 sigma^2))`` with
           ``f_k = k / (H - 1)`` (``f = 0`` when ``H == 1``).
        5. ``w = focal * mask``, normalised by its mean over bands: ``w_norm = w / mean_k w``.
        6. Loss ``mean_{b,k} w_norm[b, k] * E_abs[b, k] ** 2``.

    This follows Algorithm 2 where it differs from Eq. 10: Algorithm 2 returns
    ``Mean(w / Mean(w) * E_abs^2)``, the square of the per-band mean absolute error, while Eq. 10
    weights the per-band mean of squares ``mean_d diff_hat^2`` and sums over bands. The two agree
    when ``D == 1``; for ``D > 1`` the algorithm's version is never larger per band.

    The weights are constants: they are computed from a detached ``E_abs``, so the gradient
    flows only through the ``E_abs ** 2`` factor. The paper does not say whether gradients pass
    through the weights; treating them as constants keeps the focal term a re-weighting (as in
    focal-frequency losses) instead of a term the model can lower by flattening its spectrum.

    Args:
        v_a: (B, H, D) predicted velocity at ``t_a``.
        v_b: (B, H, D) predicted velocity at ``t_b``.
        t_a: (B,) flow time of ``v_a`` in [0, 1].
        t_b: (B,) flow time of ``v_b`` in [0, 1].
        focal_alpha: alpha >= 0, focal exponent (0 disables the focal weight).
        mask_sigma: sigma > 0, bandwidth of the Gaussian timestep mask.
        eps: keeps the focal ratio finite when every band has zero error.
        valid: optional (B, H) mask of real horizon steps.

    Returns:
        Scalar loss; exactly 0 when ``v_a == v_b``.
    """
    if not focal_alpha >= 0.0:
        raise ValueError(f"focal_alpha must be >= 0, got {focal_alpha}")
    if not mask_sigma > 0.0:
        raise ValueError(f"mask_sigma must be > 0, got {mask_sigma}")
    _check_action_pair("v_a", v_a, "v_b", v_b)
    batch_size, horizon, _ = v_a.shape
    _check_times("t_a", t_a, batch_size)
    _check_times("t_b", t_b, batch_size)
    _check_valid(valid, v_a)

    diff_hat = dct_ii(_apply_valid(v_a - v_b, valid), dim=-2)
    e_abs = diff_hat.abs().mean(dim=-1)  # (B, H)

    with torch.no_grad():
        e_const = e_abs.detach()
        focal = (1.0 + e_const / (e_const.amax(dim=1, keepdim=True) + eps)) ** focal_alpha

        if horizon > 1:
            freq = torch.arange(horizon, device=v_a.device, dtype=v_a.dtype) / (horizon - 1)
        else:
            freq = torch.zeros(1, device=v_a.device, dtype=v_a.dtype)
        times = torch.stack([t_a, t_b], dim=1).to(v_a.dtype)  # (B, 2)
        log_mask = (-(freq[None, :, None] - times[:, None, :]).square() / (2.0 * mask_sigma**2)).amax(dim=2)
        # w is divided by its per-sample mean below, so a per-sample factor cancels; shifting the
        # log-mask to a zero maximum avoids all bands underflowing to 0 (then 0/0) for tiny sigma.
        time_mask = torch.exp(log_mask - log_mask.amax(dim=1, keepdim=True))

        weights = focal * time_mask
        weights = weights / weights.mean(dim=1, keepdim=True)

    return (weights * e_abs.square()).mean()


def spectral_relative_error(
    v_pred: Tensor, v_target: Tensor, valid: Tensor | None = None, eps: float = 1e-8
) -> tuple[Tensor, Tensor]:
    """Low- and high-band relative spectral error: the diagnostic of appendix fig:training_curves (e-f).

    For each half of the bands (low: ``k < ceil(H / 2)``, high: the rest), with all samples and
    action dims pooled: ``||DCT(v_pred - v_target)||_2 / (||DCT(v_target)||_2 + eps)``. Padded
    steps (``valid`` False) are zeroed before the transform. Computed without gradient.

    Returns:
        (low, high) scalar tensors; ``high`` is 0 when ``H == 1`` (no high band).
    """
    _check_action_pair("v_pred", v_pred, "v_target", v_target)
    _check_valid(valid, v_pred)
    with torch.no_grad():
        err_hat = dct_ii(_apply_valid(v_pred - v_target, valid), dim=-2)
        target_hat = dct_ii(_apply_valid(v_target, valid), dim=-2)
        split = (v_pred.shape[1] + 1) // 2

        def relative(band: slice) -> Tensor:
            err = err_hat[:, band]
            if err.numel() == 0:
                return torch.zeros((), dtype=v_pred.dtype, device=v_pred.device)
            return torch.linalg.vector_norm(err) / (torch.linalg.vector_norm(target_hat[:, band]) + eps)

        return relative(slice(0, split)), relative(slice(split, None))


# ========= CFM: Contrastive Flow Matching ============


def cfm_terms(
    v_pred: Tensor,
    v_target: Tensor,
    valid: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-sample positive and negative distances of Eq. 11 (eq:loss_cfm), steps 1-3 of Algorithm 3.

    ``L_pos = masked_mean((v_pred - v_target)^2)`` and ``L_neg = masked_mean((v_pred - v_neg)^2)``.
    The paper's negatives: ``v_neg = roll(v_target, 1, dim=0)``: sample ``i`` is
    pushed away from the target of sample ``i - 1`` (in-batch cyclic negatives). That target starts
    from another, independent noise draw, so ``L_neg`` stays at about 1 per element or more whatever
    the network does, and the paper's margin 0.4 almost never engages the hinge (docs/method.md).

    A padded step counts in ``L_neg`` only where it is real in both the sample and its negative.

    Returns:
        (L_pos, L_neg), each of shape (B,).
    """
    _check_action_pair("v_pred", v_pred, "v_target", v_target)
    _check_valid(valid, v_pred)
    v_neg = v_target.roll(1, dims=0)
    if valid is None:
        valid_neg = None
    else:
        valid_f = valid.to(v_pred.dtype)
        valid_neg = valid_f * valid_f.roll(1, dims=0)
    l_pos = masked_mean((v_pred - v_target).square(), valid)
    l_neg = masked_mean((v_pred - v_neg).square(), valid_neg)
    return l_pos, l_neg


def cfm_loss(
    v_pred: Tensor,
    v_target: Tensor,
    *,
    margin: float,
    weight: float,
    valid: Tensor | None = None,
) -> Tensor:
    """Contrastive Flow Matching loss, Eq. 11 (eq:loss_cfm) / Algorithm 3.

    ``mean_b [L_pos + weight * relu(margin - L_neg)]`` with the terms of `cfm_terms`.

    Args:
        v_pred: (B, H, D) predicted velocity, B >= 2.
        v_target: (B, H, D) target velocity (``x1 - x0`` on the flow branch).
        margin: m >= 0, hinge margin on the negative distance.
        weight: lambda_CFM >= 0, weight of the repulsive term.
        valid: optional (B, H) mask of real horizon steps.

    Returns:
        Scalar loss.
    """
    if not margin >= 0.0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    if not weight >= 0.0:
        raise ValueError(f"weight must be >= 0, got {weight}")
    _check_action_pair("v_pred", v_pred, "v_target", v_target)
    if v_pred.shape[0] < 2:
        # roll(1) of a single sample is the sample itself: its "negative" would be its own target.
        raise ValueError(
            f"batch size of the flow part must be >= 2 for in-batch negatives, got {v_pred.shape[0]}"
        )
    l_pos, l_neg = cfm_terms(v_pred, v_target, valid)
    return (l_pos + weight * F.relu(margin - l_neg)).mean()


# ========= ManiFlow consistency-flow baseline ============


def maniflow_target(
    teacher: VelocityField, x0: Tensor, x1: Tensor, t: Tensor, dt: Tensor
) -> tuple[Tensor, Tensor]:
    """Consistency-flow target of ManiFlow (arXiv 2509.01819), the predecessor baseline of the paper.

    ``t_next = min(t + dt, 1)``; ``x_t`` and ``x_next`` lie on the OT path (Eq. 2); the teacher's
    one-step jump from ``x_next`` to ``t = 1`` gives the endpoint estimate
    ``x_next + (1 - t_next) * teacher(x_next, t_next, dt)``, and the target is the constant
    velocity that reaches it from ``x_t``:
    ``v_target = (x_next + (1 - t_next) * teacher(x_next, t_next, dt) - x_t) / (1 - t)``.

    Args:
        teacher: EMA teacher velocity field ``v(x, t, dt)``; only called under ``torch.no_grad``.
        x0: (B, H, D) noise.
        x1: (B, H, D) expert action chunk.
        t: (B,) flow time, ``t < 1`` (the caller samples it from {0, 0.1, ..., 0.9}).
        dt: (B,) step to the teacher's time, ``dt >= 0``.

    Returns:
        (x_t, v_target), both detached, of shape (B, H, D).
    """
    _check_action_pair("x0", x0, "x1", x1)
    _check_times("t", t, x0.shape[0])
    _check_times("dt", dt, x0.shape[0])
    if bool((t >= 1.0).any()):
        raise ValueError(f"t must be < 1 elementwise, got max {t.max().item()}")
    if bool((dt < 0).any()):
        raise ValueError(f"dt must be >= 0 elementwise, got min {dt.min().item()}")

    with torch.no_grad():
        t_next = torch.clamp(t + dt, max=1.0)
        t_b = _per_sample(t, x0)
        t_next_b = _per_sample(t_next, x0)
        x_t = (1.0 - t_b) * x0 + t_b * x1
        x_next = (1.0 - t_next_b) * x0 + t_next_b * x1
        x_end = x_next + (1.0 - t_next_b) * teacher(x_next, t_next, dt)
        v_target = (x_end - x_t) / (1.0 - t_b)
    return x_t.detach(), v_target.detach()
