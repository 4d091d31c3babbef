"""Safety-related feasibility (paper section IV-C6: the post-processing "correct[s] or remove[s]
trajectories that violate kinematic or safety-related constraints ... Under extreme risk, safety
dominates"), the speed-profile variants that give selection a safe answer to choose, and the
fallback that brakes behind the conflict along the route.

Every function is plain tensor algebra with no Python branch on a tensor value (the selection stage
is one captured graph: torch.compile, torch.export, the deployable's AOTInductor package).

Conflicts, in the evaluation's own terms (toolchain/evaluation/metrics.py), against the agents'
predictions (scene.predict: constant velocity, or, by default, an agent braking now keeps braking
at the rate read from its last 0.5 s of history until it stops; the planner never sees logged
futures):
    collision   the ego's oriented box (grown by a margin) overlaps an agent's predicted box while
                the ego moves and the agent is not behind its rear quarter (at fault)
    ttc         the same, with the ego projected on at its speed and heading for 0.3, 0.6 and 0.9 s
                (NAVSIM's time-to-collision steps) against the agent at that later time
    drivable    a corner of the ego's footprint leaves every lane polygon (centre +- the lane's own
                left / right boundary, the features' lanes) by more than nuPlan's 0.3 m tolerance
    red line    the ego's front passes a red (or stoppable yellow) light's stop line in its corridor
                that it could still stop for at the hard-braking limit
A collision is judged at the first overlap, as the evaluation judges it: an agent predicted to
first touch the ego from behind (behind its rear quarter) is no hard conflict, at that step or any
later one or projection (braking cannot avoid it; J_sel's collision cost still prefers the
candidates that stay ahead of it), and an agent behind the ego's rear quarter at t0 is neither a
leader nor something the fallback stops for.

Speed-profile variants: every sampled path is re-timed along its own arclength with a constant
target acceleration (+1 m/s^2 up to the style's benchmark speed, hold speed, and braking at 1 to 5 m/s^2 by default) reached from the ego's
current acceleration at a bounded jerk, so the K paths become K x (1 + V) candidates that span
speeds as well as paths, so that the candidates include the safe answer.

Fallback when no candidate is conflict-free: follow the route centreline (the features'
route_path; a straight line along the ego's heading when the scene has no on-route lane, recorded
as such) and stop behind the nearest predicted agent on it or the red stop line, at the
deceleration that stops there: at least `min_decel`, the comfortable `comfort_decel` when there is
nothing to stop behind, up to `max_decel` (hard braking) when comfort cannot avoid the conflict.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from toolchain.geometry import box_corners_t
from toolchain.planning.scene import DT, PREDICTIONS, STANDSTILL_GAP, SceneContext, predict

FALLBACK_KINDS = ("none", "route", "straight")   # PlanOutput.fallback_kind indexes this
VARIANT_USES = ("all", "correct", "fallback")


@dataclass(frozen=True)
class SafetyConfig:
    enabled: bool = True
    profiles: tuple[float, ...] = (1.0, 0.0, -1.0, -2.0, -3.5, -5.0)   # m/s^2: target accelerations of the variants
    jerk: float = 4.0             # m/s^3: a variant's acceleration moves from the ego's current one at this rate
    ego_length: float = 4.8       # m (the features carry no ego size; the synthetic logs' 4.8 x 1.9)
    ego_width: float = 1.9
    margin_lon: float = 0.5       # m added to each end of the ego box (prediction error of constant velocity)
    margin_lat: float = 0.2       # m added to each side
    ttc_steps: tuple[int, ...] = (3, 6, 9)
    agents_checked: int = 8       # nearest predicted agents per candidate that the box checks run on
    stopped_speed: float = 0.05   # m/s: a stopped ego is never at fault (the evaluation's rule)
    dac_stride: int = 2           # waypoints between drivable-area checks
    dac_tolerance: float = 0.3    # m (nuPlan's max_violation_threshold)
    dac_near: float = 8.0         # m: corners farther from every lane centre point are not judged (unmapped)
    min_decel: float = 1.0        # m/s^2: the fallback's gentlest stop
    comfort_decel: float = 3.0
    max_decel: float = 8.0
    variant_use: str = "all"      # which speed-profile variants J_sel may choose: all | correct (a path's
                                  # variants only when its own profile conflicts) | fallback (only when no
                                  # sampled profile is valid)
    prediction: str = "braking"   # how agents move on, for the checks, the fallback, the leader cap and
                                  # guidance alike (scene.PREDICTIONS): braking (an agent braking now keeps
                                  # braking to a stop) | constant-velocity

    def __post_init__(self):
        if self.variant_use not in VARIANT_USES:
            raise ValueError(f"variant_use must be one of {VARIANT_USES}, got {self.variant_use!r}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        if any(not (-10.0 <= a <= 4.0) for a in self.profiles):
            raise ValueError("speed-profile accelerations must lie in [-10, 4] m/s^2")
        if self.jerk <= 0 or self.agents_checked < 1 or self.dac_stride < 1:
            raise ValueError("jerk > 0, agents_checked >= 1 and dac_stride >= 1 are required")
        if not (0 < self.min_decel <= self.comfort_decel <= self.max_decel):
            raise ValueError("0 < min_decel <= comfort_decel <= max_decel is required")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["profiles"], d["ttc_steps"] = list(self.profiles), list(self.ttc_steps)
        return d


# ---- geometry ----------------------------------------------------------------------------------
def along(path: torch.Tensor, heading: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Points at arclengths s (..., F) along polylines path (..., P, 2) whose point j has heading
    heading[..., j] (the heading of the segment ending there), extended straight past the end ->
    (..., F, 3) x, y, heading. Zero-length segments keep the heading of the point they end at."""
    seg = torch.diff(path, dim=-2)
    cum = torch.cat([torch.zeros_like(path[..., :1, 0]), seg.norm(dim=-1).cumsum(-1)], -1)   # (..., P)
    P = path.shape[-2]
    end_dir = torch.stack([torch.cos(heading[..., -1]), torch.sin(heading[..., -1])], -1)
    far = 1e4
    path = torch.cat([path, path[..., -1:, :] + far * end_dir[..., None, :]], -2)
    cum = torch.cat([cum, cum[..., -1:] + far], -1)
    heading = torch.cat([heading, heading[..., -1:]], -1)
    idx = torch.searchsorted(cum.contiguous(), s.contiguous().clamp(min=0.0)).clamp(1, P)
    a, b = cum.gather(-1, idx - 1), cum.gather(-1, idx)
    f = ((s - a) / (b - a).clamp(min=1e-6)).clamp(0.0, 1.0)
    ix = (idx - 1)[..., None].expand(*idx.shape, 2)
    pa, pb = path.gather(-2, ix), path.gather(-2, idx[..., None].expand(*idx.shape, 2))
    pts = pa + (pb - pa) * f[..., None]
    return torch.cat([pts, heading.gather(-1, idx)[..., None]], -1)


