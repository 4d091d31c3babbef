"""Baseline planners behind the same interface as the SDD planner: `plan(batch, style, seed)` ->
(B, F, 3) x, y, heading in the ego frame at t0, from the same sample tensors.

- IDM on the route lane (the rule-based reference; REFERENCE.md's PDM family: headway 1.5 s,
  a_max 1.5, d_max 3.0 m/s^2, minimum gap 1 m): follows the route centreline at the speed limit,
  braking for the nearest predicted agent in its path and for red / yellow stop lines.
- Constant velocity: the current speed and heading, held.
- Log replay (the upper bound): the expert's logged future (`ego_future`).
"""

from __future__ import annotations

import numpy as np
import torch

from toolchain.geometry import polyline_arclength, project_to_polyline
from toolchain.synth.traffic import idm_acceleration

DT = 0.1


class ConstantVelocityPlanner:
    name = "constant-velocity"

    def plan(self, batch, style=None, seed: int = 0) -> torch.Tensor:
        v = batch["ego_hist"][:, -1, 4].double().clamp(min=0)
        F = batch["ego_future"].shape[1]
        t = torch.arange(1, F + 1, dtype=torch.float64) * DT
        x = v[:, None] * t[None]
        return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)


class LogReplayPlanner:
    name = "log-replay"

    def plan(self, batch, style=None, seed: int = 0) -> torch.Tensor:
        return batch["ego_future"].double().clone()


MAX_LANE_GAP = 15.0   # m: the farthest a route lane may start from the previous one's end and still be chained


