"""A planning scene as the renderers draw it, in the ego frame at the planning instant (x forward,
y left, metres): the map near the ego, the agents at t0, the ego and its history.

Two sources give the same structure: a drive log at a frame (the map with its drivable area, every
tracked object) and a dataset sample (what the model sees: its lane pieces and valid agents; no
drivable-area polygons, so the lanes' boundaries outline the road).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from toolchain.dataset.features import to_ego
from toolchain.logformat.reader import DriveLog

DEFAULT_EGO_SIZE = (4.7, 1.9)   # length, width (m) when the source does not say (dataset samples)


@dataclass
class BevScene:
    centerlines: list[np.ndarray] = field(default_factory=list)    # (P, 2) each
    boundaries: list[np.ndarray] = field(default_factory=list)     # (P, 2) each
    drivable: list[np.ndarray] = field(default_factory=list)       # polygons (K, 2)
    crosswalks: list[np.ndarray] = field(default_factory=list)     # polygons (K, 2)
    agents: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))   # (A, 5) x, y, heading, length, width
    agents_cls: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    ego_size: tuple[float, float] = DEFAULT_EGO_SIZE
    ego_hist: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    route: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    expert: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # the logged future, when known
    trails: list[np.ndarray] = field(default_factory=list)         # agents' paths over a rollout (P, 2) each


def _near(poly: np.ndarray, radius: float) -> bool:
    return bool(len(poly)) and float(np.min(np.hypot(poly[:, 0], poly[:, 1]))) < radius


def scene_from_log(log: DriveLog, frame: int, radius: float = 150.0, future: int = 50) -> BevScene:
    """The log's map and objects at `frame`, in the ego frame there; map pieces farther than
    `radius` metres are left out."""
    origin, heading = log.ego[frame, :2], float(log.ego[frame, 2])
    tf = lambda p: to_ego(np.asarray(p, np.float64)[:, :2], origin, heading)   # noqa: E731
    sc = BevScene(ego_size=tuple(log.ego_size))
    for lane in log.map.lanes.values():
        c = tf(lane.centerline)
        if not _near(c, radius):
            continue
        sc.centerlines.append(c)
        sc.boundaries += [tf(lane.left_boundary), tf(lane.right_boundary)]
    sc.drivable = [p for p in (tf(q) for q in log.map.drivable_area) if _near(p, radius * 2)]
    sc.crosswalks = [p for p in (tf(q) for q in log.map.crosswalks) if _near(p, radius)]
    sl = log.objects_at(frame)
    st = log.obj_state[sl]
    if len(st):
        xy = tf(st[:, :2])
        h = np.arctan2(np.sin(st[:, 2] - heading), np.cos(st[:, 2] - heading))
        sc.agents = np.column_stack([xy, h, st[:, 5], st[:, 6]])
        sc.agents_cls = log.obj_class[sl].astype(np.int64)
    lo = max(0, frame - 20)
    sc.ego_hist = tf(log.ego[lo:frame + 1, :2])
    sc.expert = tf(log.ego[frame:frame + future + 1, :2])
    return sc


def scene_from_sample(s: dict) -> BevScene:
    """A dataset sample (one element, numpy or torch; see toolchain.dataset.features)."""
    s = {k: (v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)) for k, v in s.items()}
    sc = BevScene()
    for lane, ok in zip(s["lanes"], s["lanes_valid"]):
        if ok:
            sc.centerlines.append(lane[:, 0:2].astype(np.float64))
            sc.boundaries += [lane[:, 4:6].astype(np.float64), lane[:, 6:8].astype(np.float64)]
    ag, ok = s["agents"][:, -1], s["agents_valid"].astype(bool)
    sc.agents = np.column_stack([ag[ok, 0], ag[ok, 1], np.arctan2(ag[ok, 3], ag[ok, 2]), ag[ok, 6], ag[ok, 7]]).astype(np.float64)
    sc.agents_cls = s["agents_class"][ok].astype(np.int64)
    hist = s["ego_hist"][s["ego_hist_mask"].astype(bool)]
    sc.ego_hist = hist[:, :2].astype(np.float64)
    sc.route = s["route_path"].astype(np.float64)
    sc.expert = np.vstack([[0.0, 0.0], s["ego_future"][:, :2]]).astype(np.float64)
    return sc
