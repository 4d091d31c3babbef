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


class AttentionMatmul(nn.Module):
    """softmax(q k^T / sqrt(dh) + bias) v: the two attention matmuls and the softmax between them,
    one module so the deployable swaps its precision (quant/modules.py `Fp16AttentionMatmul`) the
    way it swaps a linear layer. Its module name is the policy's `<attention>.matmul` entry."""

    def __init__(self, dh: int):
        super().__init__()
        self.dh = dh

    def forward(self, q, k, v, bias=None, scores_override=None):
        if scores_override is None:
            scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.dh)   # (B, H, Lq, Lk)
        else:
            scores = scores_override.expand(q.shape[0], q.shape[1], q.shape[2], k.shape[2])
        if bias is not None:
            scores = scores + bias
        return torch.matmul(torch.softmax(scores, dim=-1), v)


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
        self.matmul = AttentionMatmul(self.dh)

    def _split(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, D) -> (B, H, L, dh)
        B, L, _ = x.shape
        return x.view(B, L, self.heads, self.dh).transpose(1, 2)

    def project_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (B, H, Lk, dh) of a context: computed once when it does not change (the
        denoiser's cross-attention to z_style over the denoising loop)."""
        return self._split(self.k_proj(context)), self._split(self.v_proj(context))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, key_valid: torch.Tensor | None = None,
                bias: torch.Tensor | None = None, scores_override: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None, groups: int = 1) -> torch.Tensor:
        """x (B*groups, Lq, D) attends to context (B, Lk, Dk) (itself when None), or to precomputed
        keys and values `kv` (project_kv) of B contexts.

        key_valid (B, Lk) bool masks keys with NEG (as an additive bias, like `bias`); bias
        (B, H or 1, Lq or 1, Lk) is added to the scaled scores; scores_override replaces q.k
        entirely (fixed-attention ablations). groups: consecutive rows of x that share one context
        (the K candidates of a scene attend to one copy of its z_style, not K copies).
        """
        q = self._split(self.q_proj(x))
        k, v = self.project_kv(x if context is None else context) if kv is None else kv
        BG, H, Lq, dh = q.shape
        if groups > 1:                                   # (B*G, H, Lq, dh) -> (B, H, G*Lq, dh)
            q = q.view(BG // groups, groups, H, Lq, dh).transpose(1, 2).reshape(BG // groups, H, groups * Lq, dh)
        if key_valid is not None:
            kb = key_bias(key_valid, q.dtype)
            bias = kb if bias is None else bias + kb
        out = self.matmul(q, k, v, bias, scores_override)
        if groups > 1:                                   # (B, H, G*Lq, dh) -> (B*G, Lq, D)
            out = out.view(BG // groups, H, groups, Lq, dh).permute(0, 2, 3, 1, 4).reshape(BG, Lq, self.dim)
        else:
            out = out.transpose(1, 2).reshape(BG, Lq, self.dim)
        return self.out_proj(out)


def key_bias(key_valid: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """(B, Lk) validity -> (B, 1, 1, Lk) additive score bias: 0 for a valid key, NEG for an invalid one."""
    return torch.zeros(key_valid.shape, dtype=dtype, device=key_valid.device).masked_fill(~key_valid, NEG)[:, None, None, :]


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
