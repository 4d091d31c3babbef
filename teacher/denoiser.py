"""The denoiser eps_theta(x_t, t, z_style) (paper section IV-C): a transformer over the 50-waypoint
trajectory, tokenised in chunks of `chunk` waypoints, conditioned through scale-shift (adaptive
layer norm, "Scale Shift" in the paper's Fig. 2) from the timestep embedding, the pooled z_style
and the style embedding, with cross-attention to z_style. adaLN-Zero initialisation (DiT, Peebles &
Xie 2023): every residual branch starts gated to zero, the output projection at zero."""

from __future__ import annotations

import torch
from torch import nn

from teacher.attention import FeedForward, MultiHeadAttention, sinusoidal
from teacher.config import ModelConfig


class AdaLNBlock(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.self_attn = MultiHeadAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.cross_attn = MultiHeadAttention(dim, heads)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ff = FeedForward(dim)
        self.ada = nn.Linear(dim, 9 * dim)       # shift, scale, gate for the three branches
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x, c, z, z_valid):
        s1, c1, g1, s2, c2, g2, s3, c3, g3 = self.ada(nn.functional.silu(c))[:, None].chunk(9, dim=-1)
        x = x + g1 * self.self_attn(self.norm1(x) * (1 + c1) + s1)
        x = x + g2 * self.cross_attn(self.norm2(x) * (1 + c2) + s2, context=z, key_valid=z_valid)
        return x + g3 * self.ff(self.norm3(x) * (1 + c3) + s3)


class Denoiser(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D = cfg.d_model
        self.cfg = cfg
        self.chunk = cfg.chunk
        self.n_tok = cfg.future // cfg.chunk
        self.in_proj = nn.Linear(2 * cfg.chunk, D)
        self.pos = nn.Parameter(torch.randn(self.n_tok, D) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, D))
        self.z_proj = nn.Linear(D, D)
        self.style_proj = nn.Linear(D, D)
        self.route_proj = nn.Linear(D, D) if cfg.route_token else None   # the route ahead, straight into adaLN
        self.blocks = nn.ModuleList(AdaLNBlock(D, cfg.heads) for _ in range(cfg.denoiser_layers))
        self.final_norm = nn.LayerNorm(D, elementwise_affine=False)
        self.final_ada = nn.Linear(D, 2 * D)
        self.out_proj = nn.Linear(D, 2 * cfg.chunk)
        for lin in (self.final_ada, self.out_proj):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: dict[str, torch.Tensor]) -> torch.Tensor:
        """x_t (B, F, 2) normalised trajectory, t (B,) integer timesteps -> eps (B, F, 2)."""
        B, F, _ = x_t.shape
        h = self.in_proj(x_t.reshape(B, self.n_tok, 2 * self.chunk)) + self.pos
        c = self.t_mlp(sinusoidal(t, self.cfg.d_model)) + self.z_proj(cond["z_pool"]) + self.style_proj(cond["style_emb"])
        if self.route_proj is not None:
            c = c + self.route_proj(cond["route_emb"])
        for blk in self.blocks:
            h = blk(h, c, cond["z"], cond["z_valid"])
        shift, scale = self.final_ada(nn.functional.silu(c))[:, None].chunk(2, dim=-1)
        h = self.final_norm(h) * (1 + scale) + shift
        return self.out_proj(h).reshape(B, F, 2)