def arclength(traj: torch.Tensor) -> torch.Tensor:
    """(..., F, >=2) waypoints after the origin -> (..., F) arclength travelled at each."""
    prev = torch.cat([torch.zeros_like(traj[..., :1, :2]), traj[..., :-1, :2]], -2)
    return (traj[..., :2] - prev).norm(dim=-1).cumsum(-1)


def speed_profiles(v0: torch.Tensor, a0: torch.Tensor, v_cap: torch.Tensor, F: int, cfg: SafetyConfig) -> torch.Tensor:
    """(B,) current speed, acceleration and a speed cap -> (B, V, F) arclength of each variant:
    acceleration ramping from a0 to the profile's target at `jerk`, speed kept in [0, v_cap]."""
    target = torch.tensor(cfg.profiles, dtype=v0.dtype, device=v0.device)              # (V,)
    t = torch.arange(1, F + 1, dtype=v0.dtype, device=v0.device) * DT                  # (F,)
    a0 = a0.clamp(-cfg.max_decel, 4.0)[:, None, None]
    step = target[None, :, None] - a0
    ramp = (cfg.jerk * t[None, None] / step.abs().clamp(min=1e-6)).clamp(max=1.0)
    acc = a0 + step * ramp                                                             # (B, V, F)
    v = (v0[:, None, None] + acc.cumsum(-1) * DT).clamp(min=0.0)
    v = torch.minimum(v, torch.maximum(v_cap, v0)[:, None, None])
    return v.cumsum(-1) * DT


