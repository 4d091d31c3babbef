"""Multi-head attention written with explicit `nn.Linear` projections.

`nn.MultiheadAttention` takes a fused fast path in eval under no_grad that skips its sub-modules,
so a quantizer would never see those matmuls; here every projection is an `nn.Linear` and the two
attention matmuls are plain `torch.matmul` calls a dispatch-mode tracer sees.
"""

from __future__ import annotations

import math

import torch
from torch import nn

NEG = -1e9  # the paper's mask value for invalid participants (section IV-B)


class MultiHeadAttention(nn.Module):
    def __init__(self, dim: int, heads: int, kv_dim: int | None = None):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.dim, self.heads, self.dh = dim, heads, dim // heads
        kv_dim = kv_dim or dim
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(kv_dim, dim)
        self.v_proj = nn.Linear(kv_dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def _split(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, D) -> (B, H, L, dh)
        B, L, _ = x.shape
        return x.view(B, L, self.heads, self.dh).transpose(1, 2)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, key_valid: torch.Tensor | None = None,
                bias: torch.Tensor | None = None, scores_override: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, Lq, D) attends to context (B, Lk, Dk) (itself when None).

        key_valid (B, Lk) bool masks keys with NEG; bias (B, H or 1, Lq, Lk) is added to the scaled
        scores; scores_override replaces q.k entirely (fixed-attention ablations).
        """
        ctx = x if context is None else context
        q = self._split(self.q_proj(x))
        k = self._split(self.k_proj(ctx))
        v = self._split(self.v_proj(ctx))
        if scores_override is None:
            scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.dh)   # (B, H, Lq, Lk)
        else:
            scores = scores_override.expand(q.shape[0], self.heads, q.shape[2], k.shape[2])
        if bias is not None:
            scores = scores + bias
        if key_valid is not None:
            scores = scores.masked_fill(~key_valid[:, None, None, :], NEG)
        attn = torch.softmax(scores, dim=-1)
        out = torch.matmul(attn, v)                                              # (B, H, Lq, dh)
        out = out.transpose(1, 2).reshape(x.shape[0], x.shape[1], self.dim)
        return self.out_proj(out)


class FeedForward(nn.Module):
    def __init__(self, dim: int, mult: int = 4):
        super().__init__()
        self.fc1 = nn.Linear(dim, dim * mult)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(dim * mult, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class TransformerLayer(nn.Module):
    """Pre-norm self-attention + feed-forward, with a key-validity mask."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = FeedForward(dim)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), key_valid=valid)
        return x + self.ff(self.norm2(x))


def sinusoidal(positions: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of (...,) positions into (..., dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=positions.device) / half)
    ang = positions.float()[..., None] * freqs
    emb = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)
    return torch.nn.functional.pad(emb, (0, dim % 2))
