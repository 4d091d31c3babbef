"""Training samples cut from a drive log, in the ego-centric frame at the planning instant t0.

Frame: origin at the ego's position at t0, x forward along its heading, y to the left (the
paper's "x: fwd, y: lat", Table I). Every array has a fixed shape with a validity mask, so
samples stack into shards. Shapes for the defaults (H = 20 history steps, F = 50 future steps,
N = 32 agents, L = 32 lane pieces of P = 20 points, G = 8 traffic lights):

| key                  | shape          | content                                                   |
|----------------------|----------------|-----------------------------------------------------------|
| ego_hist             | (H+1, 7)       | x, y, cos h, sin h, v_lon, a_lon, yaw_rate; last row = t0 |
| ego_hist_mask        | (H+1,)         | the frame exists                                          |
| ego_future           | (F, 3)         | x, y, heading at t0 + 0.1 s ... t0 + 5 s (the target)     |
| agents               | (N, H+1, 8)    | x, y, cos h, sin h, vx, vy, length, width                 |
| agents_mask          | (N, H+1)       | the track was observed in that frame                      |
| agents_valid         | (N,)           | seen at t0, within `agent_range`, confidence >= 0.6       |
| agents_class         | (N,)           | index into OBJECT_CLASSES, -1 for padding                 |
| agents_conf          | (N,)           | confidence at t0                                          |
| agents_future        | (N, F, 2)      | logged future positions (evaluation only: never an input) |
| agents_future_mask   | (N, F)         |                                                           |
| lanes                | (L, P, 8)      | centre x, y, direction cos, sin, left x, y, right x, y    |
| lanes_attr           | (L, 6)         | speed limit, on route, light red/yellow/green/unknown     |
| lanes_valid          | (L,)           |                                                           |
| lights               | (G, 6)         | stop-line x, y, red, yellow, green, unknown               |
| lights_valid         | (G,)           |                                                           |
| route_path           | (16, 2)        | route centreline ahead, every 5 m from the ego's projection |
| speed_limit          | ()             | limit of the lane the ego drives in, m/s                  |
| style                | ()             | index into STYLES                                         |
| log_index, frame     | ()             | where the sample came from                                |
| t_ns                 | ()             | t0                                                        |

Agents are the N nearest tracks seen at t0 (padding beyond); those beyond `agent_range` or with
confidence below 0.6 stay in the sample but are marked invalid, as the paper masks them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from toolchain.geometry import wrap_angle
from toolchain.logformat.reader import DriveLog
from toolchain.logformat.topics import LIGHT_STATES, MAX_OBJECTS, STYLES

CONF_MIN = 0.6  # the paper's perception-confidence cut (section IV-B)


@dataclass(frozen=True)
class FeatureConfig:
    history: int = 20          # past steps at 10 Hz (2 s)
    future: int = 50           # T_pred, the paper's 50 waypoints (5 s)
    stride: int = 3            # frames between planning instants
    max_agents: int = 32       # N (the paper's N <= 100; smaller for the CPU)
    agent_range: float = 60.0  # m, agents farther away are invalid
    max_lanes: int = 32        # lane pieces per sample
    lane_points: int = 20      # points per lane piece
    lane_piece: float = 40.0   # m, longer lanes are cut into pieces of at most this length
    map_range: float = 80.0    # m, lane pieces farther away are not considered
    max_lights: int = 8
    route_points: int = 16     # the route centreline ahead of the ego, sampled every route_spacing m
    route_spacing: float = 5.0

    def __post_init__(self):
        if not 1 <= self.max_agents <= MAX_OBJECTS:
            raise ValueError(f"max_agents must be in [1, {MAX_OBJECTS}]")
        if self.history < 1 or self.future < 1 or self.stride < 1:
            raise ValueError("history, future and stride must be positive")
        if self.lane_points < 2 or self.max_lanes < 1 or self.max_lights < 1:
            raise ValueError("lane_points >= 2, max_lanes >= 1 and max_lights >= 1 are required")
        if self.route_points < 2 or self.route_spacing <= 0:
            raise ValueError("route_points >= 2 and route_spacing > 0 are required")

    def to_dict(self) -> dict:
        return asdict(self)


def to_ego(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """World (..., 2) -> ego frame at (origin, heading)."""
    c, s = np.cos(heading), np.sin(heading)
    d = points - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def from_ego(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Ego frame (..., 2) -> world; the inverse of `to_ego`."""
    c, s = np.cos(heading), np.sin(heading)
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x - s * y + origin[0], s * x + c * y + origin[1]], axis=-1)


wrap = wrap_angle


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, poly[:, 0]), np.interp(t, cum, poly[:, 1])], axis=1)


