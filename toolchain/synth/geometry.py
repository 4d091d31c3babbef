"""Road geometry for the simulator: corridors, their lanes, and the export to map messages.

A *corridor* is a reference line (the road's centre divider) sampled every metre, with curvature.
Its lanes are offsets d_k(s) from that line: forward lanes (direction +1, travelling with
increasing station s) on the right (d < 0), oncoming lanes (direction -1) on the left (d > 0).
Lane index 0 of each direction is the innermost; the right neighbour of lane k is k+1. An offset
of NaN means the lane does not exist at that station (a merge lane that ends, say).

Every moving thing in the simulator lives in one corridor in Frenet coordinates (s, d); the map
written to the log is the corridor lanes cut into segments of at most `SEGMENT_M` metres, with
their boundaries, links and the drivable area as one polygon per segment.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DS = 1.0          # m, station spacing of reference lines
SEGMENT_M = 40.0  # m, longest map lane segment


@dataclass
class Corridor:
    xy: np.ndarray     # (S, 2) reference line in the world frame
    theta: np.ndarray  # (S,) heading of the reference line, unwrapped
    kappa: np.ndarray  # (S,) curvature, 1/m (positive turns left along +s)

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * DS

    @staticmethod
    def from_curvature(origin, heading: float, kappa: np.ndarray) -> "Corridor":
        """Integrate a curvature profile (one value per station) into a reference line."""
        theta = heading + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * DS)])
        mid = 0.5 * (theta[1:] + theta[:-1])
        steps = np.stack([np.cos(mid), np.sin(mid)], axis=1) * DS
        xy = np.asarray(origin, dtype=np.float64) + np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
        return Corridor(xy=xy, theta=theta, kappa=np.asarray(kappa, dtype=np.float64))

    def world(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, theta_ref) of Frenet points; s is clipped to the line."""
        u = np.clip(np.asarray(s, dtype=np.float64) / DS, 0.0, len(self.xy) - 1.000001)
        i = u.astype(np.int64)
        f = u - i
        x = self.xy[i, 0] * (1 - f) + self.xy[i + 1, 0] * f
        y = self.xy[i, 1] * (1 - f) + self.xy[i + 1, 1] * f
        th = self.theta[i] * (1 - f) + self.theta[i + 1] * f
        return x - np.sin(th) * d, y + np.cos(th) * d, th

    def project(self, xy: np.ndarray, s_guess: float, window: float = 60.0) -> tuple[float, float]:
        """Frenet (s, d) of a world point near station s_guess."""
        lo = int(max(0, (s_guess - window) / DS))
        hi = int(min(len(self.xy), (s_guess + window) / DS + 1))
        seg = self.xy[lo:hi]
        k = int(np.argmin(np.sum((seg - xy) ** 2, axis=1))) + lo
        th = self.theta[k]
        rel = np.asarray(xy) - self.xy[k]
        return k * DS + rel[0] * np.cos(th) + rel[1] * np.sin(th), -rel[0] * np.sin(th) + rel[1] * np.cos(th)


@dataclass
class SimLane:
    corridor: int
    direction: int          # +1 travels towards increasing s, -1 towards decreasing s
    offset: np.ndarray      # (S,) lateral offset of the centreline, NaN where the lane does not exist
    width: float            # m
    speed_limit: float      # m/s
    index: int              # 0 = innermost lane of its direction
    left: int = -1          # sim-lane index of the left neighbour (same direction), -1 if none
    right: int = -1
    # Traffic light: station of the stop line (front of vehicles stops there) and the controller
    # phase group governing it; NaN / -1 when uncontrolled.
    stop_s: float = float("nan")
    light_group: int = -1
    # Stations where the map cuts this lane into segments (beyond the SEGMENT_M rule).
    cuts: list[float] = field(default_factory=list)
    # Filled by export: map lane ids of the segments, and their station intervals.
    seg_ids: list[int] = field(default_factory=list)
    seg_bounds: np.ndarray | None = None  # (n+1,) increasing station boundaries

    def exists(self, s: np.ndarray) -> np.ndarray:
        u = np.clip(np.asarray(s) / DS, 0, len(self.offset) - 1).astype(np.int64)
        return ~np.isnan(self.offset[u])

    def s_range(self) -> tuple[float, float]:
        idx = np.nonzero(~np.isnan(self.offset))[0]
        return float(idx[0] * DS), float(idx[-1] * DS)

    def segment_at(self, s: float) -> int:
        """Map lane id of the segment containing station s (nearest at the ends)."""
        assert self.seg_bounds is not None
        k = int(np.clip(np.searchsorted(self.seg_bounds, s, side="right") - 1, 0, len(self.seg_ids) - 1))
        return self.seg_ids[k]

    def segments_ahead(self, s: float) -> list[int]:
        """Map lane ids from the segment at s to the end of the lane, in the direction of travel."""
        assert self.seg_bounds is not None
        k = int(np.clip(np.searchsorted(self.seg_bounds, s, side="right") - 1, 0, len(self.seg_ids) - 1))
        return self.seg_ids[k:] if self.direction > 0 else self.seg_ids[: k + 1][::-1]


