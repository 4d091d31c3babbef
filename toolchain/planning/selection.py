"""Feasibility post-processing, cost-based selection and the safe fallback (section IV-C6).

Feasibility: each candidate is re-integrated through a kinematic bicycle model from the ego's
current state (position 0, heading 0, its speed): the speed profile is limited to [0, v_max] and to
the acceleration bounds step by step, the curvature to the steering limit and to the yaw-rate
bound at that speed; positions follow from the corrected speeds and headings. A candidate that is
not finite, or moves more than `max_correction` metres when corrected, is dropped.

Safety (toolchain/planning/safety.py): every feasible path also runs under V speed profiles
(holding speed, braking), and a candidate predicted to come into at-fault conflict (boxes,
time-to-collision, leaving the lanes, a red stop line) is removed before selection.

Selection: J_sel = eta_col C_col + eta_spd C_spd + eta_comf C_comf, argmin over the valid set;
C_col = mean over waypoints of sum_i exp(-d^2/sigma_d^2) plus a large penalty if any predicted
agent comes within `collision_radius`; C_spd = mean ((v - v_desired(k))/v_limit)^2 (the guidance's traffic-aware benchmark); C_comf = the
mean |acceleration|, |jerk| and |lateral acceleration| over the nuPlan comfort bounds. With no
valid candidate the planner returns the fallback: along the route centreline, braking behind the
nearest predicted conflict on it (safety.fallback_stop; finite and feasible by construction).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from toolchain.geometry import wrap_angle_t
from toolchain.planning.guidance import gauss, speeds
from toolchain.planning.safety import (SafetyConfig, agent_conflict, agent_distances, arclength, fallback_stop,
                                       offroad_from, red_line_crossed, retime, speed_profiles)
from toolchain.planning.scene import DT, SceneContext

SELECTION_MODES = ("cost", "base")


@dataclass(frozen=True)
class FeasibilityLimits:
    v_max: float = 35.0           # m/s
    a_max: float = 4.0            # m/s^2
    a_min: float = -8.0           # m/s^2 (emergency braking)
    kappa_max: float = 0.23       # 1/m: tan(0.6 rad) / 2.9 m wheelbase
    yaw_rate_max: float = 1.0     # rad/s
    max_correction: float = 3.0   # m: larger corrections drop the candidate

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class SelectionConfig:
    mode: str = "cost"            # cost (J_sel) | base (first valid candidate: the ablation)
    eta_col: float = 1.0
    eta_spd: float = 0.5
    eta_comf: float = 0.2
    sigma_d: float = 2.5
    collision_radius: float = 2.5  # m, centre distance counted as a collision with a predicted agent
    collision_penalty: float = 10.0
    limits: FeasibilityLimits = FeasibilityLimits()
    safety: SafetyConfig = SafetyConfig()

    def __post_init__(self):
        if self.mode not in SELECTION_MODES:
            raise ValueError(f"selection mode must be one of {SELECTION_MODES}, got {self.mode!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["limits"] = self.limits.to_dict()
        d["safety"] = self.safety.to_dict()
        return d


def make_feasible(x: torch.Tensor, v0: torch.Tensor, lim: FeasibilityLimits) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """x (M, F, 2), v0 (M,) -> (corrected (M, F, 3) with heading, valid (M,), correction (M,) metres)."""
    M, F, _ = x.shape
    finite = torch.isfinite(x).all(dim=(1, 2))
    xs = torch.where(finite[:, None, None], x, torch.zeros_like(x))
    prev = torch.cat([torch.zeros_like(xs[:, :1]), xs[:, :-1]], 1)
    seg = xs - prev
    ds = seg.norm(dim=-1)
    raw_heading = torch.atan2(seg[..., 1], seg[..., 0])
    v = ds / DT
    moving = ds > 0.02                                  # else the heading is kept
    # the speed recurrence (rate limits on the previous speed) does not depend on the heading
    vp = v0.to(x.dtype).clamp(min=0.0)
    vs = []
    for vk in v.unbind(1):
        vp = torch.minimum(torch.maximum(vk, vp + lim.a_min * DT), vp + lim.a_max * DT).clamp(0.0, lim.v_max)
        vs.append(vp)
    vc = torch.stack(vs, 1)                              # (M, F) corrected speeds
    step_len = vc * DT
    kmax = (lim.yaw_rate_max / vc.clamp(min=0.1)).clamp(max=lim.kappa_max)
    turn = kmax * step_len                               # largest heading change per step
    # the heading recurrence: towards the segment's heading when moving, limited by the curvature
    th = torch.zeros(M, dtype=x.dtype, device=x.device)
    ths = []
    for mk, hk, lk in zip(moving.unbind(1), raw_heading.unbind(1), turn.unbind(1)):
        target = torch.where(mk, hk, th)
        th = th + wrap_angle_t(target - th).clamp(min=-lk, max=lk)
        ths.append(th)
    heading = torch.stack(ths, 1)
    step = torch.stack([step_len * torch.cos(heading), step_len * torch.sin(heading)], -1)
    # positions: a sequential float sum (cumsum accumulates differently, so it would not be bit-identical)
    p = torch.zeros(M, 2, dtype=x.dtype, device=x.device)
    ps = []
    for sk in step.unbind(1):
        p = p + sk
        ps.append(p)
    out = torch.cat([torch.stack(ps, 1), heading[..., None]], -1)
    corr = (out[..., :2] - xs).norm(dim=-1).amax(-1)
    valid = finite & (corr <= lim.max_correction)
    return out, valid, torch.where(finite, corr, torch.full_like(corr, float("inf")))


def costs(traj: torch.Tensor, ctx: SceneContext, cfg: SelectionConfig, d: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """traj (B, C, F, 3) against the scenes' context (B rows) -> the three costs and J_sel (B, C);
    d: the candidates' agent_distances when already computed."""
    xy = traj[..., :2]
    d = agent_distances(traj, ctx) if d is None else d                                   # (B, C, N, F)
    near = gauss(d, cfg.sigma_d).sum(2).mean(-1)
    hit = (d.flatten(2).amin(-1) < cfg.collision_radius).to(xy.dtype)
    c_col = near + cfg.collision_penalty * hit
    v = speeds(xy)
    prev = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], -2)
    room = ((ctx.cap_x[:, None] - prev[..., 0]) / DT).clamp(min=0.0)                   # desired_speed, per candidate
    vd = torch.minimum(ctx.v_desired[:, None, None].expand_as(room), room)
    limit = ctx.speed_limit[:, None, None]
    c_spd = (((v - vd) / limit) ** 2).mean(-1)
    v_all = torch.cat([ctx.ego_speed[:, None, None].expand(*v.shape[:2], 1), v], -1)
    acc = torch.diff(v_all, dim=-1) / DT
    jerk = torch.diff(acc, dim=-1) / DT
    heading = traj[..., 2]
    yaw_rate = torch.diff(torch.cat([torch.zeros_like(heading[..., :1]), heading], -1), dim=-1) / DT
    lat = v * yaw_rate
    c_comf = acc.abs().mean(-1) / 4.0 + jerk.abs().mean(-1) / 8.37 + lat.abs().mean(-1) / 4.89
    j = cfg.eta_col * c_col + cfg.eta_spd * c_spd + cfg.eta_comf * c_comf
    return {"collision": c_col, "speed": c_spd, "comfort": c_comf, "total": j, "hit": hit}


