"""What guidance and selection need from a batch of samples, in metres in the ego frame."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.utils._pytree as pytree
from toolchain.geometry import wrap_angle_t

DT = 0.1  # s between waypoints (10 Hz)
STYLE_SPEED_FACTOR = (1.1, 1.0, 0.85)  # v_desired / v_limit: aggressive (the paper's 1.1), normal, conservative
STYLE_HEADWAY = (1.0, 1.5, 2.0)        # s: time gap each style keeps to a leader (human car-following range)
STANDSTILL_GAP = 2.0                   # m
CORRIDOR = 2.0                         # m: lateral half-width of the ego's path for leader detection
EGO_LENGTH = 4.8                       # m, used for leader gaps (the log's vehicle size where known)
PREDICTIONS = ("braking", "constant-velocity")
BRAKE_WINDOW = 0.5                     # s of history an agent's deceleration is read over
BRAKE_MIN = 1.0                        # m/s^2: gentler speed changes (or noise) keep constant velocity
BRAKE_MAX = 8.0                        # m/s^2: a read deceleration is capped at hard braking


@dataclass
class SceneContext:
    agents_future: torch.Tensor   # (B, N, F, 2) predicted positions (predict: constant velocity, or braking to a stop)
    agents_valid: torch.Tensor    # (B, N)
    agents_pos: torch.Tensor      # (B, N, 2) at t0
    agents_vel: torch.Tensor      # (B, N, 2) at t0
    ego_speed: torch.Tensor       # (B,)
    speed_limit: torch.Tensor     # (B,)
    v_desired: torch.Tensor       # (B,)
    curvature: torch.Tensor       # (B,) road curvature ahead on the route, 1/m
    density: torch.Tensor         # (B,) valid agents within 30 m
    route_path: torch.Tensor      # (B, P, 2) a route centreline ahead (for the fallback stop)
    cap_x: torch.Tensor           # (B, F) farthest x the ego should reach at waypoint k: behind the
                                  # predicted leader (or a red/yellow stop line) by the style's gap; inf if none
    ego_accel: torch.Tensor       # (B,) longitudinal acceleration at t0
    agents_dir: torch.Tensor      # (B, N, 2) heading cos, sin at t0 (the prediction keeps it)
    agents_half: torch.Tensor     # (B, N, 2) half length, half width
    lane_pts: torch.Tensor        # (B, L*P, 2) lane centre points: the cells the drivable-area check uses
    lane_dir: torch.Tensor        # (B, L*P, 2) lane direction there
    lane_left: torch.Tensor       # (B, L*P) distance to the left boundary (along the left normal)
    lane_right: torch.Tensor      # (B, L*P) distance to the right boundary
    lane_half: torch.Tensor       # (B, L*P) half the cell's length along the lane
    lane_ok: torch.Tensor         # (B, L*P)
    stop_lines: torch.Tensor      # (B, G, 2) traffic-light stop lines
    stop_ok: torch.Tensor         # (B, G) the light says stop: red, or yellow with 3 m/s^2 enough
    route_ok: torch.Tensor        # (B,) route_path follows an on-route lane (else a straight line ahead)
    agents_decel: torch.Tensor    # (B, N) the prediction's constant deceleration (0: constant velocity), m/s^2

    def repeat(self, k: int) -> "SceneContext":
        return SceneContext(**{f: getattr(self, f).repeat_interleave(k, dim=0) for f in self.__dataclass_fields__})


# a pytree node, so a planning stage that takes or returns a context can be exported (torch.export)
pytree.register_dataclass(SceneContext, serialized_type_name="sddt.SceneContext")


def agent_decel(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, N) >= 0: each agent's braking read from its history, the drop of its speed along its
    heading over the last BRAKE_WINDOW s (both frames observed), when it exceeds BRAKE_MIN m/s^2
    (capped at BRAKE_MAX); 0 for an agent holding or gaining speed, or with too short a history."""
    agents = batch["agents"]                     # (B, N, T, 8)
    T = agents.shape[2]
    w = min(max(int(round(BRAKE_WINDOW / DT)), 1), T - 1)
    if w < 1:
        return agents.new_zeros(agents.shape[:2])
    u = (agents[..., 4:6] * agents[..., 2:4]).sum(-1)                               # speed along heading (B, N, T)
    seen = torch.ones_like(u[..., -1], dtype=torch.bool)
    if "agents_mask" in batch:
        mask = batch["agents_mask"].bool()
        seen = mask[:, :, -1] & mask[:, :, -1 - w]
    a = (u[..., -1] - u[..., -1 - w]) / (w * DT)
    brake = seen & (a < -BRAKE_MIN) & (u[..., -1] > 0)
    return torch.where(brake, (-a).clamp(max=BRAKE_MAX), torch.zeros_like(a))