def _route_path(lanes: np.ndarray, attr: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Chain the on-route lane pieces (ego frame) from the one nearest the ego, each to the unused
    piece starting nearest its end (within MAX_LANE_GAP, ahead of it, the same way; the gap is
    bridged straight), extended straight."""
    on = np.nonzero(valid & (attr[:, 1] > 0.5))[0]
    cand = on if len(on) else np.nonzero(valid)[0]
    if not len(cand):
        return np.array([[0.0, 0.0], [200.0, 0.0]])
    cen = lanes[cand, :, :2]
    aligned = lanes[cand, :, 2] > 0.5
    d = np.where(aligned, np.linalg.norm(cen, axis=-1), 1e9)
    first = int(np.argmin(d.min(1)))
    chain = [cand[first]]
    used = {cand[first]}
    for _ in range(len(cand)):
        last = lanes[chain[-1]]
        end, end_dir = last[-1, :2], last[-1, 2:4]
        best, best_gap = None, MAX_LANE_GAP
        for c in cand:
            if c in used:
                continue
            start = lanes[c, 0, :2]
            gap = float(np.linalg.norm(start - end))
            # the next piece starts near the end (the map need not make them touch: a roundabout's
            # entry may begin metres after the approach ends), not behind it, heading the same way
            if gap < best_gap and float((start - end) @ end_dir) > -1.0 and float(lanes[c, 0, 2:4] @ end_dir) > 0.0:
                best, best_gap = c, gap
        if best is None:
            break
        chain.append(best)
        used.add(best)
    path = np.concatenate([lanes[c, :, :2] for c in chain])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6])
    path = path[keep]
    dvec = path[-1] - path[-2] if len(path) > 1 else np.array([1.0, 0.0])
    dvec = dvec / max(np.linalg.norm(dvec), 1e-9)
    return np.vstack([path, path[-1] + 200.0 * dvec])


class IDMPlanner:
    name = "idm"

    def __init__(self, headway: float = 1.5, a_max: float = 1.5, d_max: float = 3.0, min_gap: float = 1.0,
                 speed_factor: float = 1.0, ego_length: float = 4.8):
        self.T, self.a, self.b, self.s0, self.factor, self.ego_len = headway, a_max, d_max, min_gap, speed_factor, ego_length

    def plan(self, batch, style=None, seed: int = 0) -> torch.Tensor:
        out = []
        B = batch["ego_hist"].shape[0]
        F = batch["ego_future"].shape[1]
        for i in range(B):
            out.append(self._one({k: v[i].numpy() for k, v in batch.items()}, F))
        return torch.from_numpy(np.stack(out))

    def _one(self, s: dict, F: int) -> np.ndarray:
        path = _route_path(s["lanes"], s["lanes_attr"], s["lanes_valid"])
        cum = polyline_arclength(path)
        s_ego, _ = project_to_polyline(np.zeros((1, 2)), path)
        s_ego = float(s_ego[0])
        v = float(max(s["ego_hist"][-1, 4], 0.0))
        v0 = max(float(s["speed_limit"]) * self.factor, 1.0)
        # obstacles on the path: agents (constant-velocity predictions) and stop lines
        ag = s["agents"][:, -1]
        valid = s["agents_valid"]
        obs_s, obs_v, obs_len = [], [], []
        if valid.any():
            pos, vel = ag[valid, :2], ag[valid, 4:6]
            sp, lat = project_to_polyline(pos, path)
            # in the path when the footprints would overlap laterally (ego width 1.9 m assumed)
            on = (np.abs(lat) < (1.9 + ag[valid, 7]) / 2 + 0.2) & (sp > s_ego)
            seg = np.clip(np.searchsorted(cum, sp) - 1, 0, len(path) - 2)
            tang = path[seg + 1] - path[seg]
            tang = tang / np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
            v_al = (vel * tang).sum(1)
            for j in np.nonzero(on)[0]:
                obs_s.append(sp[j]), obs_v.append(v_al[j]), obs_len.append(ag[valid][j, 6])
        li = s["lights"]
        lv = s["lights_valid"]
        for g in np.nonzero(lv & ((li[:, 2] > 0.5) | (li[:, 3] > 0.5)))[0]:
            sp, lat = project_to_polyline(li[g, :2][None], path)
            if abs(lat[0]) < 2.0 and sp[0] > s_ego + 0.5:
                yellow = li[g, 3] > 0.5
                if not yellow or v * v / (2 * self.b) < sp[0] - s_ego:
                    obs_s.append(sp[0] + self.ego_len / 2), obs_v.append(0.0), obs_len.append(0.0)
        obs_s, obs_v, obs_len = np.array(obs_s), np.array(obs_v), np.array(obs_len)
        traj = np.zeros((F, 3))
        pos_s = s_ego
        for k in range(F):
            t = (k + 1) * DT
            gap, v_lead = np.inf, 0.0                  # no leader
            if len(obs_s):
                lead_s = obs_s + obs_v * (t - DT)
                gaps = lead_s - pos_s - (obs_len + self.ego_len) / 2
                ahead = gaps > -1.0
                if ahead.any():
                    j = np.argmin(np.where(ahead, gaps, np.inf))
                    gap, v_lead = gaps[j], obs_v[j]
            acc = float(idm_acceleration(v, v0, gap, v_lead, self.a, self.b, self.T, self.s0))
            v_new = max(0.0, v + acc * DT)
            pos_s += 0.5 * (v + v_new) * DT
            v = v_new
            x = np.interp(pos_s, cum, path[:, 0])
            y = np.interp(pos_s, cum, path[:, 1])
            j = int(np.clip(np.searchsorted(cum, pos_s) - 1, 0, len(path) - 2))
            d = path[j + 1] - path[j]
            traj[k] = (x, y, np.arctan2(d[1], d[0]))
        return traj


class SDDPlannerAdapter:
    """The diffusion planner (teacher today; the student and the deployable later) behind the
    baseline interface."""

    def __init__(self, planner, name: str = "sdd"):
        self.planner = planner
        self.name = name
        self.device = next(iter(planner.model.parameters())).device

    def plan_output(self, batch, style=None, seed: int = 0):
        """The planner's whole PlanOutput for a batch on the host (moved to the model's device)."""
        b = {k: v.to(self.device) for k, v in batch.items()}
        return self.planner.plan(b, style=None if style is None else style.to(self.device), seed=seed)

    def plan(self, batch, style=None, seed: int = 0) -> torch.Tensor:
        return self.plan_output(batch, style, seed).plan.double().cpu()
