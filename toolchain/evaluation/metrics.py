"""Metrics of a driven or planned ego trajectory, as the NAVSIM / nuPlan family defines them.

A trajectory is (T, 3) x, y, heading in the log's map frame at 10 Hz (row 0 = the start state);
the scene gives the other agents' boxes on the same time grid, the drivable area and the route.

- NC (no at-fault collision, nuPlan `no_ego_at_fault_collisions`): oriented-box overlap with an
  agent; not at fault when the ego is stopped or is hit from behind. 0 for a vehicle, pedestrian
  or cyclist, 0.5 for a static obstacle, 1 otherwise.
- DAC (drivable-area compliance): every corner of the ego footprint inside the drivable area (or
  within nuPlan's 0.3 m violation tolerance of it), at every step -> 1, else 0.
- TTC (time to collision, NAVSIM): at every step, the ego box is projected at constant speed and
  heading 0 .. threshold seconds ahead (0.1 s steps; threshold 0.9 s for PDMS); an at-fault overlap
  with an agent at that future time gives 0.
- Comfort: the nuPlan bounds (`REFERENCE.md`, nuPlan devkit `ego_is_comfortable`) on
  Savitzky-Golay derivatives (window 0.9 s, quadratic): |jerk| < 8.37 m/s^3, |lateral acceleration|
  < 4.89 m/s^2, longitudinal acceleration in (-4.05, 2.40) m/s^2, |yaw acceleration| < 1.93 rad/s^2,
  |longitudinal jerk| < 4.13 m/s^3, |yaw rate| < 0.95 rad/s; all must hold -> 1.
- EP (ego progress): progress along the route centreline divided by the larger of the expert's and
  the rule-based reference's; 1 when that maximum is under 5 m; clipped to [0, 1].
- PDMS = NC * DAC * (5 TTC + 5 EP + 2 C) / 12.
- SM-PDMS (StyleDrive, arXiv 2506.23982): the same structure with style-dependent sub-metrics. We
  follow the public copy with a *binary* TTC whose threshold depends on the style (0.8 / 1.0 /
  1.2 s for aggressive / normal / conservative) and comfort bounds scaled by 1.2 / 1.0 / 0.8; the
  progress target is the reference progress scaled by 1.1 / 1.0 / 0.9 (the other copy's scaling,
  kept in the standard ratio form). All constants live in `StyleMetricConfig`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from toolchain.geometry import box_corners, boxes_overlap, points_in_polygons, project_to_polyline

DT = 0.1
DAC_TOLERANCE = 0.3   # m: nuPlan drivable_area_compliance max_violation_threshold
STATIC_CLASS = 3  # OBJECT_CLASSES.index("static_obstacle")


@dataclass(frozen=True)
class ComfortBounds:
    """nuPlan's comfort bounds (REFERENCE.md)."""
    max_jerk: float = 8.37
    max_lat_acc: float = 4.89
    min_lon_acc: float = -4.05
    max_lon_acc: float = 2.40
    max_yaw_acc: float = 1.93
    max_lon_jerk: float = 4.13
    max_yaw_rate: float = 0.95

    def scaled(self, k: float) -> "ComfortBounds":
        return ComfortBounds(*(v * k for v in asdict(self).values()))


@dataclass(frozen=True)
class StyleMetricConfig:
    ttc_threshold: dict = field(default_factory=lambda: {"aggressive": 0.8, "normal": 1.0, "conservative": 1.2})
    comfort_scale: dict = field(default_factory=lambda: {"aggressive": 1.2, "normal": 1.0, "conservative": 0.8})
    progress_scale: dict = field(default_factory=lambda: {"aggressive": 1.1, "normal": 1.0, "conservative": 0.9})


@dataclass(frozen=True)
class MetricConfig:
    comfort: ComfortBounds = ComfortBounds()
    pdms_ttc_horizon: float = 0.9       # s (NAVSIM: 0, 0.3, 0.6, 0.9)
    min_progress: float = 5.0           # m: below it EP = 1
    stopped_speed: float = 0.05         # m/s: a stopped ego is never at fault
    savgol_window: int = 9
    style: StyleMetricConfig = StyleMetricConfig()


