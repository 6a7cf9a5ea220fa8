"""DiTX: the diffusion-transformer backbone that predicts the action-chunk velocity v(x_t, t, dt, c).

Tokens are the noisy action chunk's H steps (with learned positions). Each block applies
self-attention over the chunk, cross-attention to the observation tokens, and an MLP; the flow time
t and the span dt modulate every sub-layer through adaLN-Zero (a shift, a scale and a gate per
sub-layer, all initialised to zero so each block starts as the identity). The output head is
zero-initialised too, so an untrained DiTX predicts zero velocity.

The modulation is a function of (t, dt) and the weights only (`DiTX.modulation`), so a caller that queries
one (t, dt) many times, as 1-NFE acting does at (0, 1), can compute it once and pass it to `forward`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def sinusoidal_embedding(x: Tensor, dim: int, scale: float = 1000.0, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal features of a scalar per sample, shape (B,) -> (B, dim).

    Times in [0, 1] are scaled by `scale` first so that the lowest frequencies still resolve 1e-3 steps.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    args = (x.float() * scale)[:, None] * freqs[None, :]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class TimeEmbedding(nn.Module):
    """Sinusoidal embedding followed by a two-layer MLP, for the flow time t or the span dt."""

    def __init__(self, embed_dim: int, dim_model: int):
        super().__init__()
        self.embed_dim = embed_dim
        self.mlp = nn.Sequential(nn.Linear(embed_dim, dim_model), nn.SiLU(), nn.Linear(dim_model, dim_model))

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(sinusoidal_embedding(x, self.embed_dim))


class Attention(nn.Module):
    """Multi-head attention (self- or cross-) on scaled-dot-product attention."""

    def __init__(self, dim_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.q = nn.Linear(dim_model, dim_model)
        self.kv = nn.Linear(dim_model, 2 * dim_model)
        self.out = nn.Linear(dim_model, dim_model)

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.n_heads, d // self.n_heads).transpose(1, 2)
        k, v = self.kv(context).view(b, context.shape[1], 2, self.n_heads, d // self.n_heads).unbind(2)
        k, v = k.transpose(1, 2), v.transpose(1, 2)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


class DiTXModulation(NamedTuple):
    """Everything DiTX derives from (t, dt) alone: each block's adaLN-Zero vectors (shift, scale, gate for
    self-attention, cross-attention and MLP: nine tensors) and the output layer's (shift, scale), each
    (B, dim_model)."""

    blocks: tuple[tuple[Tensor, ...], ...]
    out: tuple[Tensor, Tensor]


class DiTXBlock(nn.Module):
    """One DiTX block: adaLN-Zero-modulated self-attention, cross-attention and MLP."""

    def __init__(self, dim_model: int, n_heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm_sa = nn.LayerNorm(dim_model, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(dim_model, n_heads, dropout)
        self.norm_ca = nn.LayerNorm(dim_model, elementwise_affine=False, eps=1e-6)
        self.cross_attn = Attention(dim_model, n_heads, dropout)
        self.norm_mlp = nn.LayerNorm(dim_model, elementwise_affine=False, eps=1e-6)
        hidden = int(dim_model * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(dim_model, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(hidden, dim_model)
        )
        # shift, scale, gate for each of the three sub-layers.
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim_model, 9 * dim_model))
        nn.init.zeros_(self.adaln[-1].weight)
        nn.init.zeros_(self.adaln[-1].bias)

    def modulation(self, time: Tensor) -> tuple[Tensor, ...]:
        """The block's nine adaLN-Zero vectors, each (B, dim), from the time embedding (B, dim)."""
        return self.adaln(time).chunk(9, dim=-1)

    def forward(self, x: Tensor, cond: Tensor, modulation: tuple[Tensor, ...]) -> Tensor:
        (shift_sa, scale_sa, gate_sa, shift_ca, scale_ca, gate_ca, shift_mlp, scale_mlp, gate_mlp) = modulation
        h = modulate(self.norm_sa(x), shift_sa, scale_sa)
        x = x + gate_sa[:, None, :] * self.self_attn(h, h)
        h = modulate(self.norm_ca(x), shift_ca, scale_ca)
        x = x + gate_ca[:, None, :] * self.cross_attn(h, cond)
        h = modulate(self.norm_mlp(x), shift_mlp, scale_mlp)
        return x + gate_mlp[:, None, :] * self.mlp(h)


