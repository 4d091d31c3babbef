"""A perception model over the simulator's ground truth: what a tracker would report.

Range-limited (80 m), noisy (position, heading, velocity, size bias per track), with dropouts
(range- and occlusion-dependent, sometimes in bursts), track-id switches after long dropouts,
confidence values that fall with range and occlusion (some below the planner's 0.6 cut), and
occasional short-lived false positives at low confidence.
"""

from __future__ import annotations

import numpy as np

from toolchain.geometry import wrap_angle
from toolchain.logformat.topics import MAX_OBJECTS
from toolchain.synth.traffic import MoverView

BASE_CONF = {"vehicle": 0.93, "cyclist": 0.86, "pedestrian": 0.82, "static_obstacle": 0.86}


wrap = wrap_angle


class Perception:
    def __init__(self, rng: np.random.Generator, max_range: float = 80.0):
        self.rng = rng
        self.range = max_range
        self.track_of: dict[int, int] = {}
        self.size_bias: dict[int, tuple[float, float]] = {}
        self.missing: dict[int, int] = {}   # uid -> frames missed in a row
        self.burst: dict[int, int] = {}     # uid -> frames of forced dropout left
        self.next_track = 1
        self.ghosts: list[dict] = []

    def _track(self, uid: int) -> int:
        if uid not in self.track_of or (self.missing.get(uid, 0) >= 5 and self.rng.random() < 0.5):
            self.track_of[uid] = self.next_track
            self.next_track += 1
        self.missing[uid] = 0
        return self.track_of[uid]

    def observe(self, ego_xy: np.ndarray, mv: MoverView) -> list[dict]:
        rng = self.rng
        dx, dy = mv.x - ego_xy[0], mv.y - ego_xy[1]
        r = np.hypot(dx, dy)
        inr = np.nonzero(r < self.range)[0]
        # occlusion: a closer object covering the bearing of a farther one
        bearing = np.arctan2(dy[inr], dx[inr])
        half = np.arctan2(np.maximum(mv.length[inr], mv.width[inr]) * 0.4, np.maximum(r[inr], 1.0))
        db = np.abs(wrap(bearing[:, None] - bearing[None, :]))
        occl = np.any((db < half[None, :]) & (r[inr][None, :] < r[inr][:, None] - 2.0), axis=1)
        out = []
        rr = r[inr] / self.range
        p_drop = 0.01 + 0.06 * rr**2 + 0.3 * occl
        drop = rng.random(len(inr)) < p_drop
        conf_noise = rng.normal(0, 0.06, len(inr))
        pos_noise = rng.normal(0, 1, (len(inr), 2)) * (0.05 + 0.003 * r[inr])[:, None]
        vel_noise = rng.normal(0, 1, (len(inr), 2)) * (0.1 + 0.004 * r[inr])[:, None]
        head_noise = rng.normal(0, 1, len(inr))
        seen_uids = set()
        for k, i in enumerate(inr):
            uid = int(mv.uid[i])
            cls = mv.cls[i]
            if self.burst.get(uid, 0) > 0:
                self.burst[uid] -= 1
                continue
            if drop[k]:
                if rng.random() < 0.3:
                    self.burst[uid] = int(rng.integers(2, 9))
                continue
            seen_uids.add(uid)
            if uid not in self.size_bias:
                self.size_bias[uid] = (rng.normal(0, 0.06), rng.normal(0, 0.05))
            bl, bw = self.size_bias[uid]
            conf = BASE_CONF[cls] - 0.35 * rr[k] ** 2 - 0.12 * occl[k] + conf_noise[k]
            hn = 0.3 if cls == "pedestrian" else (0.01 if cls == "static_obstacle" else 0.02)
            out.append({
                "track_id": self._track(uid),
                "class": cls,
                "pose": {"x": round(float(mv.x[i] + pos_noise[k, 0]), 3), "y": round(float(mv.y[i] + pos_noise[k, 1]), 3),
                         "heading": round(float(wrap(mv.heading[i] + hn * head_noise[k])), 4)},
                "velocity": {"x": round(float(mv.vx[i] + vel_noise[k, 0]), 3), "y": round(float(mv.vy[i] + vel_noise[k, 1]), 3)},
                "size": {"length": round(float(max(mv.length[i] * (1 + bl), 0.2)), 3),
                         "width": round(float(max(mv.width[i] * (1 + bw), 0.2)), 3)},
                "confidence": round(float(np.clip(conf, 0.02, 0.99)), 3),
                "_r": float(r[i]),
            })
        for uid in list(self.missing):
            if uid not in seen_uids:
                self.missing[uid] += 1
        for uid in self.track_of:
            self.missing.setdefault(uid, 0)
        # false positives: appear for a few frames at low confidence
        if rng.random() < 0.015:
            ang = rng.uniform(-np.pi, np.pi)
            dist = rng.uniform(15, 70)
            self.ghosts.append({"x": ego_xy[0] + dist * np.cos(ang), "y": ego_xy[1] + dist * np.sin(ang),
                                "left": int(rng.integers(1, 5)), "id": self.next_track,
                                "cls": str(rng.choice(["pedestrian", "static_obstacle", "vehicle"])),
                                "conf": float(rng.uniform(0.15, 0.55))})
            self.next_track += 1
        for g in self.ghosts:
            size = (0.6, 0.6) if g["cls"] == "pedestrian" else ((0.8, 0.8) if g["cls"] == "static_obstacle" else (4.2, 1.8))
            out.append({
                "track_id": g["id"], "class": g["cls"],
                "pose": {"x": round(float(g["x"] + rng.normal(0, 0.3)), 3), "y": round(float(g["y"] + rng.normal(0, 0.3)), 3),
                         "heading": round(float(rng.uniform(-3.14, 3.14)), 4)},
                "velocity": {"x": round(float(rng.normal(0, 0.3)), 3), "y": round(float(rng.normal(0, 0.3)), 3)},
                "size": {"length": size[0], "width": size[1]},
                "confidence": round(g["conf"], 3),
                "_r": float(np.hypot(g["x"] - ego_xy[0], g["y"] - ego_xy[1])),
            })
            g["left"] -= 1
        self.ghosts = [g for g in self.ghosts if g["left"] > 0]
        out.sort(key=lambda o: o["_r"])
        out = out[:MAX_OBJECTS]
        for o in out:
            del o["_r"]
        return out