@dataclass
class SceneAgents:
    """Other agents on the trajectory's time grid (T steps)."""
    xy: np.ndarray        # (A, T, 2)
    heading: np.ndarray   # (A, T)
    length: np.ndarray    # (A,)
    width: np.ndarray     # (A,)
    cls: np.ndarray       # (A,) index into OBJECT_CLASSES
    present: np.ndarray   # (A, T) bool

    def corners(self) -> np.ndarray:
        return box_corners(self.xy[..., 0], self.xy[..., 1], self.heading, self.length[:, None], self.width[:, None])


# ---- kinematics ----------------------------------------------------------------------------------
def savgol_coeffs(window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    m = window // 2
    A = np.vander(np.arange(-m, m + 1, dtype=np.float64), order + 1, increasing=True)
    fact = float(np.prod(np.arange(1, deriv + 1))) if deriv else 1.0
    return np.linalg.pinv(A)[deriv] * fact / dt**deriv


def savgol(x: np.ndarray, deriv: int, window: int = 9, order: int = 2, dt: float = DT) -> np.ndarray:
    """Savitzky-Golay smoothed derivative of a 1-D signal; the first and last half-windows use the
    polynomial fitted to the first and last window (scipy's mode='interp')."""
    x = np.asarray(x, dtype=np.float64)
    window = min(window, len(x) if len(x) % 2 else len(x) - 1)
    if window < order + 2:
        return np.gradient(x, dt) if deriv == 1 else (np.gradient(np.gradient(x, dt), dt) if deriv == 2 else x)
    m = window // 2
    c = savgol_coeffs(window, order, deriv, dt)
    out = np.empty_like(x)
    out[m:len(x) - m] = np.convolve(x, c[::-1], mode="valid")
    head, tail = _edge_rows(window, order, deriv, float(dt))
    out[:m] = head @ x[:window]
    out[len(x) - m:] = tail @ x[-window:]
    return out


@functools.lru_cache(maxsize=64)
def _edge_rows(window: int, order: int, deriv: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The linear maps from the first / last window of samples to the fitted polynomial's
    `deriv`-th derivative at the first / last half-window's points (least squares, order `order`)."""
    m = window // 2
    t = np.arange(window, dtype=np.float64) * dt
    P = np.linalg.pinv(np.vander(t, order + 1, increasing=True))              # samples -> coefficients
    D = np.zeros((window, order + 1))
    for k in range(deriv, order + 1):
        D[:, k] = math.factorial(k) / math.factorial(k - deriv) * t ** (k - deriv)
    M = D @ P
    return M[:m].copy(), M[window - m:].copy()


def kinematics(traj: np.ndarray, window: int = 9) -> dict[str, np.ndarray]:
    heading = np.unwrap(traj[:, 2])
    vx = savgol(traj[:, 0], 1, window)
    vy = savgol(traj[:, 1], 1, window)
    ax = savgol(traj[:, 0], 2, window)
    ay = savgol(traj[:, 1], 2, window)
    c, s = np.cos(heading), np.sin(heading)
    v_lon = vx * c + vy * s
    a_lon = ax * c + ay * s
    a_lat = -ax * s + ay * c
    yaw_rate = savgol(heading, 1, window)
    yaw_acc = savgol(heading, 2, window)
    jerk_lon = savgol(a_lon, 1, window)
    jerk = np.hypot(savgol(ax, 1, window), savgol(ay, 1, window))
    speed = np.hypot(vx, vy)
    return {"speed": speed, "v_lon": v_lon, "a_lon": a_lon, "a_lat": a_lat, "yaw_rate": yaw_rate,
            "yaw_acc": yaw_acc, "jerk": jerk, "jerk_lon": jerk_lon}


def raw_speed(traj: np.ndarray) -> np.ndarray:
    """Finite-difference speed (T,), the first entry repeated."""
    v = np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=1) / DT
    return np.concatenate([v[:1], v]) if len(v) else np.zeros(1)


# ---- the sub-metrics -------------------------------------------------------------------------------
def _at_fault(ego: np.ndarray, ego_len: float, speed: np.ndarray, agent_xy: np.ndarray, t_idx: np.ndarray,
              stopped: float) -> np.ndarray:
    """Collisions the ego is not responsible for: it is stopped, or the agent is behind it (rear-ended)."""
    h = ego[t_idx, 2]
    rel = agent_xy - ego[t_idx, :2]
    lon = rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
    return (speed[t_idx] > stopped) & (lon > -ego_len / 4)


def no_collision(traj: np.ndarray, ego_size, agents: SceneAgents, cfg: MetricConfig = MetricConfig()) -> tuple[float, list[dict]]:
    ego_c = box_corners(traj[:, 0], traj[:, 1], traj[:, 2], ego_size[0], ego_size[1])       # (T, 4, 2)
    if not len(agents.length):
        return 1.0, []
    ov = boxes_overlap(ego_c[None], agents.corners()) & agents.present                        # (A, T)
    speed = raw_speed(traj)
    events = []
    score = 1.0
    for a in np.nonzero(ov.any(1))[0]:
        t = int(np.argmax(ov[a]))
        fault = bool(_at_fault(traj, ego_size[0], speed, agents.xy[a, t][None], np.array([t]), cfg.stopped_speed)[0])
        events.append({"agent": int(a), "t": t, "class": int(agents.cls[a]), "at_fault": fault})
        if fault:
            score = min(score, 0.5 if agents.cls[a] == STATIC_CLASS else 0.0)
    return score, events


def drivable_area_compliance(traj: np.ndarray, ego_size, polygons: list[np.ndarray],
                             tolerance: float = DAC_TOLERANCE) -> tuple[float, float]:
    """(DAC, share of footprint corners off the drivable area). A corner outside every polygon but
    within `tolerance` of one (nuPlan's max_violation_threshold, 0.3 m) still counts as inside."""
    corners = box_corners(traj[:, 0], traj[:, 1], traj[:, 2], ego_size[0], ego_size[1]).reshape(-1, 2)
    inside = points_in_polygons(corners, polygons)
    out = np.nonzero(~inside)[0]
    if len(out) and tolerance > 0:
        near = np.zeros(len(out), dtype=bool)
        for poly in polygons:
            ring = np.vstack([poly, poly[:1]])
            _, lat = project_to_polyline(corners[out], ring)
            near |= np.abs(lat) <= tolerance
        inside[out[near]] = True
    return float(inside.all()), float(1 - inside.mean())


def ttc_first_hit(traj: np.ndarray, ego_size, agents: SceneAgents, horizon: float,
                  cfg: MetricConfig = MetricConfig()) -> int | None:
    """The smallest projection step d (0.1 s each, d <= horizon / DT) at which the ego, moved on at its
    speed and heading for d steps, overlaps an agent (at that agent's time t + d) ahead of its rear
    quarter while moving (an at-fault time-to-collision); None when there is none."""
    if not len(agents.length):
        return None
    T = len(traj)
    speed = raw_speed(traj)
    d = np.arange(0, int(round(horizon / DT)) + 1)                                               # (D,)
    tf = np.minimum(np.arange(T)[None] + d[:, None], T - 1)                                       # (D, T)
    reach = speed[None] * d[:, None] * DT
    px = traj[None, :, 0] + np.cos(traj[None, :, 2]) * reach
    py = traj[None, :, 1] + np.sin(traj[None, :, 2]) * reach
    ego_c = box_corners(px, py, np.broadcast_to(traj[None, :, 2], px.shape), ego_size[0], ego_size[1])   # (D, T, 4, 2)
    acorners = agents.corners()[:, tf]                                                            # (A, D, T, 4, 2)
    ov = boxes_overlap(ego_c[None], acorners) & agents.present[:, tf] & (speed > cfg.stopped_speed)[None, None]
    if not ov.any():
        return None
    a, dd, tt = np.nonzero(ov)
    h = traj[tt, 2]
    rel = agents.xy[a, tf[dd, tt]] - np.stack([px[dd, tt], py[dd, tt]], -1)
    lon = rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
    hit = lon > -ego_size[0] / 4
    return int(d[dd[hit]].min()) if hit.any() else None


def time_to_collision_ok(traj: np.ndarray, ego_size, agents: SceneAgents, horizon: float,
                         cfg: MetricConfig = MetricConfig()) -> float:
    """1 when no at-fault overlap within `horizon` s of constant-speed, constant-heading projection."""
    return 1.0 if ttc_first_hit(traj, ego_size, agents, horizon, cfg) is None else 0.0


def comfort_ok(traj: np.ndarray, bounds: ComfortBounds, window: int = 9) -> tuple[float, dict]:
    k = kinematics(traj, window)
    checks = {
        "jerk": float(np.abs(k["jerk"]).max()) < bounds.max_jerk,
        "lat_acc": float(np.abs(k["a_lat"]).max()) < bounds.max_lat_acc,
        "lon_acc": bounds.min_lon_acc < float(k["a_lon"].min()) and float(k["a_lon"].max()) < bounds.max_lon_acc,
        "yaw_acc": float(np.abs(k["yaw_acc"]).max()) < bounds.max_yaw_acc,
        "lon_jerk": float(np.abs(k["jerk_lon"]).max()) < bounds.max_lon_jerk,
        "yaw_rate": float(np.abs(k["yaw_rate"]).max()) < bounds.max_yaw_rate,
    }
    return float(all(checks.values())), checks


def route_progress(traj: np.ndarray, route: np.ndarray) -> float:
    s, _ = project_to_polyline(traj[[0, -1], :2], route)
    return float(s[1] - s[0])


def ego_progress(progress: float, reference: float, min_progress: float = 5.0, scale: float = 1.0) -> float:
    ref = max(reference, 0.0) * scale
    if ref < min_progress:
        return 1.0
    return float(np.clip(progress / ref, 0.0, 1.0))


def pdms(nc: float, dac: float, ttc: float, ep: float, c: float) -> float:
    return nc * dac * (5 * ttc + 5 * ep + 2 * c) / 12.0


def _as_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):           # a torch tensor (any device); metrics stay torch-free
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def ade_fde(a, b) -> tuple[np.ndarray, np.ndarray]:
    """The one ADE / FDE: trajectories (..., T, >= 2) in metres (numpy or torch), compared over
    their common horizon on x, y; returns the mean and the final displacement per leading index."""
    a, b = _as_numpy(a), _as_numpy(b)
    n = min(a.shape[-2], b.shape[-2])
    if n == 0:
        raise ValueError("ADE / FDE of an empty trajectory")
    d = np.sqrt(((a[..., :n, :2] - b[..., :n, :2]) ** 2).sum(-1))
    return d.mean(-1), d[..., -1]