def _cut(poly: np.ndarray, max_len: float) -> list[np.ndarray]:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = max(int(np.ceil(cum[-1] / max_len - 1e-9)), 1)
    edges = np.linspace(0.0, cum[-1], k + 1)
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        t = np.concatenate([[a], cum[(cum > a) & (cum < b)], [b]])
        out.append(np.stack([np.interp(t, cum, poly[:, 0]), np.interp(t, cum, poly[:, 1])], axis=1))
    return out


@dataclass
class _LanePieces:
    center: np.ndarray   # (K, P, 2) world
    left: np.ndarray
    right: np.ndarray
    lane_id: np.ndarray  # (K,)
    limit: np.ndarray    # (K,)
    controlled: np.ndarray  # (K,) bool: this piece ends at the lane's stop line
    heading: np.ndarray  # (K, P) world heading of the centreline


def lane_pieces(log: DriveLog, cfg: FeatureConfig) -> _LanePieces:
    P = cfg.lane_points
    cs, ls, rs, ids, lim, ctl = [], [], [], [], [], []
    for lane in log.map.lanes.values():
        cparts = _cut(lane.centerline, cfg.lane_piece)
        n = len(cparts)
        lparts = _cut(lane.left_boundary, cfg.lane_piece) if n > 1 else [lane.left_boundary]
        rparts = _cut(lane.right_boundary, cfg.lane_piece) if n > 1 else [lane.right_boundary]
        if len(lparts) != n or len(rparts) != n:  # boundaries of other lengths: cut them into n equal parts
            lparts = np.array_split(_resample(lane.left_boundary, n * P), n)
            rparts = np.array_split(_resample(lane.right_boundary, n * P), n)
        for k in range(n):
            cs.append(_resample(cparts[k], P))
            ls.append(_resample(lparts[k], P))
            rs.append(_resample(rparts[k], P))
            ids.append(lane.id)
            lim.append(lane.speed_limit)
            ctl.append(lane.traffic_light_controlled and k == n - 1)
    center = np.asarray(cs)
    d = np.diff(center, axis=1)
    d = np.concatenate([d, d[:, -1:]], axis=1)
    return _LanePieces(center, np.asarray(ls), np.asarray(rs), np.asarray(ids, dtype=np.int64),
                       np.asarray(lim, dtype=np.float64), np.asarray(ctl, dtype=bool), np.arctan2(d[..., 1], d[..., 0]))


def sample_frames(log: DriveLog, cfg: FeatureConfig) -> list[int]:
    """Planning instants: full history and future inside the log, no gap, perception present."""
    F = log.num_frames
    gap = log.frame_gap_before
    out = []
    for f0 in range(cfg.history, F - cfg.future, cfg.stride):
        lo, hi = f0 - cfg.history, f0 + cfg.future
        if gap[lo + 1:hi + 1].any() or not log.objects_present[f0] or not log.lights_present[f0]:
            continue
        t0 = int(log.t_ns[f0])
        style = log.style_at(t0)
        if style is None or log.style_at(int(log.t_ns[hi])) != style or log.route_at(t0) is None:
            continue
        out.append(f0)
    return out