def smoothstep(u: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 with zero slope and curvature at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10 - 15 * u + 6 * u * u)


def _resample(poly: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(cum[-1] / step)), 1) + 1
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, poly[:, 0]), np.interp(t, cum, poly[:, 1])], axis=1)


def export_map(corridors: list[Corridor], lanes: list[SimLane], map_id: str, t_ns: int,
               crosswalks: list[np.ndarray], point_step: float = 2.0) -> dict:
    """Cut the corridor lanes into map segments; return the /map message (and fill seg_ids)."""
    next_id = 0
    seg_stations: dict[int, tuple[float, float]] = {}
    out_lanes: list[dict] = []
    owner: dict[int, int] = {}
    for li, lane in enumerate(lanes):
        s0, s1 = lane.s_range()
        bounds = [s0]
        cuts = sorted(c for c in lane.cuts if s0 + 1.0 < c < s1 - 1.0)
        edges = [s0] + cuts + [s1]
        for a, b in zip(edges[:-1], edges[1:]):
            n = max(int(np.ceil((b - a) / SEGMENT_M)), 1)
            bounds += list(np.linspace(a, b, n + 1)[1:])
        lane.seg_bounds = np.asarray(bounds)
        lane.seg_ids = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            lane.seg_ids.append(next_id)
            seg_stations[next_id] = (a, b)
            owner[next_id] = li
            next_id += 1
    for li, lane in enumerate(lanes):
        c = corridors[lane.corridor]
        for k, sid in enumerate(lane.seg_ids):
            a, b = seg_stations[sid]
            s = np.arange(a, b + 1e-9, DS)
            if s[-1] < b - 1e-6:
                s = np.append(s, b)
            d = np.interp(s / DS, np.arange(len(lane.offset)), np.nan_to_num(lane.offset, nan=0.0))
            # Boundaries in the travel direction: left is +d for forward lanes, -d for oncoming ones.
            half = lane.width / 2.0 * lane.direction
            pts = [np.stack(c.world(s, d + off)[:2], axis=1) for off in (0.0, half, -half)]
            if lane.direction < 0:
                pts = [p[::-1] for p in pts]
            center, left, right = (_resample(p, point_step) for p in pts)
            if lane.direction > 0:
                succ = lane.seg_ids[k + 1] if k + 1 < len(lane.seg_ids) else None
                pred = lane.seg_ids[k - 1] if k > 0 else None
            else:
                succ = lane.seg_ids[k - 1] if k > 0 else None
                pred = lane.seg_ids[k + 1] if k + 1 < len(lane.seg_ids) else None

            def overlapping(other: int) -> list[int]:
                if other < 0:
                    return []
                o = lanes[other]
                res = []
                for osid in o.seg_ids:
                    oa, ob = seg_stations[osid]
                    lo, hi = max(a, oa), min(b, ob)
                    if hi - lo > 1.0 and np.all(o.exists(np.linspace(lo, hi, 5))) and np.all(lane.exists(np.linspace(lo, hi, 5))):
                        # Adjacent only where the two lanes actually touch (not across a gore).
                        mid = 0.5 * (lo + hi)
                        gap = abs(np.interp(mid, np.arange(len(o.offset)) * DS, np.nan_to_num(o.offset))
                                  - np.interp(mid, np.arange(len(lane.offset)) * DS, np.nan_to_num(lane.offset)))
                        if gap < 0.5 * (o.width + lane.width) + 0.3:
                            res.append(osid)
                return res

            out_lanes.append({
                "id": sid,
                "centerline": np.round(center, 3).tolist(),
                "left_boundary": np.round(left, 3).tolist(),
                "right_boundary": np.round(right, 3).tolist(),
                "successors": [] if succ is None else [succ],
                "predecessors": [] if pred is None else [pred],
                "left_neighbors": overlapping(lane.left),
                "right_neighbors": overlapping(lane.right),
                "speed_limit": round(float(lane.speed_limit), 3),
                "traffic_light_controlled": bool(
                    not np.isnan(lane.stop_s)
                    and abs((b if lane.direction > 0 else a) - lane.stop_s) < 0.5
                ),
            })
    drivable = []
    for lane_msg in out_lanes:
        poly = np.concatenate([np.asarray(lane_msg["left_boundary"]), np.asarray(lane_msg["right_boundary"])[::-1]])
        drivable.append({"id": lane_msg["id"], "polygon": np.round(poly, 3).tolist()})
    return {
        "timestamp_ns": int(t_ns),
        "frame_id": "map",
        "map_id": map_id,
        "lanes": out_lanes,
        "drivable_area": drivable,
        "crosswalks": [{"id": i, "polygon": np.round(p, 3).tolist()} for i, p in enumerate(crosswalks)],
    }