def displacement_errors(traj: np.ndarray, expert: np.ndarray) -> tuple[float, float]:
    """ADE, FDE (m) of one trajectory against the expert's."""
    ade, fde = ade_fde(traj, expert)
    return float(ade), float(fde)


def style_statistics(traj: np.ndarray, agents: SceneAgents, ego_size) -> dict:
    """Mean speed, mean |longitudinal acceleration| and median time headway to the leader."""
    k = kinematics(traj)
    heads = []
    for t in range(len(traj)):
        v = k["speed"][t]
        if v < 3.0:
            continue
        m = agents.present[:, t]
        if not m.any():
            continue
        rel = agents.xy[m, t] - traj[t, :2]
        h = traj[t, 2]
        lon = rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
        lat = -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)
        ahead = (lon > 0) & (np.abs(lat) < 1.5)
        if ahead.any():
            gap = (lon[ahead] - agents.length[m][ahead] / 2 - ego_size[0] / 2).min()
            if 0 < gap < 60:
                heads.append(gap / v)
    return {"speed": float(k["speed"].mean()), "abs_acc": float(np.abs(k["a_lon"]).mean()),
            "headway": float(np.median(heads)) if heads else float("nan")}


def nearby_agents(traj: np.ndarray, ego_size, agents: SceneAgents, horizon: float) -> np.ndarray:
    """Indices of the agents that could touch the ego's box, or its constant-velocity projection up to
    `horizon` s, at any time of the trajectory: the others are farther from every trajectory point
    at every time than both boxes' half-diagonals plus the ego's reach in `horizon` (a conservative
    cut: the scores are the same with and without it, computed on fewer agents)."""
    A = len(agents.length)
    if not A:
        return np.zeros(0, dtype=np.int64)
    if not np.isfinite(traj[:, :3]).all():
        return np.arange(A)                    # no cut on a trajectory with holes: every agent is kept
    reach = float(np.hypot(*ego_size)) / 2 + float(raw_speed(traj).max(initial=0.0)) * horizon + 1.0
    half = np.hypot(agents.length, agents.width) / 2
    xy = np.where(agents.present[..., None], agents.xy, np.inf)                                  # (A, T, 2)
    d2 = ((xy[:, :, None, :] - traj[None, None, :, :2]) ** 2).sum(-1)                              # (A, T, T)
    dmin = np.sqrt(np.nan_to_num(d2, nan=np.inf, posinf=np.inf).min(axis=(1, 2)))
    return np.nonzero(dmin <= reach + half)[0]


