"""Multi-Source Style-Aware Encoder (paper section IV-B).

Tokens (B = batch, A = N + 1 participants with the ego as participant 0, T = history + 1 steps):

1. Agent-time tokens X (B, A, T, D) from the ego and agent histories, with an observation mask.
2. Spatio-temporal fusion, per head h:
       A_t[i, j] = exp(-gamma ||v_i - v_j||^2 + r_temporal[i, j])       (T x T, time features v)
       A_s[m, n] = sigmoid(W_s [v_m || v_n || r_emb(m, n)])              (A x A, participant features)
   fused as A_t (x) A_s over the A*T tokens. The Kronecker product is never materialised:
   (A_s (x) A_t) vec(X) = vec(A_s X A_t^T), so per head and channel the cost is A^2 T + A T^2 and
   the memory O(A^2 + T^2). Normalisation (our choice, the paper is silent): A_t is row-normalised
   (a softmax over j of the exponent), A_s is masked to valid participants and row-normalised, and
   the product is renormalised over the *observed* (participant, time) pairs:
       Y = A_s (M * V) A_t^T / (A_s M A_t^T),
   i.e. output token (n, i) is sum over observed (m, j) of w = A_s[n,m] A_t[i,j] V[m,j] / sum w:
   a proper weighting (non-negative, sums to one) that ignores unobserved steps.
3. Temporal pooling to one token per participant, then distance-aware multi-head self-attention
   with bias M_dist = -kappa * D_dist (pairwise distances at t0; infinite beyond the perception
   range), replicated over heads, invalid participants masked with -1e9 in rows and columns;
   kappa in (0, 1] (a floored sigmoid of a free parameter), initialised at 0.1, learnable (variants: uniform weights, or a
   fixed kappa without query-key scores; the paper's Table IV).
4. Lane pieces (PointNet: per-point MLP + max pool), traffic lights and the speed limit become
   tokens; the learnable style embedding e_S is added to every token; a transformer over all
   scene tokens gives z_style (B, L_feat, D) with L_feat = A + L + G + 2.
   (The paper's L_feat = N * T_pred keeps a time axis; we pool time before the scene fusion so the
   denoiser's cross-attention stays affordable. Recorded in docs/teacher.md, design choices.)
"""

from __future__ import annotations

import math

import torch
from torch import nn

from teacher.attention import NEG, FeedForward, MultiHeadAttention, TransformerLayer, sinusoidal
from teacher.config import ModelConfig

NUM_CLASSES = 4  # OBJECT_CLASSES
KAPPA_MIN = 1e-4
RHO_MAX = 20.0   # rho for kappa = 1 (the logit is infinite there; sigmoid(20) is 1 to 2e-9)


def rho_for_kappa(kappa: float) -> float:
    """The inverse of kappa = KAPPA_MIN + (1 - KAPPA_MIN) sigmoid(rho), for kappa in (KAPPA_MIN, 1]."""
    if not KAPPA_MIN < kappa <= 1:
        raise ValueError(f"kappa must be in ({KAPPA_MIN:g}, 1], got {kappa!r}")
    u = (kappa - KAPPA_MIN) / (1 - KAPPA_MIN)
    return math.log(u / (1 - u)) if u < 1 else RHO_MAX


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.GELU(), nn.Linear(h, o))


