"""The DiT denoising experts: lateral experts predict (dy, dtheta) per waypoint, longitudinal ones dx.

Each expert reads the noisy trajectory (R, 8, 3) — all three normalised increment channels, so either axis
sees the other's noise level — as 8 waypoint tokens and returns an x0 prediction of its own components.

A block (DiT, Peebles & Xie 2023, with cross-attention as PixArt-alpha adds it):
    h = x + g1 * SelfAttn(mod(LN(x), b1, a1))
    h = h + g2 * (VisualCrossAttn(mod(LN(h), b2, a2)) + CondCrossAttn(mod(LN(h), b2, a2)))
    h = h + LateralFusion(LN(h), lateral hidden states)        # longitudinal experts only
    h = h + g3 * SwiGLU(mod(LN(h), b3, a3))
The nine modulation parameters (shift b, scale a, gate g for the three modulated sub-modules) come from
[s_global; t_emb] through a 2-layer SiLU MLP whose last layer is zero-initialised, so every gate is 0 and
each block is exactly the identity at initialisation. The two cross-attentions read the same modulated
query in parallel and share one gate; the lateral-fusion cross-attention has a zero-initialised output
projection, so it too starts as the identity.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

from d3moe_model.layers import KV, Attention, SwiGLU, modulate


class DiTBlock(nn.Module):
    def __init__(
        self, d_model: int, n_heads: int, hidden: int, *, dropout: float = 0.0, lateral_fusion: bool = False
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False)
        self.self_attn = Attention(d_model, n_heads, dropout)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False)
        self.visual_attn = Attention(d_model, n_heads, dropout)
        self.cond_attn = Attention(d_model, n_heads, dropout)
        self.fusion_norm: nn.Module | None = None
        self.lateral_attn: Attention | None = None
        if lateral_fusion:
            self.fusion_norm = nn.LayerNorm(d_model)
            self.lateral_attn = Attention(d_model, n_heads, dropout, zero_out=True)
        self.norm3 = nn.LayerNorm(d_model, elementwise_affine=False)
        self.mlp = SwiGLU(d_model, hidden, dropout)
        modulation = nn.Linear(d_model, 9 * d_model)
        nn.init.zeros_(modulation.weight)  # all gates 0: the block starts as the identity (DiT's adaLN-Zero)
        nn.init.zeros_(modulation.bias)
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(2 * d_model, d_model), nn.SiLU(), modulation)

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        visual_kv: KV,
        cond_tokens: torch.Tensor,
        lateral_hidden: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x (R, 8, d); c (R, 2d); visual_kv (R, h, N, dh) x2; cond_tokens (R, 2, d); lateral_hidden (R, 8, d)."""
        b1, a1, g1, b2, a2, g2, b3, a3, g3 = self.adaln(c).chunk(9, dim=-1)  # (R, d) each
        h = modulate(self.norm1(x), b1, a1)  # (R, 8, d)
        x = x + g1[:, None] * self.self_attn(h, self.self_attn.project_kv(h))  # (R, 8, d)
        h = modulate(self.norm2(x), b2, a2)  # (R, 8, d)
        cross = self.visual_attn(h, visual_kv) + self.cond_attn(h, self.cond_attn.project_kv(cond_tokens))
        x = x + g2[:, None] * cross  # (R, 8, d)
        if self.lateral_attn is not None and self.fusion_norm is not None:
            if lateral_hidden is None:
                raise ValueError("a longitudinal block needs the lateral expert's hidden states")
            x = x + self.lateral_attn(self.fusion_norm(x), self.lateral_attn.project_kv(lateral_hidden))
        h = modulate(self.norm3(x), b3, a3)  # (R, 8, d)
        return x + g3[:, None] * self.mlp(h)  # (R, 8, d)


class OutputHead(nn.Module):
    """LayerNorm and a zero-initialised linear map to the expert's components (DiT's final layer).

    A fresh expert therefore predicts x0 = 0, the training set's mean increments. (With Adam this costs one
    step: the head's first update is full-sized, and the gates learn from the second.)
    """

    def __init__(self, d_model: int, out_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.linear = nn.Linear(d_model, out_dim)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(self.norm(x))  # (R, 8, out)


class Expert(nn.Module):
    """A DiT denoiser over the 8 waypoint tokens, with an output head on each deep-supervised block."""

    def __init__(
        self,
        *,
        d_model: int,
        n_heads: int,
        hidden: int,
        n_blocks: int,
        n_waypoints: int,
        out_dim: int,
        head_blocks: tuple[int, ...],
        dropout: float = 0.0,
        lateral_fusion: bool = False,
    ) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.in_proj = nn.Linear(3, d_model)
        self.pos = nn.Parameter(torch.randn(n_waypoints, d_model) * 0.02)
        self.blocks = nn.ModuleList(
            DiTBlock(d_model, n_heads, hidden, dropout=dropout, lateral_fusion=lateral_fusion)
            for _ in range(n_blocks)
        )
        self.head_blocks = head_blocks  # indices of the blocks with an output head, ascending
        self.heads = nn.ModuleList(OutputHead(d_model, out_dim) for _ in head_blocks)

    def visual_kv(self, tokens: torch.Tensor) -> list[KV]:
        """Per block, the visual cross-attention's keys and values of (B, N, d) scene tokens."""
        return [cast(DiTBlock, blk).visual_attn.project_kv(tokens) for blk in self.blocks]  # (B, h, N, dh) x2

    def forward(
        self,
        x_t: torch.Tensor,
        c: torch.Tensor,
        visual_kv: list[KV],
        cond_tokens: torch.Tensor,
        lateral_hidden: list[torch.Tensor] | None = None,
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """x_t (R, 8, 3) -> (per-head predictions [(R, 8, out)], per-block hidden states [(R, 8, d)])."""
        x = self.in_proj(x_t) + self.pos  # (R, 8, d)
        hidden: list[torch.Tensor] = []
        preds: list[torch.Tensor] = []
        head_of = {b: i for i, b in enumerate(self.head_blocks)}
        for i, blk in enumerate(self.blocks):
            lat = lateral_hidden[i] if lateral_hidden is not None else None
            x = blk(x, c, visual_kv[i], cond_tokens, lat)  # (R, 8, d)
            hidden.append(x)
            if i in head_of:
                preds.append(self.heads[head_of[i]](x))  # (R, 8, out)
        return preds, hidden