class DiTX(nn.Module):
    """Velocity network over an action chunk, conditioned on (t, dt) by adaLN-Zero and on observations
    by cross-attention.

    Args:
        action_dim: D, the size of one action.
        horizon: H, the chunk length.
        dim_model, n_layers, n_heads, mlp_ratio, dropout: transformer size.
        timestep_embed_dim: size of the sinusoidal embeddings of t and dt.

    `forward(x, t, dt, cond)` takes x (B, H, D), t and dt (B,) and observation tokens cond
    (B, L, dim_model), and returns the velocity (B, H, D). dt = 0 is the instantaneous velocity.
    `forward(..., modulation=m)` uses m = `modulation(t, dt)` computed earlier instead of computing it: the
    same tensors through the same code, so the velocity is bitwise the one `forward(x, t, dt, cond)` returns.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        dim_model: int,
        n_layers: int,
        n_heads: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        timestep_embed_dim: int = 128,
    ):
        super().__init__()
        self.action_dim = action_dim
        self.horizon = horizon
        self.action_in = nn.Linear(action_dim, dim_model)
        self.action_pos = nn.Parameter(torch.zeros(1, horizon, dim_model))
        nn.init.normal_(self.action_pos, std=0.02)
        self.t_embed = TimeEmbedding(timestep_embed_dim, dim_model)
        self.dt_embed = TimeEmbedding(timestep_embed_dim, dim_model)
        self.blocks = nn.ModuleList(
            DiTXBlock(dim_model, n_heads, mlp_ratio, dropout) for _ in range(n_layers)
        )
        self.norm_out = nn.LayerNorm(dim_model, elementwise_affine=False, eps=1e-6)
        self.adaln_out = nn.Sequential(nn.SiLU(), nn.Linear(dim_model, 2 * dim_model))
        self.head = nn.Linear(dim_model, action_dim)
        for layer in (self.adaln_out[-1], self.head):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def conditioning_modules(self) -> tuple[nn.Module, ...]:
        """The sub-modules `modulation` reads: a modulation computed earlier holds while their weights do."""
        return (self.t_embed, self.dt_embed, *(block.adaln for block in self.blocks), self.adaln_out)

    def modulation(self, t: Tensor, dt: Tensor) -> DiTXModulation:
        """The adaLN-Zero conditioning of every layer for flow times t and spans dt (B,): the time embedding
        e = MLP(sin(t)) + MLP(sin(dt)), then each block's and the output layer's Linear(SiLU(e))."""
        time = self.t_embed(t) + self.dt_embed(dt)
        return DiTXModulation(
            blocks=tuple(block.modulation(time) for block in self.blocks),
            out=self.adaln_out(time).chunk(2, dim=-1),
        )

    def forward(
        self, x: Tensor, t: Tensor, dt: Tensor, cond: Tensor, modulation: DiTXModulation | None = None
    ) -> Tensor:
        if x.ndim != 3 or x.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"DiTX expects an action chunk of shape (B, {self.horizon}, {self.action_dim}); got {tuple(x.shape)}."
            )
        b = x.shape[0]
        if t.shape != (b,) or dt.shape != (b,):
            raise ValueError(f"DiTX expects t and dt of shape ({b},); got {tuple(t.shape)} and {tuple(dt.shape)}.")
        if cond.ndim != 3 or cond.shape[0] != b:
            raise ValueError(f"DiTX expects observation tokens of shape ({b}, L, dim); got {tuple(cond.shape)}.")
        if modulation is None:
            modulation = self.modulation(t, dt)
        elif len(modulation.blocks) != len(self.blocks) or modulation.out[0].shape[0] != b:
            raise ValueError(
                f"DiTX got a modulation for {len(modulation.blocks)} blocks and batch {modulation.out[0].shape[0]}; "
                f"expected {len(self.blocks)} blocks and batch {b}."
            )
        h = self.action_in(x) + self.action_pos
        for block, block_modulation in zip(self.blocks, modulation.blocks):
            h = block(h, cond, block_modulation)
        shift, scale = modulation.out
        return self.head(modulate(self.norm_out(h), shift, scale))