def subset(agents: SceneAgents, idx: np.ndarray) -> SceneAgents:
    return SceneAgents(agents.xy[idx], agents.heading[idx], agents.length[idx], agents.width[idx], agents.cls[idx], agents.present[idx])


def score_trajectory(traj: np.ndarray, ego_size, agents: SceneAgents, drivable: list[np.ndarray], route: np.ndarray,
                     reference_progress: float, style: str, cfg: MetricConfig = MetricConfig()) -> dict:
    """Every sub-metric, PDMS and SM-PDMS of one trajectory (on the agents that can matter:
    `nearby_agents`; collision events name agents by their index in `agents`)."""
    longest = max([cfg.pdms_ttc_horizon, *cfg.style.ttc_threshold.values()])
    keep = nearby_agents(traj, ego_size, agents, longest)
    agents = subset(agents, keep)
    nc, events = no_collision(traj, ego_size, agents, cfg)
    for ev in events:
        ev["agent"] = int(keep[ev["agent"]])
    dac, off = drivable_area_compliance(traj, ego_size, drivable)
    hit = ttc_first_hit(traj, ego_size, agents, longest, cfg)
    ttc_within = lambda h: 1.0 if hit is None or hit > int(round(h / DT)) else 0.0   # noqa: E731
    ttc = ttc_within(cfg.pdms_ttc_horizon)
    c, _ = comfort_ok(traj, cfg.comfort, cfg.savgol_window)
    prog = route_progress(traj, route)
    ep = ego_progress(prog, reference_progress, cfg.min_progress)
    sc = cfg.style
    ttc_s = ttc_within(sc.ttc_threshold[style])
    c_s, _ = comfort_ok(traj, cfg.comfort.scaled(sc.comfort_scale[style]), cfg.savgol_window)
    ep_s = ego_progress(prog, reference_progress, cfg.min_progress, sc.progress_scale[style])
    return {"nc": nc, "dac": dac, "ttc": ttc, "comfort": c, "ep": ep, "pdms": pdms(nc, dac, ttc, ep, c),
            "ttc_style": ttc_s, "comfort_style": c_s, "ep_style": ep_s, "sm_pdms": pdms(nc, dac, ttc_s, ep_s, c_s),
            "progress_m": prog, "offroad_share": off, "collisions": events}
