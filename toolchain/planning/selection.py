"""Feasibility post-processing, cost-based selection and the safe fallback (section IV-C6).

Feasibility: each candidate is re-integrated through a kinematic bicycle model from the ego's
current state (position 0, heading 0, its speed): the speed profile is limited to [0, v_max] and to
the acceleration bounds step by step, the curvature to the steering limit and to the yaw-rate
bound at that speed; positions follow from the corrected speeds and headings. A candidate that is
not finite, or moves more than `max_correction` metres when corrected, is dropped.

Selection: J_sel = eta_col C_col + eta_spd C_spd + eta_comf C_comf, argmin over the valid set;
C_col = mean over waypoints of sum_i exp(-d^2/sigma_d^2) plus a large penalty if any predicted
agent comes within `collision_radius`; C_spd = mean ((v - v_desired(k))/v_limit)^2 (the guidance's traffic-aware benchmark); C_comf = the
mean |acceleration|, |jerk| and |lateral acceleration| over the nuPlan comfort bounds. With no
valid candidate the planner returns a controlled stop along the route (3 m/s^2, feasible by
construction), so it always returns a finite, feasible trajectory.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from toolchain.planning.guidance import agent_distances, desired_speed, speeds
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
    fallback_decel: float = 3.0   # m/s^2
    limits: FeasibilityLimits = FeasibilityLimits()

    def __post_init__(self):
        if self.mode not in SELECTION_MODES:
            raise ValueError(f"selection mode must be one of {SELECTION_MODES}, got {self.mode!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["limits"] = self.limits.to_dict()
        return d


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi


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
        th = th + _wrap(target - th).clamp(min=-lk, max=lk)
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


def costs(traj: torch.Tensor, ctx: SceneContext, cfg: SelectionConfig) -> dict[str, torch.Tensor]:
    """traj (M, F, 3) against a context repeated to M -> the three costs and J_sel (M,)."""
    xy = traj[..., :2]
    d = agent_distances(xy, ctx)
    near = torch.exp(-(d**2) / cfg.sigma_d**2).sum(1).mean(-1)
    hit = (d.flatten(1).amin(-1) < cfg.collision_radius).to(xy.dtype)
    c_col = near + cfg.collision_penalty * hit
    v = speeds(xy)
    c_spd = (((v - desired_speed(xy, ctx)) / ctx.speed_limit[:, None]) ** 2).mean(-1)
    v_all = torch.cat([ctx.ego_speed[:, None], v], 1)
    acc = torch.diff(v_all, dim=1) / DT
    jerk = torch.diff(acc, dim=1) / DT
    heading = traj[..., 2]
    yaw_rate = torch.diff(torch.cat([torch.zeros_like(heading[:, :1]), heading], 1), dim=1) / DT
    lat = v * yaw_rate
    c_comf = acc.abs().mean(-1) / 4.0 + jerk.abs().mean(-1) / 8.37 + lat.abs().mean(-1) / 4.89
    j = cfg.eta_col * c_col + cfg.eta_spd * c_spd + cfg.eta_comf * c_comf
    return {"collision": c_col, "speed": c_spd, "comfort": c_comf, "total": j, "hit": hit}


def controlled_stop(ctx: SceneContext, F: int, decel: float) -> torch.Tensor:
    """(B, F, 3): decelerate from the current speed along the route centreline (feasible by construction)."""
    path = ctx.route_path                                   # (B, P, 2)
    B, P, _ = path.shape
    # start the path at its point nearest the ego, keep what lies ahead
    seg = torch.diff(path, dim=1)
    seglen = seg.norm(dim=-1)
    cum = torch.cat([torch.zeros(B, 1, dtype=path.dtype, device=path.device), seglen.cumsum(1)], 1)
    nearest = path.norm(dim=-1).argmin(1)
    s0 = cum.gather(1, nearest[:, None])[:, 0]
    t = torch.arange(1, F + 1, dtype=path.dtype, device=path.device) * DT
    v0 = ctx.ego_speed[:, None]
    t_stop = (v0 / decel).clamp(min=1e-6)
    tt = torch.minimum(t[None], t_stop)
    s = v0 * tt - 0.5 * decel * tt**2                       # arc length travelled
    target = s0[:, None] + s
    # arc-length interpolation, extended straight beyond the path's end
    idx = torch.searchsorted(cum.contiguous(), target.contiguous()).clamp(1, P - 1)
    a = cum.gather(1, idx - 1)
    b = cum.gather(1, idx)
    f = ((target - a) / (b - a).clamp(min=1e-6)).clamp(0, None)
    pa = path.gather(1, (idx - 1)[..., None].expand(-1, -1, 2))
    pb = path.gather(1, idx[..., None].expand(-1, -1, 2))
    pts = pa + (pb - pa) * f[..., None]
    # offset so the stop starts at the ego (the path may pass beside it)
    start = path.gather(1, nearest[:, None, None].expand(-1, 1, 2))[:, 0]
    pts = pts - start[:, None] + 0.0
    d = torch.diff(torch.cat([torch.zeros_like(pts[:, :1]), pts], 1), dim=1)
    heading = torch.atan2(d[..., 1], d[..., 0])
    moving = d.norm(dim=-1) > 1e-4
    heading = torch.where(moving, heading, torch.zeros_like(heading))
    # headings of a stopped vehicle keep the last moving value (0 before the first): the heading at
    # the last moving waypoint at or before k
    k = torch.arange(F, device=path.device).expand(B, F)
    last = torch.where(moving, k, torch.zeros_like(k)).cummax(1).values
    heading = heading.gather(1, last)
    return torch.cat([pts, heading[..., None]], -1)


def select(traj: torch.Tensor, valid: torch.Tensor, ctx_rep: SceneContext, ctx: SceneContext, K: int,
           cfg: SelectionConfig) -> dict[str, torch.Tensor]:
    """traj (B*K, F, 3), valid (B*K,) -> the chosen plan per scene, with costs and the fallback flag."""
    M, F, _ = traj.shape
    B = M // K
    c = costs(traj, ctx_rep, cfg)
    total = torch.where(valid, c["total"], torch.full_like(c["total"], float("inf"))).view(B, K)
    if cfg.mode == "cost":
        choice = total.argmin(1)
    else:  # base: the first valid candidate, no cost-based choice
        idx = torch.arange(K, device=traj.device).expand(B, K)
        choice = torch.where(valid.view(B, K), idx, torch.full_like(idx, K)).amin(1).clamp(max=K - 1)
    any_valid = valid.view(B, K).any(1)
    chosen = traj.view(B, K, F, 3).gather(1, choice[:, None, None, None].expand(B, 1, F, 3))[:, 0]
    stop = controlled_stop(ctx, F, cfg.fallback_decel)
    plan = torch.where(any_valid[:, None, None], chosen, stop)
    return {"plan": plan, "choice": torch.where(any_valid, choice, torch.full_like(choice, -1)), "fallback": ~any_valid,
            "cost": {k: v.view(B, K) for k, v in c.items()}}
