"""The denoiser eps_theta(x_t, t, z_style) (paper section IV-C): a transformer over the 50-waypoint
trajectory, tokenised in chunks of `chunk` waypoints, conditioned through scale-shift (adaptive
layer norm, "Scale Shift" in the paper's Fig. 2) from the timestep embedding, the pooled z_style
and the style embedding, with cross-attention to z_style. adaLN-Zero initialisation (DiT, Peebles &
Xie 2023): every residual branch starts gated to zero, the output projection at zero.

One implementation for the teacher, the student and the deployable (whose precision is injected
by swapping its linear and attention-matmul modules, quant/deploy.py), in two parts:
    prep = denoiser.prepare(cond, K)      once per call: what is constant over the denoising loop
                                          (the scene / style / route conditioning, z_style's
                                          cross-attention keys and values, its mask as an additive
                                          bias), for B scenes whose K consecutive rows share them
    eps  = denoiser.step(x_t, t, prep)    per denoising step, x_t (B*K, F, 2); t (B*K,) per row
                                          (training), or one timestep for all rows (planning: the
                                          timestep embedding and adaLN modulation run once per
                                          scene, not per candidate)"""

from __future__ import annotations

import torch
from torch import nn

from teacher.attention import FeedForward, MultiHeadAttention, key_bias, sinusoidal
from teacher.config import ModelConfig


class AdaLNBlock(nn.Module):
    def __init__(self, dim: int, heads: int, kv_dim: int | None = None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.self_attn = MultiHeadAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.cross_attn = MultiHeadAttention(dim, heads, kv_dim)   # keys / values from z_style
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ff = FeedForward(dim)
        self.ada = nn.Linear(dim, 9 * dim)       # shift, scale, gate for the three branches
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, h, sc, kv, kbias, K: int):
        """h (B*K, n, D); sc = silu(c) (B, R, 1, D) with R = K (per row) or 1 (per scene)."""
        BK, n, D = h.shape
        B = BK // K
        s1, c1, g1, s2, c2, g2, s3, c3, g3 = self.ada(sc).chunk(9, dim=-1)

        def mod(hn, shift, scale):
            return (hn.view(B, K, n, D) * (1 + scale) + shift).view(BK, n, D)

        def gate(g, y):
            return (g * y.view(B, K, n, D)).view(BK, n, D)

        h = h + gate(g1, self.self_attn(mod(self.norm1(h), s1, c1)))
        h = h + gate(g2, self.cross_attn(mod(self.norm2(h), s2, c2), kv=kv, bias=kbias, groups=K))
        return h + gate(g3, self.ff(mod(self.norm3(h), s3, c3)))


class Denoiser(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D, E = cfg.den_dim, cfg.d_model          # the denoiser's width, the encoder's (z_style's)
        self.cfg = cfg
        self.chunk = cfg.chunk
        self.n_tok = cfg.future // cfg.chunk
        self.in_proj = nn.Linear(2 * cfg.chunk, D)
        self.pos = nn.Parameter(torch.randn(self.n_tok, D) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, D))
        self.z_proj = nn.Linear(E, D)
        self.style_proj = nn.Linear(E, D)
        self.route_proj = nn.Linear(E, D) if cfg.route_token else None   # the route ahead, straight into adaLN
        self.blocks = nn.ModuleList(AdaLNBlock(D, cfg.den_heads, E) for _ in range(cfg.denoiser_layers))
        self.final_norm = nn.LayerNorm(D, elementwise_affine=False)
        self.final_ada = nn.Linear(D, 2 * D)
        self.out_proj = nn.Linear(D, 2 * cfg.chunk)
        for lin in (self.final_ada, self.out_proj):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def prepare(self, cond: dict[str, torch.Tensor], K: int) -> dict:
        """What is constant over the denoising loop, for B scenes of K candidates each."""
        c = self.z_proj(cond["z_pool"]) + self.style_proj(cond["style_emb"])
        if self.route_proj is not None:
            c = c + self.route_proj(cond["route_emb"])
        # K is not stored: step reads it from the shapes (rows of x_t / scenes), so prep is tensors only
        return {"c": c, "kv": [blk.cross_attn.project_kv(cond["z"]) for blk in self.blocks],
                "key_bias": key_bias(cond["z_valid"], cond["z"].dtype)}

    def step(self, x_t: torch.Tensor, t: torch.Tensor, prep: dict) -> torch.Tensor:
        """x_t (B*K, F, 2) normalised trajectories; t (B*K,) integer timesteps, or (1,) / () one
        timestep for every row -> eps (B*K, F, 2)."""
        BK, F, _ = x_t.shape
        B, D, n = prep["c"].shape[0], self.cfg.den_dim, self.n_tok
        K = BK // B
        h = self.in_proj(x_t.reshape(BK, n, 2 * self.chunk)) + self.pos
        temb = self.t_mlp(sinusoidal(t.reshape(-1), D))                            # (B*K or 1, D)
        rows = K if temb.shape[0] == BK else 1
        c = temb.view(-1, rows, D) + prep["c"][:, None]                            # (B, rows, D)
        sc = nn.functional.silu(c)[:, :, None]                                     # (B, rows, 1, D)
        for blk, kv in zip(self.blocks, prep["kv"]):
            h = blk(h, sc, kv, prep["key_bias"], K)
        shift, scale = self.final_ada(sc).chunk(2, dim=-1)
        h = (self.final_norm(h).view(B, K, n, D) * (1 + scale) + shift).view(BK, n, D)
        return self.out_proj(h).reshape(BK, F, 2)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: dict[str, torch.Tensor]) -> torch.Tensor:
        """eps for x_t (B, F, 2) at t (B,), one row per scene of cond."""
        return self.step(x_t, t, self.prepare(cond, 1))