def candidate_set(traj: torch.Tensor, valid: torch.Tensor, ctx: SceneContext, cfg: SelectionConfig):
    """The K feasible sampled paths (B, K, F, 3) -> every candidate (B, C, F, 3), C = K (1 + V):
    index v K + k is path k under speed profile v (v = 0: the sampler's own profile), and which of
    them are kinematically valid and free of predicted at-fault conflicts (B, C), which conflict,
    and their agent_distances (B, C, N, F)."""
    B, K, F, _ = traj.shape
    sc = cfg.safety
    if not sc.enabled:
        return traj, valid, torch.zeros_like(valid), agent_distances(traj, ctx)
    prof = speed_profiles(ctx.ego_speed, ctx.ego_accel, ctx.v_desired.clamp(max=cfg.limits.v_max), F, sc)
    V = prof.shape[1]
    variants = retime(traj, prof)                                                        # (B, V, K, F, 3)
    cand = torch.cat([traj[:, None], variants], 1).reshape(B, (1 + V) * K, F, 3)
    ok = valid.repeat(1, 1 + V)
    v = speeds(cand[..., :2])
    s_off = offroad_from(traj, ctx, sc).repeat(1, 1 + V)                                 # (B, C)
    reach = arclength(cand)[..., -1]
    d = agent_distances(cand, ctx)
    conflict = agent_conflict(cand, v, d, ctx, sc) | red_line_crossed(cand, ctx, sc) | (reach >= s_off)
    return cand, ok & ~conflict, conflict, d


def select(traj: torch.Tensor, valid: torch.Tensor, ctx: SceneContext, K: int,
           cfg: SelectionConfig) -> dict[str, torch.Tensor]:
    """traj (B*K, F, 3), valid (B*K,) after make_feasible -> the chosen plan per scene: the
    candidate set (candidate_set), J_sel over its conflict-free members (or the first of them:
    base mode), the fallback stop when none is left; with the candidates, costs and flags."""
    M, F, _ = traj.shape
    B = M // K
    cand, ok, conflict, d = candidate_set(traj.view(B, K, F, 3), valid.view(B, K), ctx, cfg)
    C = cand.shape[1]
    c = costs(cand, ctx, cfg, d)
    use = ok
    if cfg.safety.enabled and cfg.safety.variant_use != "all":
        sampled = (torch.arange(C, device=traj.device) < K)[None]
        own_ok = ok[:, :K]
        blocked = own_ok.any(1, keepdim=True) if cfg.safety.variant_use == "fallback" else own_ok.repeat(1, C // K)
        use = ok & (sampled | ~blocked)
    total = torch.where(use, c["total"], torch.full_like(c["total"], float("inf")))
    if cfg.mode == "cost":
        choice = total.argmin(1)
    else:  # base: the first valid candidate, no cost-based choice
        idx = torch.arange(C, device=traj.device).expand(B, C)
        choice = torch.where(use, idx, torch.full_like(idx, C)).amin(1).clamp(max=C - 1)
    any_valid = ok.any(1)
    chosen = cand.gather(1, choice[:, None, None, None].expand(B, 1, F, 3))[:, 0]
    stop, kind = fallback_stop(ctx, F, cfg.safety)
    plan = torch.where(any_valid[:, None, None], chosen, stop)
    return {"plan": plan, "choice": torch.where(any_valid, choice, torch.full_like(choice, -1)), "fallback": ~any_valid,
            "fallback_kind": torch.where(any_valid, torch.zeros_like(kind), kind),
            "sampled_empty": ~ok[:, :K].any(1), "candidates": cand, "valid": ok, "conflict": conflict, "cost": c}