def predict(pos: torch.Tensor, vel: torch.Tensor, decel: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Agents' positions at times t (..., F) [s] from their t0 position and velocity (..., 2) and a
    constant deceleration decel (...) along the velocity, held at rest once stopped: (..., F, 2).
    decel = 0 is the constant-velocity prediction."""
    speed = vel.norm(dim=-1)
    t_stop = torch.where(decel > 0, speed / decel.clamp(min=1e-6), torch.full_like(speed, float("inf")))   # decel 0: never
    tt = torch.minimum(t, t_stop[..., None])
    frac = 1 - 0.5 * decel[..., None] * tt / speed[..., None].clamp(min=1e-6)     # in [0.5, 1] for tt <= t_stop
    return pos[..., None, :] + vel[..., None, :] * (tt * frac)[..., None]


def scene_context(batch: dict[str, torch.Tensor], style: torch.Tensor, future: int, speed_factor=STYLE_SPEED_FACTOR,
                  prediction: str = "braking") -> SceneContext:
    """prediction: how the agents move on (PREDICTIONS): `braking` keeps an agent's braking read
    from its history (agent_decel) until it stops, `constant-velocity` its t0 velocity."""
    agents = batch["agents"]                     # (B, N, T, 8): x, y, cos, sin, vx, vy, l, w
    pos = agents[:, :, -1, :2]
    vel = agents[:, :, -1, 4:6]
    valid = batch["agents_valid"]
    steps = torch.arange(1, future + 1, dtype=pos.dtype, device=pos.device) * DT
    decel = agent_decel(batch).to(pos.dtype) if prediction == "braking" else pos.new_zeros(pos.shape[:2])
    fut = predict(pos, vel, decel, steps)                                            # predicted, not logged
    limit = batch["speed_limit"].to(pos.dtype).clamp(min=1.0)
    factor = torch.tensor(speed_factor, dtype=pos.dtype, device=pos.device)[style.long()]
    dist = pos.norm(dim=-1)
    density = ((dist < 30.0) & valid).sum(-1).to(pos.dtype)
    curv, path = _route_geometry(batch)
    ego_speed = batch["ego_hist"][:, -1, 4].to(pos.dtype).clamp(min=0.0)
    headway = torch.tensor(STYLE_HEADWAY, dtype=pos.dtype, device=pos.device)[style.long()]
    stop_lines, stop_ok = _stop_lines(batch, ego_speed)
    cap = _leader_cap(batch, fut, valid, headway, future, stop_lines, stop_ok)
    last = agents[:, :, -1]
    dirs = last[..., 2:4] / last[..., 2:4].norm(dim=-1, keepdim=True).clamp(min=1e-6)
    half = (last[..., 6:8] / 2).clamp(min=0.1)
    lane = _lane_cells(batch)
    if "route_path" in batch:                       # the route centreline ahead, every 5 m (features)
        path = batch["route_path"].to(pos.dtype)
    route_ok = ((batch["lanes_attr"][..., 1] > 0.5) & batch["lanes_valid"]).any(-1)
    return SceneContext(fut, valid, pos, vel, ego_speed, limit, factor * limit, curv, density, path, cap,
                        batch["ego_hist"][:, -1, 5].to(pos.dtype), dirs, half, *lane, stop_lines, stop_ok, route_ok, decel)


def _lane_cells(batch) -> tuple[torch.Tensor, ...]:
    """The lanes as cells around their centre points: (points, direction, left and right
    half-widths, half-length along the lane, validity), flattened over lanes and points."""
    lanes = batch["lanes"]                                      # (B, L, P, 8)
    B, L, P, _ = lanes.shape
    c, u = lanes[..., :2], lanes[..., 2:4]
    u = u / u.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    n = torch.stack([-u[..., 1], u[..., 0]], -1)
    left = ((lanes[..., 4:6] - c) * n).sum(-1).clamp(min=0.0)
    right = ((c - lanes[..., 6:8]) * n).sum(-1).clamp(min=0.0)
    seg = torch.diff(c, dim=2).norm(dim=-1)                      # (B, L, P-1)
    before = torch.cat([seg[..., :1], seg], -1)
    after = torch.cat([seg, seg[..., -1:]], -1)
    half = 0.6 * torch.maximum(before, after)                    # cells overlap a little on curves
    ok = batch["lanes_valid"][..., None].expand(B, L, P)
    flat = lambda t: t.reshape(B, L * P, *t.shape[3:])          # noqa: E731
    return flat(c), flat(u), flat(left), flat(right), flat(half), flat(ok)


def _stop_lines(batch, ego_speed) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, G, 2) stop lines and (B, G) whether the light says stop: ahead, red, or yellow where
    3 m/s^2 suffices (one dummy invalid line when the batch has no lights)."""
    lights = batch.get("lights")
    if lights is None or "lights_valid" not in batch:
        B = ego_speed.shape[0]
        return ego_speed.new_zeros(B, 1, 2), torch.zeros(B, 1, dtype=torch.bool, device=ego_speed.device)
    x = lights[..., 0]
    red, yellow = lights[..., 2] > 0.5, lights[..., 3] > 0.5
    stoppable = ego_speed[:, None] ** 2 / (2 * 3.0) < x
    return lights[..., :2].to(ego_speed.dtype), batch["lights_valid"] & (x > 0) & (red | (yellow & stoppable))


def _leader_cap(batch, fut, valid, headway, future, lines, stop) -> torch.Tensor:
    """(B, F) position limit along x from the nearest predicted agent in the ego's corridor ahead,
    and from a red (or stoppable yellow) light's stop line in the corridor."""
    agents = batch["agents"]
    length = agents[:, :, -1, 6]
    v_lead = agents[:, :, -1, 4].clamp(min=0.0)                                     # along ego x
    ahead = agents[:, :, -1, 0] > 0                                                  # a leader is ahead now:
    in_corr = (fut[..., 1].abs() < CORRIDOR) & (fut[..., 0] > 0) & (valid & ahead)[..., None]   # not one closing from behind
    gap_needed = length[..., None] / 2 + EGO_LENGTH / 2 + STANDSTILL_GAP + headway[:, None, None] * v_lead[..., None]
    cap_agents = torch.where(in_corr, fut[..., 0] - gap_needed, torch.full_like(fut[..., 0], float("inf"))).amin(1)
    if batch.get("lights") is not None and "lights_valid" in batch:
        x = lines[..., 0]
        stop = stop & (lines[..., 1].abs() < CORRIDOR)
        line = torch.where(stop, x - EGO_LENGTH / 2 - 0.5, torch.full_like(x, float("inf"))).amin(-1)
        cap_agents = torch.minimum(cap_agents, line[:, None].expand(-1, future))
    return cap_agents


def _route_geometry(batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Curvature of the route ahead (max |kappa| of on-route lane pieces ahead within 60 m) and the
    centreline of the on-route piece nearest the ego (straight ahead when there is none)."""
    lanes = batch["lanes"]                        # (B, L, P, 8)
    valid = batch["lanes_valid"]
    on_route = batch["lanes_attr"][..., 1] > 0.5
    c = lanes[..., :2]
    B, L, P, _ = c.shape
    d = c[:, :, 1:] - c[:, :, :-1]
    ang = torch.atan2(d[..., 1], d[..., 0])
    dang = wrap_angle_t(ang[:, :, 1:] - ang[:, :, :-1])
    ds = d.norm(dim=-1)[:, :, 1:].clamp(min=0.5)
    kappa = (dang / ds).abs()                      # (B, L, P-2)
    ahead = (c[:, :, 1:-1, 0] > 0) & (c[:, :, 1:-1].norm(dim=-1) < 60)
    use = (valid & on_route)[:, :, None] & ahead
    curv = torch.where(use, kappa, torch.zeros_like(kappa)).flatten(1).amax(1)
    # the route piece whose centreline passes nearest the ego, aligned with its heading
    heading_ok = lanes[..., 2] > 0.7               # cos of direction
    dist = torch.where(heading_ok, c.norm(dim=-1), torch.full_like(c[..., 0], 1e6)).amin(-1)   # (B, L)
    score = torch.where(valid & on_route, dist, torch.full_like(dist, 1e6))
    best = score.argmin(1)
    path = c[torch.arange(B), best]               # (B, P, 2)
    has = score.gather(1, best[:, None])[:, 0] < 10.0
    straight = torch.stack([torch.linspace(0, 60, P, device=c.device), torch.zeros(P, device=c.device)], -1)
    path = torch.where(has[:, None, None], path, straight[None].expand(B, -1, -1))
    return curv, path