def route_centerline(log: DriveLog, ids: tuple[int, ...]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The route's lane centrelines in order (duplicate joints removed) and their arclength."""
    pts = [log.map.lanes[i].centerline for i in ids if i in log.map.lanes]
    if not pts:
        return None, None
    poly = np.concatenate(pts).astype(np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-6])
    poly = poly[keep]
    if len(poly) < 2:
        return None, None
    return poly, np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def _project_arclength(poly: np.ndarray, cum: np.ndarray, p: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    j = int(np.argmin(d))
    return float(cum[j] + t[j] * (cum[j + 1] - cum[j]))


def _along(poly: np.ndarray, cum: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arclengths s; beyond either end, straight along the end segment."""
    out = np.column_stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])])
    end = poly[-1] - poly[-2]
    end = end / max(np.linalg.norm(end), 1e-9)
    over = s > cum[-1]
    out[over] = poly[-1] + (s[over] - cum[-1])[:, None] * end
    start = poly[1] - poly[0]
    start = start / max(np.linalg.norm(start), 1e-9)
    under = s < 0
    out[under] = poly[0] + s[under][:, None] * start
    return out


def empty_sample(cfg: FeatureConfig) -> dict[str, np.ndarray]:
    H1, F, N, L, P, G = cfg.history + 1, cfg.future, cfg.max_agents, cfg.max_lanes, cfg.lane_points, cfg.max_lights
    f32 = np.float32
    return {
        "ego_hist": np.zeros((H1, 7), f32), "ego_hist_mask": np.zeros(H1, bool), "ego_future": np.zeros((F, 3), f32),
        "agents": np.zeros((N, H1, 8), f32), "agents_mask": np.zeros((N, H1), bool), "agents_valid": np.zeros(N, bool),
        "agents_class": np.full(N, -1, np.int8), "agents_conf": np.zeros(N, f32),
        "agents_future": np.zeros((N, F, 2), f32), "agents_future_mask": np.zeros((N, F), bool),
        "lanes": np.zeros((L, P, 8), f32), "lanes_attr": np.zeros((L, 6), f32), "lanes_valid": np.zeros(L, bool),
        "lights": np.zeros((G, 6), f32), "lights_valid": np.zeros(G, bool),
        "route_path": np.zeros((cfg.route_points, 2), f32),
        "speed_limit": np.zeros((), f32), "style": np.zeros((), np.int64),
        "log_index": np.zeros((), np.int32), "frame": np.zeros((), np.int32), "t_ns": np.zeros((), np.int64),
    }


class SampleExtractor:
    """Cuts samples from one log; per-log tables are built once."""

    def __init__(self, log: DriveLog, cfg: FeatureConfig, log_index: int):
        self.log, self.cfg, self.log_index = log, cfg, log_index
        self.pieces = lane_pieces(log, cfg)
        # dense (frame, track column) -> observation row, for fast history/future gathers
        tracks, col = np.unique(log.obj_track, return_inverse=True)
        self.track_ids = tracks
        self.obs_index = np.full((log.num_frames, max(len(tracks), 1)), -1, dtype=np.int64)
        self.obs_index[log.obj_frame, col] = np.arange(len(col))
        self.obs_col = col
        self._routes: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def route_path(self, t_ns: int, x: float, y: float, h: float) -> np.ndarray:
        """(route_points, 2) the route centreline from the ego's projection onto it, every
        route_spacing m, in the ego frame (extended straight past the route's end; a straight line
        along the ego's heading when the log has no route)."""
        ids = tuple(self.log.route_at(t_ns) or ())
        if ids not in self._routes:
            self._routes[ids] = route_centerline(self.log, ids)
        poly, cum = self._routes[ids]
        d = np.arange(self.cfg.route_points) * self.cfg.route_spacing
        if poly is None:
            pts = np.column_stack([x + d * np.cos(h), y + d * np.sin(h)])
        else:
            s0 = _project_arclength(poly, cum, np.array([x, y]))
            pts = _along(poly, cum, s0 + d)
        return to_ego(pts, np.array([x, y]), h)

    def sample(self, f0: int) -> dict[str, np.ndarray]:
        """The sample at planning instant f0 (needs `history` frames before it; the future part is
        zero-padded where the log ends, as when planning on the last frames)."""
        cfg, log = self.cfg, self.log
        out = empty_sample(cfg)
        H, F = cfg.history, cfg.future
        ex, ey, eh = log.ego[f0, 0], log.ego[f0, 1], log.ego[f0, 2]
        origin = np.array([ex, ey])
        t0 = int(log.t_ns[f0])
        # ---- ego ---------------------------------------------------------------------------
        hist = log.ego[f0 - H:f0 + 1]
        hp = to_ego(hist[:, :2], origin, eh)
        hh = wrap(hist[:, 2] - eh)
        out["ego_hist"][:] = np.column_stack([hp, np.cos(hh), np.sin(hh), hist[:, 3], hist[:, 5], hist[:, 7]])
        out["ego_hist_mask"][:] = True
        fut = log.ego[f0 + 1:f0 + F + 1]         # shorter near the end of a log (planning there)
        n_fut = len(fut)
        if n_fut:
            out["ego_future"][:n_fut] = np.column_stack([to_ego(fut[:, :2], origin, eh), wrap(fut[:, 2] - eh)])
        # ---- agents ------------------------------------------------------------------------
        sl = log.objects_at(f0)
        rows = np.arange(sl.start, sl.stop)
        if len(rows):
            pos = log.obj_state[rows, :2]
            dist = np.hypot(pos[:, 0] - ex, pos[:, 1] - ey)
            order = np.argsort(dist, kind="stable")[: cfg.max_agents]
            rows, dist = rows[order], dist[order]
            n = len(rows)
            cols = self.obs_col[rows]
            frames = np.arange(f0 - H, f0 + 1)
            idx = self.obs_index[frames][:, cols].T            # (n, H+1)
            have = idx >= 0
            st = log.obj_state[np.maximum(idx, 0)]             # (n, H+1, 7)
            p = to_ego(st[..., :2], origin, eh)
            h = wrap(st[..., 2] - eh)
            c, s = np.cos(-eh), np.sin(-eh)
            vx = c * st[..., 3] - s * st[..., 4]
            vy = s * st[..., 3] + c * st[..., 4]
            feat = np.stack([p[..., 0], p[..., 1], np.cos(h), np.sin(h), vx, vy, st[..., 5], st[..., 6]], axis=-1)
            out["agents"][:n] = np.where(have[..., None], feat, 0.0)
            out["agents_mask"][:n] = have
            conf = log.obj_conf[rows]
            out["agents_conf"][:n] = conf
            out["agents_class"][:n] = log.obj_class[rows]
            out["agents_valid"][:n] = (dist <= cfg.agent_range) & (conf >= CONF_MIN)
            ffr = np.arange(f0 + 1, f0 + F + 1)
            inlog = ffr < log.num_frames
            fidx = self.obs_index[np.minimum(ffr, log.num_frames - 1)][:, cols].T   # (n, F)
            fhave = (fidx >= 0) & inlog[None, :]
            fp = to_ego(log.obj_state[np.maximum(fidx, 0)][..., :2], origin, eh)
            out["agents_future"][:n] = np.where(fhave[..., None], fp, 0.0)
            out["agents_future_mask"][:n] = fhave
        # ---- lanes -------------------------------------------------------------------------
        pc = self.pieces
        dmin = np.min(np.hypot(pc.center[..., 0] - ex, pc.center[..., 1] - ey), axis=1)
        near = np.nonzero(dmin <= cfg.map_range)[0]
        near = near[np.argsort(dmin[near], kind="stable")][: cfg.max_lanes]
        lights = log.lights_at(f0)
        route = set(log.route_at(t0) or ())
        k = len(near)
        if k:
            cen = to_ego(pc.center[near], origin, eh)
            hd = wrap(pc.heading[near] - eh)
            out["lanes"][:k] = np.concatenate([cen, np.cos(hd)[..., None], np.sin(hd)[..., None],
                                               to_ego(pc.left[near], origin, eh), to_ego(pc.right[near], origin, eh)], axis=-1)
            attr = np.zeros((k, 6), np.float32)
            attr[:, 0] = pc.limit[near]
            attr[:, 1] = [lid in route for lid in pc.lane_id[near]]
            for r, j in enumerate(near):
                if pc.controlled[j]:
                    state = lights.get(int(pc.lane_id[j]), "unknown")
                    attr[r, 2 + LIGHT_STATES.index(state)] = 1.0
            out["lanes_attr"][:k] = attr
            out["lanes_valid"][:k] = True
        # ---- traffic lights (stop lines at the end of controlled pieces) --------------------
        ctl = np.nonzero(pc.controlled)[0]
        if len(ctl):
            stop = pc.center[ctl, -1]
            dd = np.hypot(stop[:, 0] - ex, stop[:, 1] - ey)
            keep = ctl[np.argsort(dd, kind="stable")][: cfg.max_lights]
            keep = keep[np.hypot(pc.center[keep, -1, 0] - ex, pc.center[keep, -1, 1] - ey) <= cfg.map_range]
            for r, j in enumerate(keep):
                out["lights"][r, :2] = to_ego(pc.center[j, -1], origin, eh)
                out["lights"][r, 2 + LIGHT_STATES.index(lights.get(int(pc.lane_id[j]), "unknown"))] = 1.0
                out["lights_valid"][r] = True
        # ---- scalars -----------------------------------------------------------------------
        out["speed_limit"][()] = self._speed_limit(ex, ey, eh)
        out["route_path"][:] = self.route_path(t0, ex, ey, eh)
        style = log.style_at(t0)
        out["style"][()] = STYLES.index(style) if style is not None else STYLES.index("normal")
        out["log_index"][()] = self.log_index
        out["frame"][()] = f0
        out["t_ns"][()] = t0
        return out

    def _speed_limit(self, x: float, y: float, h: float) -> float:
        """Limit of the nearest lane piece whose direction is within 45 degrees of the ego's."""
        pc = self.pieces
        d = np.hypot(pc.center[..., 0] - x, pc.center[..., 1] - y)     # (K, P)
        j = np.argmin(d, axis=1)
        dist = d[np.arange(len(d)), j]
        aligned = np.abs(wrap(pc.heading[np.arange(len(d)), j] - h)) < np.pi / 4
        cand = np.where(aligned, dist, np.inf)
        k = int(np.argmin(cand)) if np.isfinite(cand).any() else int(np.argmin(dist))
        return float(pc.limit[k])