def retime(traj: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Paths traj (B, K, F, 3) re-timed to arclength profiles s (B, V, F) -> (B, V, K, F, 3)."""
    B, K, F, _ = traj.shape
    V = s.shape[1]
    path = torch.cat([torch.zeros_like(traj[..., :1, :2]), traj[..., :2]], -2)          # from the origin
    head = torch.cat([torch.zeros_like(traj[..., :1, 2]), traj[..., 2]], -1)
    path = path[:, None].expand(B, V, K, F + 1, 2)
    head = head[:, None].expand(B, V, K, F + 1)
    return along(path, head, s[:, :, None].expand(B, V, K, F))


def must_stop(ctx: SceneContext, cfg: SafetyConfig) -> torch.Tensor:
    """(B, G) stop lines the ego must stop at (ctx.stop_ok) and still can at the hard-braking limit."""
    v0 = ctx.ego_speed
    return ctx.stop_ok & ((v0[:, None] ** 2 / (2 * cfg.max_decel)) < ctx.stop_lines[..., 0] - cfg.ego_length / 2)


# ---- conflicts ---------------------------------------------------------------------------------
def _overlap(rel, ce, se, ca, sa, le, we, la, wa) -> torch.Tensor:
    """Separating-axis test of two oriented rectangles: rel = agent centre - ego centre, (ce, se)
    and (ca, sa) the headings' cos / sin, le / we / la / wa half lengths and widths (broadcast)."""
    c = ce * ca + se * sa                   # cos(h_a - h_e)
    s = ce * sa - se * ca                   # sin(h_a - h_e)
    rx, ry = rel[..., 0], rel[..., 1]
    p_ue = (rx * ce + ry * se).abs()
    p_ne = (-rx * se + ry * ce).abs()
    p_ua = (rx * ca + ry * sa).abs()
    p_na = (-rx * sa + ry * ca).abs()
    ac, as_ = c.abs(), s.abs()
    return ((p_ue <= le + la * ac + wa * as_) & (p_ne <= we + la * as_ + wa * ac)
            & (p_ua <= la + le * ac + we * as_) & (p_na <= wa + le * as_ + we * ac))


def _ahead(rel, ce, se, ego_length) -> torch.Tensor:
    """The agent is not behind the ego's rear quarter (the evaluation's at-fault rule)."""
    return rel[..., 0] * ce + rel[..., 1] * se > -ego_length / 4


def agent_distances(traj: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
    """(B, C, F, >=2) candidates -> (B, C, N, F) centre distances to the predicted agents, inf for
    invalid agents (what the conflict check and J_sel's collision cost both read)."""
    d = (traj[:, :, None, :, :2] - ctx.agents_future[:, None]).norm(dim=-1)
    return torch.where(ctx.agents_valid[:, None, :, None], d, torch.full_like(d, float("inf")))


def agent_conflict(traj: torch.Tensor, v: torch.Tensor, d: torch.Tensor, ctx: SceneContext, cfg: SafetyConfig) -> torch.Tensor:
    """traj (B, C, F, 3), its speeds v (B, C, F) and agent_distances d -> (B, C) a predicted
    at-fault collision or time-to-collision violation with one of the `agents_checked` nearest
    predicted agents."""
    B, C, F, _ = traj.shape
    N = ctx.agents_pos.shape[1]
    A = min(cfg.agents_checked, N)
    xy = traj[..., :2]
    reach = d.amin(-1) - ctx.agents_half.norm(dim=-1)[:, None]
    near, idx = torch.topk(reach, A, dim=-1, largest=False)                            # (B, C, A)
    use = torch.isfinite(near)
    pos = ctx.agents_pos[:, None].expand(B, C, N, 2).gather(2, idx[..., None].expand(B, C, A, 2))
    vel = ctx.agents_vel[:, None].expand(B, C, N, 2).gather(2, idx[..., None].expand(B, C, A, 2))
    dec = ctx.agents_decel[:, None].expand(B, C, N).gather(2, idx)
    dirs = ctx.agents_dir[:, None].expand(B, C, N, 2).gather(2, idx[..., None].expand(B, C, A, 2))
    half = ctx.agents_half[:, None].expand(B, C, N, 2).gather(2, idx[..., None].expand(B, C, A, 2))
    ca, sa = dirs[..., 0, None], dirs[..., 1, None]                                     # (B, C, A, 1)
    la, wa = half[..., 0, None], half[..., 1, None]
    le, we = cfg.ego_length / 2 + cfg.margin_lon, cfg.ego_width / 2 + cfg.margin_lat
    he = traj[..., 2]
    ce, se = torch.cos(he)[:, :, None], torch.sin(he)[:, :, None]                      # (B, C, 1, F)
    moving = (v > cfg.stopped_speed)[:, :, None]
    k = torch.arange(1, F + 1, dtype=traj.dtype, device=traj.device)
    hit = torch.zeros(B, C, dtype=torch.bool, device=traj.device)
    rear = torch.zeros(B, C, A, dtype=torch.bool, device=traj.device)
    for dstep in (0, *cfg.ttc_steps):
        ahead = (v * (dstep * DT))[:, :, None]                                          # ego projected on
        ex = xy[..., 0][:, :, None] + ce * ahead
        ey = xy[..., 1][:, :, None] + se * ahead
        a_xy = predict(pos, vel, dec, (k + dstep) * DT)                                # the agent at that later time
        rel = torch.stack([a_xy[..., 0] - ex, a_xy[..., 1] - ey], -1)                  # (B, C, A, F, 2)
        ov = _overlap(rel, ce, se, ca, sa, le, we, la, wa)
        fault = _ahead(rel, ce, se, cfg.ego_length) & moving
        if dstep == 0:
            # the evaluation judges a collision at its first overlap: an agent that first touches
            # the ego from behind is not the ego's fault, and braking cannot avoid it, so it is no
            # hard conflict at any later step or projection (J_sel's collision cost still prefers
            # the candidates that stay ahead of it); one beside or ahead at first contact is
            first = ov & (ov.cumsum(-1) == 1)
            rear = ov.any(-1) & ~(first & fault).any(-1)
            hit = hit | ((first & fault).any(-1) & use).any(-1)
        else:
            hit = hit | ((ov & fault).any(-1) & use & ~rear).any(-1)
    return hit


OFFROAD_BLOCK = 1 << 21   # point-cell pairs per block of the eager off-road check (a few MB per tensor: cache-sized)


def offroad_points(q: torch.Tensor, ctx: SceneContext, cfg: SafetyConfig) -> torch.Tensor:
    """Points q (B, Q, 2) -> (B, Q) outside every lane cell by more than the tolerance (points
    farther than `dac_near` from every lane centre point are not judged: False; the scene's lanes
    end there, and the map beyond is unknown to the planner).

    Every point is tested against every cell, (B, Q, L) pairs: a captured graph (compile, export)
    fuses them into one pass; eagerly the scenes are taken a few at a time so that each of the
    pairwise tensors fits the cache (the same values, scene by scene: bit for bit the batched
    result)."""
    lanes = (ctx.lane_dir, ctx.lane_pts, ctx.lane_half, ctx.lane_left, ctx.lane_right, ctx.lane_ok)
    B, Q = q.shape[:2]
    traced = torch.compiler.is_compiling() or torch.compiler.is_exporting() or not isinstance(B, int)
    if traced or B == 1 or B * Q * ctx.lane_pts.shape[1] <= OFFROAD_BLOCK:     # (no guard on a symbolic batch)
        return _offroad_points(q, *lanes, cfg)
    per_scene = Q * ctx.lane_pts.shape[1]
    step = max(1, OFFROAD_BLOCK // per_scene)
    return torch.cat([_offroad_points(q[i:i + step], *(t[i:i + step] for t in lanes), cfg) for i in range(0, B, step)])


def _offroad_points(q, u, pts, half, left, right, ok, cfg: SafetyConfig) -> torch.Tensor:
    n = torch.stack([-u[..., 1], u[..., 0]], -1)
    s = torch.bmm(q, u.transpose(1, 2)) - (pts * u).sum(-1)[:, None]                    # (B, Q, L)
    lat = torch.bmm(q, n.transpose(1, 2)) - (pts * n).sum(-1)[:, None]
    tol = cfg.dac_tolerance
    inside = ((s.abs() <= half[:, None]) & (lat <= left[:, None] + tol)
              & (lat >= -right[:, None] - tol) & ok[:, None])
    # judged only near the mapped lanes: the features hold the nearest lane pieces, not the whole map
    d2 = (q**2).sum(-1)[..., None] + (pts**2).sum(-1)[:, None] - 2 * torch.bmm(q, pts.transpose(1, 2))
    judged = (torch.where(ok[:, None], d2, torch.full_like(d2, float("inf"))).amin(-1) <= cfg.dac_near**2)
    return ~inside.any(-1) & judged


def offroad_from(traj: torch.Tensor, ctx: SceneContext, cfg: SafetyConfig) -> torch.Tensor:
    """Paths traj (B, K, F, 3) -> (B, K) the arclength at which the ego's footprint first leaves the
    lanes along the path or its straight extension (inf if it never does where the lanes are known;
    inf for every path when the ego's own footprint at t0 is already off them: nothing to keep)."""
    B, K, F, _ = traj.shape
    stride = cfg.dac_stride
    wp = traj[:, :, stride - 1::stride]                                                 # (B, K, W, 3)
    s_path = arclength(traj)
    s_wp = s_path[:, :, stride - 1::stride]
    # the straight extension past the path's end, for variants that go farther than it
    ext_d = torch.tensor([4.0, 8.0, 16.0, 32.0], dtype=traj.dtype, device=traj.device)
    last = traj[:, :, -1]
    ext = torch.stack([last[..., None, 0] + torch.cos(last[..., None, 2]) * ext_d,
                       last[..., None, 1] + torch.sin(last[..., None, 2]) * ext_d,
                       last[..., None, 2].expand(B, K, len(ext_d))], -1)
    s_all = torch.cat([s_wp, s_path[:, :, -1:] + ext_d], -1)                   # (B, K, W + E)
    poses = torch.cat([wp, ext], 2)
    W = poses.shape[2]
    cq = box_corners_t(poses, cfg.ego_length, cfg.ego_width).reshape(B, K * W * 4, 2)
    off = offroad_points(cq, ctx, cfg).view(B, K, W, 4).any(-1)
    now = offroad_points(box_corners_t(torch.zeros(B, 1, 3, dtype=traj.dtype, device=traj.device), cfg.ego_length,
                                 cfg.ego_width).reshape(B, 4, 2), ctx, cfg).any(-1)
    first = torch.where(off, s_all, torch.full_like(s_all, float("inf"))).amin(-1)
    return torch.where(now[:, None], torch.full_like(first, float("inf")), first)


def red_line_crossed(traj: torch.Tensor, ctx: SceneContext, cfg: SafetyConfig) -> torch.Tensor:
    """traj (B, C, F, 3) -> (B, C): the ego's front passes a stop line it must and can still stop
    for (red, or yellow when 3 m/s^2 suffices: the scene context's rule) within 2 m of its path."""
    line = ctx.stop_lines                                                               # (B, G, 2)
    must = must_stop(ctx, cfg)                                                          # (B, G)
    rel = line[:, None, :, None] - traj[:, :, None, :, :2]                              # (B, C, G, F, 2)
    c, s = torch.cos(traj[..., 2])[:, :, None], torch.sin(traj[..., 2])[:, :, None]
    lon = rel[..., 0] * c + rel[..., 1] * s
    lat = -rel[..., 0] * s + rel[..., 1] * c
    passed = (lon < cfg.ego_length / 2) & (lat.abs() < 2.0)
    return (passed.any(-1) & must[:, None]).any(-1)


# ---- the fallback ------------------------------------------------------------------------------
def _project(p: torch.Tensor, path: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Points p (B, Q, 2) onto polylines path (B, P, 2) -> (arclength, |lateral offset|) (B, Q)."""
    a, b = path[:, :-1], path[:, 1:]                                                    # (B, S, 2)
    ab = b - a
    L = ab.norm(dim=-1).clamp(min=1e-6)
    cum = torch.cat([torch.zeros_like(L[:, :1]), L.cumsum(-1)[:, :-1]], -1)
    ap = p[:, :, None] - a[:, None]                                                     # (B, Q, S, 2)
    t = ((ap * ab[:, None]).sum(-1) / L[:, None] ** 2).clamp(0.0, 1.0)
    foot = a[:, None] + t[..., None] * ab[:, None]
    dist = (p[:, :, None] - foot).norm(dim=-1)
    j = dist.argmin(-1, keepdim=True)
    s = (cum[:, None] + t * L[:, None]).gather(-1, j)[..., 0]
    return s, dist.gather(-1, j)[..., 0]


def fallback_stop(ctx: SceneContext, F: int, cfg: SafetyConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, F, 3) the fallback along the route centreline (starting at the ego), stopping behind
    the nearest predicted agent on it or a red stop line; (B,) its kind (FALLBACK_KINDS index)."""
    path = ctx.route_path                                                               # (B, P, 2)
    B = path.shape[0]
    path = path - path[:, :1] + 0.0                                                    # start at the ego
    N = ctx.agents_future.shape[1]
    s_a, l_a = _project(ctx.agents_future.reshape(B, N * F, 2), path)
    s_a, l_a = s_a.view(B, N, F), l_a.view(B, N, F)
    width = ctx.agents_half[..., 1, None] + cfg.ego_width / 2 + cfg.margin_lat
    ahead = _ahead(ctx.agents_pos, 1.0, 0.0, cfg.ego_length)                           # t0, ego frame: not closing from behind
    block = (ctx.agents_valid & ahead)[..., None] & (l_a < width) & (s_a > 0)
    gap = ctx.agents_half[..., 0, None] + cfg.ego_length / 2 + STANDSTILL_GAP
    s_stop = torch.where(block, s_a - gap, torch.full_like(s_a, float("inf"))).flatten(1).amin(-1)
    s_l, l_l = _project(ctx.stop_lines, path)
    v0 = ctx.ego_speed
    must = must_stop(ctx, cfg)
    line = torch.where(must & (l_l < 2.0), s_l - cfg.ego_length / 2 - 0.5, torch.full_like(s_l, float("inf"))).amin(-1)
    s_stop = torch.minimum(s_stop, line)
    need = v0**2 / (2 * s_stop.clamp(min=0.05))
    decel = torch.where(torch.isfinite(s_stop), need.clamp(cfg.min_decel, cfg.max_decel),
                        torch.full_like(need, cfg.comfort_decel))
    t = torch.arange(1, F + 1, dtype=path.dtype, device=path.device) * DT
    tt = torch.minimum(t[None], (v0 / decel)[:, None])
    s = v0[:, None] * tt - 0.5 * decel[:, None] * tt**2
    seg = torch.diff(path, dim=1)
    head = torch.atan2(seg[..., 1], seg[..., 0])
    head = torch.cat([head[:, :1], head], 1)                                            # heading of the segment ending at j
    plan = along(path, head, s)
    kind = torch.where(ctx.route_ok, torch.ones_like(decel, dtype=torch.long), torch.full_like(decel, 2, dtype=torch.long))
    return plan, kind
