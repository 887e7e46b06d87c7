"""Building blocks shared by the scene encoder, the state fusion, the router and the DiT experts.

Shapes: B scenes, R = 3 B rows (a scene's three styles folded into the batch), L query tokens, N memory
tokens, d = d_model, h heads, dh = d / h.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def sinusoidal_2d(height: int, width: int, dim: int, *, device: torch.device | None = None) -> torch.Tensor:
    """(height * width, dim) 2-D sinusoidal positional encoding, row-major like ``flatten(2)``.

    A quarter of the channels each carry sin(y), cos(y), sin(x), cos(x) (the 2-D extension of Vaswani et
    al.'s encoding that DETR uses). Coordinates are normalised to [0, 1] so a level's encoding does not depend
    on its resolution; frequencies are geometric from half a cycle to 16 cycles across the image.
    """
    if dim % 4:
        raise ValueError(f"dim must be a multiple of 4, got {dim}")
    quarter = dim // 4
    cycles = torch.logspace(math.log10(0.5), math.log10(16.0), quarter, device=device)  # (q,)
    ys = torch.linspace(0.0, 1.0, height, device=device)  # (H,)
    xs = torch.linspace(0.0, 1.0, width, device=device)  # (W,)
    ay = 2.0 * math.pi * ys[:, None] * cycles[None]  # (H, q)
    ax = 2.0 * math.pi * xs[:, None] * cycles[None]  # (W, q)
    pe_y = torch.cat([ay.sin(), ay.cos()], dim=-1)[:, None, :].expand(
        height, width, 2 * quarter
    )  # (H, W, d/2)
    pe_x = torch.cat([ax.sin(), ax.cos()], dim=-1)[None, :, :].expand(
        height, width, 2 * quarter
    )  # (H, W, d/2)
    return torch.cat([pe_y, pe_x], dim=-1).reshape(height * width, dim)  # (H W, d)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """(R, dim) sinusoidal embedding of integer timesteps (the DDPM/DiT frequency embedding)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]  # (R, half)
    return torch.cat([args.cos(), args.sin()], dim=-1)  # (R, dim)


class TimestepEmbedder(nn.Module):
    """Integer timestep -> (R, d): a frequency embedding through a 2-layer SiLU MLP (DiT's embedder)."""

    def __init__(self, d_model: int, freq_dim: int = 128) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_embedding(t, self.freq_dim))  # (R, d)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN: (R, L, d) normalised tokens scaled and shifted per row by (R, d) parameters."""
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


class SwiGLU(nn.Module):
    """out = W2 (SiLU(W1 x) * W3 x) (Shazeer 2020)."""

    def __init__(self, d_model: int, hidden: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.w_gate = nn.Linear(d_model, hidden)
        self.w_value = nn.Linear(d_model, hidden)
        self.w_out = nn.Linear(hidden, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.w_out(F.silu(self.w_gate(x)) * self.w_value(x)))  # (..., d)


KV = tuple[torch.Tensor, torch.Tensor]  # keys, values: (B, h, N, dh) each


class Attention(nn.Module):
    """Multi-head attention whose keys and values can be projected once and reused.

    ``project_kv(memory)`` returns the (k, v) pair; ``forward(x, kv)`` attends with it. Self-attention is
    ``forward(x, project_kv(x))``. Keeping the projection separate is what lets a scene's visual keys and
    values be computed once and shared by its three styles and every denoising step.
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0, *, zero_out: bool = False) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.dropout = dropout
        if zero_out:
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.n_heads, d // self.n_heads).transpose(1, 2)  # (B, h, N, dh)

    def project_kv(self, memory: torch.Tensor) -> KV:
        k, v = self.kv(memory).chunk(2, dim=-1)  # (B, N, d) each
        return self._heads(k), self._heads(v)  # (B, h, N, dh) each

    def forward(self, x: torch.Tensor, kv: KV) -> torch.Tensor:
        b, n, d = x.shape
        q = self._heads(self.q(x))  # (B, h, L, dh)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, kv[0], kv[1], dropout_p=p)  # (B, h, L, dh)
        return self.out(y.transpose(1, 2).reshape(b, n, d))  # (B, L, d)


def gather_kv(kv: KV, index: torch.Tensor) -> KV:
    """Per-scene (B, h, N, dh) keys and values repeated for rows: index (R,) holds each row's scene."""
    return kv[0].index_select(0, index), kv[1].index_select(0, index)  # (R, h, N, dh) each


class TransformerLayer(nn.Module):
    """Pre-norm transformer encoder layer: self-attention and a SwiGLU MLP."""

    def __init__(self, d_model: int, n_heads: int, hidden: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = Attention(d_model, n_heads, dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = SwiGLU(d_model, hidden, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)  # (R, L, d)
        x = x + self.attn(h, self.attn.project_kv(h))  # (R, L, d)
        return x + self.mlp(self.norm2(x))  # (R, L, d)