class SpatioTemporalFusion(nn.Module):
    """One A_t (x) A_s attention block over agent-time tokens (see the module docstring)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D, H = cfg.d_model, cfg.heads
        self.H, self.dh, self.T = H, D // H, cfg.encoder_steps
        self.gamma = cfg.gamma
        self.norm = nn.LayerNorm(D)
        self.t_proj = nn.Linear(D, D)           # per-head projection of time features
        self.s_left = nn.Linear(D, H)           # W_s acting on v_m ...
        self.s_right = nn.Linear(D, H)          # ... on v_n
        self.r_emb = _mlp(2, 32, H)             # ... and on r_emb((p_m - p_n) / 100), folded to H
        self.v_proj = nn.Linear(D, D)
        self.out_proj = nn.Linear(D, D)
        # (no feed-forward on the A*T tokens: it would dominate the encoder's cost; the
        # participant tokens get one after temporal pooling)
        # r_temporal: learnable per head and offset i - j, sinusoidal initialisation
        T = self.T
        off = torch.arange(-(T - 1), T, dtype=torch.float32)
        init = torch.stack([0.5 * torch.cos(math.pi * off * (h + 1) / (2 * (T - 1))) for h in range(H)])
        self.r_temporal = nn.Parameter(init)    # (H, 2T - 1)

    def attention(self, x: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor, pos: torch.Tensor):
        """Return the factors (A_t (B,H,T,T), A_s (B,H,A,A)) of the fused attention."""
        B, A, T, D = x.shape
        m = mask.float()
        # time features: masked mean over participants (fused ego and agent features)
        vt = (x * m[..., None]).sum(1) / m.sum(1).clamp(min=1)[..., None]            # (B, T, D)
        qt = self.t_proj(vt).view(B, T, self.H, self.dh).transpose(1, 2)            # (B, H, T, dh)
        d2 = (qt[:, :, :, None, :] - qt[:, :, None, :, :]).pow(2).sum(-1)           # (B, H, T, T)
        idx = torch.arange(T, device=x.device)
        rel = self.r_temporal[:, (idx[:, None] - idx[None, :]) + T - 1]              # (H, T, T)
        a_t = torch.softmax(-self.gamma * d2 + rel, dim=-1)                          # rows sum to 1
        # participant features: masked mean over time
        vs = (x * m[..., None]).sum(2) / m.sum(2).clamp(min=1)[..., None]            # (B, A, D)
        logits = (self.s_left(vs)[:, :, None, :] + self.s_right(vs)[:, None, :, :]
                  + self.r_emb((pos[:, :, None, :] - pos[:, None, :, :]) / 100.0))  # (B, A, A, H)
        a_s = torch.sigmoid(logits).permute(0, 3, 1, 2) * valid[:, None, None, :].float()
        a_s = a_s / a_s.sum(-1, keepdim=True).clamp(min=1e-6)                        # (B, H, A, A)
        return a_t, a_s

    def forward(self, x, mask, valid, pos):
        B, A, T, D = x.shape
        h = self.norm(x)
        a_t, a_s = self.attention(h, mask, valid, pos)
        v = self.v_proj(h).view(B, A, T, self.H, self.dh).permute(0, 3, 1, 2, 4)    # (B, H, A, T, dh)
        m = mask.float()[:, None, :, :, None].expand(-1, self.H, -1, -1, -1)        # (B, H, A, T, 1)
        # Y = A_s (M V) A_t^T and Z = A_s M A_t^T via the Kronecker identity
        # ((A_s (x) A_t) vec(X) = vec(A_s X A_t^T)): two small matmuls, no (A T)^2 matrix.
        mv = torch.cat([v * m, m], dim=-1)                                          # (B, H, A, T, dh + 1)
        s_mix = torch.matmul(a_s, mv.reshape(B, self.H, A, T * (self.dh + 1)))     # over participants m
        st = torch.matmul(a_t[:, :, None], s_mix.reshape(B, self.H, A, T, self.dh + 1))  # over times j
        y = st[..., :-1] / st[..., -1:].clamp(min=1e-6)
        y = y.permute(0, 2, 3, 1, 4).reshape(B, A, T, D)
        return x + self.out_proj(y) * mask[..., None].float()


class DistanceAwareAttention(nn.Module):
    """Self-attention over participants with M_final = -kappa D_dist (x) 1_H + mask * (-1e9)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D = cfg.d_model
        self.variant = cfg.attention
        self.range = cfg.perception_range
        # kappa = KAPPA_MIN + (1 - KAPPA_MIN) sigmoid(rho): in (0, 1] whatever rho becomes (a bare
        # sigmoid underflows to 0 in float32); fixed for the static variant (a buffer then)
        rho = rho_for_kappa(cfg.kappa_init)
        if self.variant == "learnable":
            self.rho = nn.Parameter(torch.tensor(rho))
        else:
            self.register_buffer("rho", torch.tensor(rho))
        self.norm = nn.LayerNorm(D)
        self.attn = MultiHeadAttention(D, cfg.heads)
        self.norm2 = nn.LayerNorm(D)
        self.ff = FeedForward(D)

    @property
    def kappa(self) -> torch.Tensor:
        return KAPPA_MIN + (1 - KAPPA_MIN) * torch.sigmoid(self.rho)

    def bias(self, pos: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(B, 1, A, A): -kappa * distance, NEG beyond range and in rows/columns of invalid agents."""
        dist = torch.cdist(pos, pos)                                                  # (B, A, A)
        b = -self.kappa * dist
        pair_ok = valid[:, :, None] & valid[:, None, :] & (dist <= self.range)
        return b.masked_fill(~pair_ok, NEG)[:, None]

    def forward(self, x: torch.Tensor, pos: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        bias = self.bias(pos, valid)
        h = self.norm(x)
        if self.variant == "learnable":
            out = self.attn(h, bias=bias)
        elif self.variant == "static":           # weights from the fixed distance function alone
            out = self.attn(h, bias=bias, scores_override=torch.zeros(1, 1, 1, 1, device=x.device))
        else:                                      # uniform: equal weights over valid participants
            uniform = torch.where(bias <= NEG / 2, torch.full_like(bias, NEG), torch.zeros_like(bias))
            out = self.attn(h, bias=uniform, scores_override=torch.zeros(1, 1, 1, 1, device=x.device))
        x = x + out * valid[..., None].float()
        return x + self.ff(self.norm2(x)) * valid[..., None].float()


class StyleAwareEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D = cfg.d_model
        self.cfg = cfg
        T = cfg.encoder_steps
        self.ego_in = nn.Linear(7, D)
        self.agent_in = nn.Linear(8, D)
        self.class_emb = nn.Embedding(NUM_CLASSES + 1, D)   # + ego
        self.register_buffer("time_emb", sinusoidal(torch.arange(T), D), persistent=False)
        self.st = nn.ModuleList(SpatioTemporalFusion(cfg) for _ in range(cfg.st_layers))
        self.pool = nn.Linear(2 * D, D)
        self.pool_norm = nn.LayerNorm(D)
        self.pool_ff = FeedForward(D)
        self.agent_attn = nn.ModuleList(DistanceAwareAttention(cfg) for _ in range(cfg.agent_layers))
        self.lane_point = _mlp(8, D, D)
        self.lane_out = _mlp(D + 6, D, D)
        self.light_in = _mlp(6, D, D)
        self.limit_in = _mlp(1, D, D)
        self.type_emb = nn.Embedding(6 if cfg.route_token else 5, D)   # participant, lane, light, limit, style, route
        if cfg.route_token:
            self.route_in = _mlp(2 * cfg.route_points, D, D)
        self.style_emb = nn.Embedding(3, D)                 # e_S: aggressive, normal, conservative
        self.fusion = nn.ModuleList(TransformerLayer(D, cfg.heads) for _ in range(cfg.fusion_layers))
        self.out_norm = nn.LayerNorm(D)

    def forward(self, inp: dict[str, torch.Tensor], style: torch.Tensor) -> dict[str, torch.Tensor]:
        """inp: normalised inputs (see model.Normalizer). Returns z_style (B, L, D), its validity
        mask, the pooled scene vector and the style embedding."""
        ego, agents = inp["ego_hist"], inp["agents"]                      # (B,T,7), (B,N,T,8)
        B, N, T, _ = agents.shape
        agent_mask = inp["agents_mask"]
        valid = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=ego.device), inp["agents_valid"]], 1)   # (B, A)
        mask = torch.cat([inp["ego_hist_mask"][:, None], agent_mask], 1) & valid[..., None]                 # (B, A, T)
        cls = torch.cat([torch.full((B, 1), NUM_CLASSES, dtype=torch.long, device=ego.device),
                         inp["agents_class"].long().clamp(min=0)], 1)
        x = torch.cat([self.ego_in(ego)[:, None], self.agent_in(agents)], 1)                               # (B, A, T, D)
        x = (x + self.class_emb(cls)[:, :, None] + self.time_emb[None, None]) * mask[..., None].float()
        pos = inp["pos_t0"]                                                                                # (B, A, 2) metres
        for blk in self.st:
            x = blk(x, mask, valid, pos)
        m = mask.float()[..., None]
        pooled = (x * m).sum(2) / m.sum(2).clamp(min=1)
        tok = self.pool(torch.cat([x[:, :, -1], pooled], -1))
        tok = (tok + self.pool_ff(self.pool_norm(tok))) * valid[..., None].float()                           # (B, A, D)
        for blk in self.agent_attn:
            tok = blk(tok, pos, valid)
        # lanes: PointNet over the points of each piece
        lanes = self.lane_point(inp["lanes"]).amax(2)                                                      # (B, L, D)
        lanes = self.lane_out(torch.cat([lanes, inp["lanes_attr"]], -1))
        lights = self.light_in(inp["lights"])
        limit = self.limit_in(inp["speed_limit"][:, None, None])                                           # (B, 1, D)
        e_s = self.style_emb(style.long())                                                                 # (B, D)
        te = self.type_emb.weight
        parts = [tok + te[0], lanes + te[1], lights + te[2], limit + te[3], (e_s + te[4])[:, None]]
        route = None
        if self.cfg.route_token:
            route = self.route_in(inp["route_path"].flatten(1))                                           # (B, D)
            parts.append((route + te[5])[:, None])
        tokens = torch.cat(parts, 1)
        tokens = tokens + e_s[:, None]                                   # style fused into every token
        tvalid = torch.cat([valid, inp["lanes_valid"], inp["lights_valid"],
                            torch.ones(B, len(parts) - 3, dtype=torch.bool, device=ego.device)], 1)
        for blk in self.fusion:
            tokens = blk(tokens, tvalid)
        z = self.out_norm(tokens) * tvalid[..., None].float()
        zpool = z.sum(1) / tvalid.float().sum(1, keepdim=True)
        out = {"z": z, "z_valid": tvalid, "z_pool": zpool, "style_emb": e_s}
        if route is not None:
            out["route_emb"] = route
        return out


def set_attention(encoder: StyleAwareEncoder, kappa: float | None = None, gamma: float | None = None) -> None:
    """Inference-time kappa / gamma for the Table III sweeps on a trained encoder (nothing is
    retrained): every distance-aware layer's kappa, every fusion block's gamma. ValueError for a
    kappa outside (KAPPA_MIN, 1] or a negative gamma."""
    if gamma is not None and not gamma >= 0:
        raise ValueError(f"gamma must be >= 0, got {gamma!r}")
    if kappa is not None:
        rho = rho_for_kappa(kappa)
        with torch.no_grad():
            for layer in encoder.agent_attn:
                layer.rho.fill_(rho)
    if gamma is not None:
        for blk in encoder.st:
            blk.gamma = gamma
